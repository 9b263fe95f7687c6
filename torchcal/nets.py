"""Many small tanh networks trained at once: stacked weights, one Adam over the stack, early stopping per member.

A learned error term is a small MLP, and choosing one by cross-validation trains dozens of them (candidate
sizes x weight decays x folds x restarts). They are independent problems of the same shape, so they are
one batched model here: member ``g`` has weights ``W_i[g] (a_i, b_i)`` and biases ``b_i[g] (1, b_i)``,
evaluated on its own features ``X[g] (N, F)`` by batched matrix products. Members of different hidden sizes
can share one stack (:func:`init_mlp`; the hybrid selection trains one stack per size instead, as a narrow
member padded to a wide one costs the wide one's arithmetic): a member's unused units are zero weights that
stay exactly zero (a zero unit gets a zero gradient, and Adam moves a parameter with zero gradient by zero),
so padding changes no member's result.

The objective is the one a learned correction meets in calibration, linearised in the network output ``o``:
``sum_n w_n |r_n + A_n o_n|^2 + wd sum |W|^2`` (:func:`train_linearised`): ``r (G, N, R)`` the residual
rows the geometric fit leaves and ``A`` their derivative with respect to the output (per sample
``(G, N, R, O)``, or one shared ``(R, O)``, e.g. a fixed rotation for a Cartesian offset).

Every member starts from its own seed's draw and is updated by the same arithmetic whatever else is in the
batch, and a member stops by itself when its loss has stopped falling, so a member's result does not depend
on the batch it was trained in (up to the last digits a different BLAS blocking can move).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["StackedMLP", "init_mlp", "train_linearised", "TrainedNets"]


@dataclass(frozen=True)
class StackedMLP:
    """``G`` tanh MLPs of one depth: ``weights[i] (G, a_i, b_i)``, ``biases[i] (G, 1, b_i)``."""

    weights: tuple[torch.Tensor, ...]
    biases: tuple[torch.Tensor, ...]

    def __call__(self, X: torch.Tensor) -> torch.Tensor:
        """Outputs ``(G, N, O)`` of features ``X (G, N, F)``."""
        return _forward(self.weights, self.biases, X.to(self.weights[0].dtype))

    def member(self, g: int, hidden: int | None = None) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Member ``g``'s weights ``(a, b)`` and biases ``(b,)``, its padded units cut to ``hidden``."""
        W = [w[g] for w in self.weights]
        b = [v[g, 0] for v in self.biases]
        if hidden is not None:
            W = [W[0][:, :hidden]] + [w[:hidden, :hidden] for w in W[1:-1]] + [W[-1][:hidden]]
            b = [v[:hidden] for v in b[:-1]] + [b[-1]]
        return W, b

    def select(self, index: torch.Tensor) -> StackedMLP:
        return StackedMLP(tuple(w[index] for w in self.weights), tuple(v[index] for v in self.biases))


def _forward(weights, biases, X):
    h = X
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = torch.baddbmm(b, h, w)
        if i < last:
            h = torch.tanh(h)
    return h


def _tanh_(x: torch.Tensor) -> torch.Tensor:
    """``tanh`` in place as ``2 sigmoid(2 x) - 1``: the same function, about 4x faster on CPU than
    ``torch.tanh`` (measured on float32, 333 k elements: 0.16 against 0.64 ms); 0 maps to exactly 0,
    so a padded unit stays exactly zero."""
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


def init_mlp(features: int, hidden, outputs: int, seeds, *, depth: int = 2, dtype=torch.float32,
             device=None) -> StackedMLP:
    """``G = len(seeds)`` MLPs ``features -> hidden (x depth) -> outputs``: hidden weights
    ``N(0, 1 / fan_in)`` drawn from each member's own seed, biases and the output layer zero (an untrained
    network changes nothing). ``hidden``: one size, or one per member (the stack is as wide as the largest;
    a smaller member's extra units are zero)."""
    seeds = [int(s) for s in seeds]
    G = len(seeds)
    sizes = [int(h) for h in hidden] if isinstance(hidden, (list, tuple)) else [int(hidden)] * G
    if len(sizes) != G:
        raise ValueError(f"init_mlp: hidden has {len(sizes)} sizes for {G} seeds")
    H = max(sizes)
    # drawn on the CPU (the seeds' generators), in float64, then moved: one seed, one start, anywhere
    Ws = [torch.zeros(G, features, H, dtype=torch.float64, device="cpu")] + \
        [torch.zeros(G, H, H, dtype=torch.float64, device="cpu") for _ in range(depth - 1)]
    for g, (s, h) in enumerate(zip(seeds, sizes)):
        gen = torch.Generator().manual_seed(s)
        fan = features
        for W in Ws:
            W[g, :fan, :h] = torch.randn(fan, h, generator=gen, dtype=torch.float64, device="cpu") / math.sqrt(fan)
            fan = h
    Ws.append(torch.zeros(G, H, outputs, dtype=torch.float64, device="cpu"))
    bs = [torch.zeros(G, 1, H, dtype=torch.float64, device="cpu") for _ in range(depth)] + \
        [torch.zeros(G, 1, outputs, dtype=torch.float64, device="cpu")]
    device = "cpu" if device is None else device
    return StackedMLP(tuple(w.to(dtype=dtype, device=device) for w in Ws),
                      tuple(b.to(dtype=dtype, device=device) for b in bs))


@dataclass(frozen=True)
class TrainedNets:
    """Outcome of :func:`train_linearised`: the trained stack (float64), every member's objective ``(G,)``
    as evaluated at its last step (before that step's update) and the steps it took ``(G,)`` (fewer than
    ``steps`` where it stopped early); ``survived (G,)`` is False for a restart that lost its race."""

    net: StackedMLP
    loss: torch.Tensor
    steps: torch.Tensor
    survived: torch.Tensor


def _rows(A: torch.Tensor, o: torch.Tensor) -> torch.Tensor:
    """``A o`` per sample, samples last: ``A (R, O)`` shared or ``(G, R, O, N)``, ``o (G, O, N)`` -> ``(G, R, N)``
    (accumulated column by column: no ``(G, R, O, N)`` temporary)."""
    if A.ndim == 2:
        return A @ o
    out = A[:, :, 0] * o[:, None, 0]
    for k in range(1, A.shape[2]):
        out.addcmul_(A[:, :, k], o[:, None, k])
    return out


def _rows_transposed(A: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """``A^T d`` per sample: ``d (G, R, N)`` -> ``(G, O, N)``."""
    if A.ndim == 2:
        return A.transpose(0, 1) @ d
    out = A[:, 0] * d[:, None, 0]
    for k in range(1, A.shape[1]):
        out.addcmul_(A[:, k], d[:, None, k])
    return out


def _loss_and_grads(Wt, bt, Xt, A, rt, wn, wd):
    """The objective of :func:`train_linearised` ``(G,)`` and its gradients, by hand (backpropagation
    written out: no autograd graph, every activation overwritten in place). Samples are the last axis:
    ``Wt[i] (G, b, a)`` the transposed weights, ``bt[i] (G, b, 1)``, ``Xt (G, F, N)``, ``rt (G, R, N)``,
    ``wn (G, 1, N)``; ``tests/test_nets.py`` checks the gradients against autograd."""
    last = len(Wt) - 1
    hs = [Xt]
    for i, (W, b) in enumerate(zip(Wt, bt)):
        a = torch.baddbmm(b, W, hs[-1])
        hs.append(_tanh_(a) if i < last else a)
    res = rt + _rows(A, hs[-1])
    decay = [(W * W).sum((1, 2)) for W in Wt]
    loss = (res * res * wn).sum((1, 2)) + wd * sum(decay)
    delta = _rows_transposed(A, res.mul_(2.0 * wn))  # dL / d output, (G, O, N)
    gW, gb = [None] * len(Wt), [None] * len(Wt)
    for i in range(last, -1, -1):
        h = hs[i]
        gW[i] = (delta @ h.transpose(1, 2)).add_(Wt[i] * (2.0 * wd[:, None, None]))
        gb[i] = delta.sum(-1, keepdim=True)
        if i > 0:
            # dL / d h_i, then through h_i = tanh(a_i): times 1 - h_i^2, in one fused kernel (7x faster
            # than the three elementwise passes it replaces)
            delta = torch.ops.aten.tanh_backward(Wt[i].transpose(1, 2) @ delta, h)
    return loss, gW, gb


def train_linearised(X: torch.Tensor, A: torch.Tensor, r: torch.Tensor, w: torch.Tensor, net: StackedMLP,
                     weight_decay: torch.Tensor, *, steps: int = 400, lr: float = 2e-2, tol: float = 1e-5,
                     check: int = 25, groups: torch.Tensor | None = None, race: int | None = None,
                     dtype=torch.float32) -> TrainedNets:
    """Adam on ``sum_n w_n |r_n + A_n o_n|^2 + wd sum_i |W_i|^2`` for every member at once.

    Args:
        X: features ``(G, N, F)``. A: ``(G, N, R, O)`` or one shared ``(R, O)``. r: ``(G, N, R)``.
            w: sample weights ``(G, N)``, normalised per member (a held-out sample has weight 0).
        net: the start (:func:`init_mlp`, or a previous fit to continue).
        weight_decay: ``(G,)``.
        steps: the most Adam steps, learning rate cosine-annealed from ``lr`` to 0 over them.
        tol: a member stops when its loss fell by less than ``tol`` (relative) over the last ``check``
            steps; stopped members leave the batch, so the remaining ones run faster.
        groups, race: restarts raced: members with the same ``groups`` id ``(G,)`` are restarts of one
            problem, and after ``race`` steps (a multiple of ``check``) only the one of lowest loss goes on
            (``TrainedNets.survived``); the others stop there.
        dtype: the training arithmetic (float32: these networks need no more, and its products run
            several times faster on CPU); the trained stack is returned in float64.
    """
    G = X.shape[0]
    Xt = X.to(dtype).transpose(1, 2).contiguous()
    rt = r.to(dtype).transpose(1, 2).contiguous()
    At = A.to(dtype) if A.ndim == 2 else A.to(dtype).permute(0, 2, 3, 1).contiguous()
    wt = w.to(dtype)
    wn = (wt / wt.sum(-1, keepdim=True).clamp_min(1e-30))[:, None, :]
    wd = weight_decay.to(dtype).reshape(G)
    n_w = len(net.weights)
    # copies (never views: a (G, 1, b) bias transposed is already "contiguous"), as Adam updates them in place
    params = [t.transpose(1, 2).to(dtype=dtype, memory_format=torch.contiguous_format, copy=True)
              for t in net.weights + net.biases]
    m1 = [torch.zeros_like(p) for p in params]
    m2 = [torch.zeros_like(p) for p in params]
    b1, b2, eps = 0.9, 0.999, 1e-8
    final = [p.clone() for p in params]
    dev = X.device
    loss_out = torch.zeros(G, dtype=torch.float64, device=dev)
    steps_out = torch.full((G,), steps, dtype=torch.long, device=dev)
    active = torch.arange(G, device=dev)
    survived = torch.ones(G, dtype=torch.bool, device=dev)
    previous = None
    for t in range(1, steps + 1):
        loss, gW, gb = _loss_and_grads(params[:n_w], params[n_w:], Xt, At, rt, wn, wd)
        rate = lr * 0.5 * (1.0 + math.cos(math.pi * (t - 1) / steps))
        c1, c2 = 1 - b1 ** t, 1 - b2 ** t
        for p, g, m, v in zip(params, gW + gb, m1, m2):
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(m, (v / c2).sqrt_().add_(eps), value=-rate / c1)
        if t % check and t != steps:
            continue
        done = torch.zeros_like(loss, dtype=torch.bool) if previous is None else previous - loss <= tol * previous
        if t == steps:
            done[:] = True
        if race is not None and t == race and groups is not None:
            g = groups[active]
            best = torch.full((int(groups.max()) + 1,), float("inf"), dtype=loss.dtype, device=dev).scatter_reduce(
                0, g, loss, "amin")
            winner = torch.zeros_like(done)
            for grp in g.unique():  # the first member of lowest loss in each group
                idx = torch.nonzero((g == grp) & (loss == best[grp]))[0, 0]
                winner[idx] = True
            survived[active[~winner]] = False
            done |= ~winner
        if bool(done.any()):
            idx = active[done]
            for f, p in zip(final, params):
                f[idx] = p[done]
            loss_out[idx] = loss[done].double()
            steps_out[idx] = t
            keep = ~done
            active, loss = active[keep], loss[keep]
            if active.numel() == 0:
                break
            params = [p[keep] for p in params]
            m1, m2 = [m[keep] for m in m1], [v[keep] for v in m2]
            Xt, rt, wn, wd = Xt[keep], rt[keep], wn[keep], wd[keep]
            At = At if At.ndim == 2 else At[keep]
        previous = loss
    final = [f.transpose(1, 2).double() for f in final]
    return TrainedNets(StackedMLP(tuple(final[:n_w]), tuple(final[n_w:])), loss_out, steps_out, survived)
