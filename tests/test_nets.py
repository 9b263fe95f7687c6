"""torchcal.nets: the hand-written backpropagation against autograd, padding and batch independence,
early stopping and raced restarts."""

import pytest
import torch

from torchcal.nets import StackedMLP, _loss_and_grads, init_mlp, train_linearised

F, R, O = 5, 4, 3


def problem(G=3, N=40, seed=0, shared=False):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(G, N, F, generator=g, dtype=torch.float64)
    A = torch.randn(R, O, generator=g, dtype=torch.float64) if shared else \
        torch.randn(G, N, R, O, generator=g, dtype=torch.float64)
    r = torch.randn(G, N, R, generator=g, dtype=torch.float64)
    w = torch.rand(G, N, generator=g, dtype=torch.float64)
    return X, A, r, w


def autograd_objective(net: StackedMLP, X, A, r, w, wd):
    """The objective written plainly (torch.tanh, samples in the middle), differentiated by autograd."""
    Ws = [t.clone().requires_grad_(True) for t in net.weights]
    bs = [t.clone().requires_grad_(True) for t in net.biases]
    h = X
    for i, (W, b) in enumerate(zip(Ws, bs)):
        h = h @ W + b
        if i < len(Ws) - 1:
            h = torch.tanh(h)
    Ab = A.expand(X.shape[:2] + A.shape[-2:]) if A.ndim == 2 else A
    res = r + (Ab @ h[..., None])[..., 0]
    wn = w / w.sum(-1, keepdim=True)
    loss = (res.pow(2).sum(-1) * wn).sum(-1) + wd * sum((W * W).sum((1, 2)) for W in Ws)
    grads = torch.autograd.grad(loss.sum(), Ws + bs)
    return loss.detach(), grads


@pytest.mark.parametrize("shared", [False, True])
def test_hand_written_gradients_match_autograd(shared):
    X, A, r, w = problem(shared=shared)
    net = init_mlp(F, 6, O, [1, 2, 3], dtype=torch.float64)
    # a trained-looking net: nonzero output layer and biases
    g = torch.Generator().manual_seed(9)
    net = StackedMLP(tuple(W + 0.3 * torch.randn(W.shape, generator=g, dtype=W.dtype) for W in net.weights),
                     tuple(b + 0.3 * torch.randn(b.shape, generator=g, dtype=b.dtype) for b in net.biases))
    wd = torch.tensor([1e-3, 0.0, 0.1], dtype=torch.float64)
    loss_ref, grads_ref = autograd_objective(net, X, A, r, w, wd)
    Wt = [W.transpose(1, 2).contiguous() for W in net.weights]
    bt = [b.transpose(1, 2).contiguous() for b in net.biases]
    At = A if shared else A.permute(0, 2, 3, 1).contiguous()
    wn = (w / w.sum(-1, keepdim=True))[:, None, :]
    loss, gW, gb = _loss_and_grads(Wt, bt, X.transpose(1, 2).contiguous(), At, r.transpose(1, 2).contiguous(), wn, wd)
    scale = float(loss_ref.abs().max())
    assert torch.allclose(loss, loss_ref, rtol=1e-12, atol=1e-14 * scale)
    for mine, ref in zip(gW + gb, grads_ref):
        # transposed back to the (G, a, b) / (G, 1, b) layout
        assert torch.allclose(mine.transpose(1, 2), ref, rtol=1e-10, atol=1e-12 * float(ref.abs().max()) + 1e-15)


def test_padded_member_trains_as_it_would_alone():
    """A 3-unit member in a stack as wide as an 8-unit one: its extra units stay exactly zero and it ends
    where it would have ended in a stack of its own width."""
    X, A, r, w = problem(G=2)
    wd = torch.tensor([1e-3, 1e-3], dtype=torch.float64)
    stack = init_mlp(F, [3, 8], O, [5, 6], dtype=torch.float64)
    both = train_linearised(X, A, r, w, stack, wd, steps=60, tol=0.0, dtype=torch.float64)
    alone = train_linearised(X[:1], A[:1], r[:1], w[:1], init_mlp(F, 3, O, [5], dtype=torch.float64), wd[:1],
                             steps=60, tol=0.0, dtype=torch.float64)
    Wp, bp = both.net.member(0)
    assert all(float(t.abs().max()) == 0.0 for t in (Wp[0][:, 3:], Wp[1][3:], Wp[1][:, 3:], Wp[2][3:], bp[0][3:], bp[1][3:]))
    Wc, bc = both.net.member(0, hidden=3)
    Wa, ba = alone.net.member(0)
    for mine, ref in zip(Wc + bc, Wa + ba):
        assert torch.allclose(mine, ref, rtol=1e-9, atol=1e-12)


def test_member_result_does_not_depend_on_the_batch():
    X, A, r, w = problem(G=4)
    wd = torch.full((4,), 1e-4, dtype=torch.float64)
    seeds = [11, 12, 13, 14]
    batch = train_linearised(X, A, r, w, init_mlp(F, 5, O, seeds, dtype=torch.float64), wd, steps=80,
                             dtype=torch.float64)
    for g in (0, 3):
        one = train_linearised(X[g:g + 1], A[g:g + 1], r[g:g + 1], w[g:g + 1],
                               init_mlp(F, 5, O, [seeds[g]], dtype=torch.float64), wd[g:g + 1], steps=80,
                               dtype=torch.float64)
        assert int(one.steps[0]) == int(batch.steps[g])
        for mine, ref in zip(batch.net.select(torch.tensor([g])).weights, one.net.weights):
            assert torch.allclose(mine, ref, rtol=1e-9, atol=1e-12)


def test_training_fits_a_smooth_correction_and_stops_early():
    """r = -target, A = I: the networks learn a smooth function of the features; a member whose problem
    is already solved (target 0) stops at the first check after its loss stopped falling."""
    g = torch.Generator().manual_seed(3)
    N = 200
    X = torch.rand(2, N, 2, generator=g, dtype=torch.float64) * 2 - 1
    target = torch.stack([torch.sin(2 * X[0, :, 0]) * X[0, :, 1], torch.zeros(N, dtype=torch.float64)])[..., None]
    r = -target
    A = torch.eye(1, dtype=torch.float64)
    out = train_linearised(X, A, r, torch.ones(2, N, dtype=torch.float64), init_mlp(2, 16, 1, [1, 2]),
                           torch.zeros(2, dtype=torch.float64), steps=800, check=25)
    fitted = out.net(X)
    rms0 = float(target[0].pow(2).mean().sqrt())
    rms = float((fitted[0] - target[0]).pow(2).mean().sqrt())
    assert rms < 0.1 * rms0  # a 16-unit net fits a product of a sine and a line to 10 % (8 % measured)
    assert int(out.steps[1]) <= 50 < int(out.steps[0])
    assert float(fitted[1].abs().max()) == 0.0  # nothing to learn: the zero output layer never moved


def test_raced_restarts_keep_the_best_start_of_each_group():
    X, A, r, w = problem(G=1, N=60)
    K = 5
    rep = lambda t: t.expand((K,) + t.shape[1:])
    seeds = list(range(100, 100 + 2 * K))
    groups = torch.tensor([0] * K + [1] * K)
    Xs, As, rs, ws = (torch.cat([rep(t), rep(t)]) for t in (X, A, r, w))
    wd = torch.full((2 * K,), 1e-3, dtype=torch.float64)
    raced = train_linearised(Xs, As, rs, ws, init_mlp(F, 4, O, seeds, dtype=torch.float64), wd, steps=100, check=10,
                             tol=0.0, groups=groups, race=20, dtype=torch.float64)
    assert raced.survived.reshape(2, K).sum(1).tolist() == [1, 1]
    lost = ~raced.survived
    assert bool((raced.steps[lost] == 20).all()) and bool((raced.steps[raced.survived] == 100).all())
    # every start's loss after 20 of 100 steps: the same schedule, every member stopped at its second check
    at_race = train_linearised(Xs, As, rs, ws, init_mlp(F, 4, O, seeds, dtype=torch.float64), wd, steps=100,
                               check=10, tol=1e9, dtype=torch.float64)
    assert bool((at_race.steps == 20).all())
    for grp in range(2):
        members = torch.arange(2 * K)[groups == grp]
        assert int(members[raced.survived[members]][0]) == int(members[at_race.loss[members].argmin()])
    assert torch.allclose(raced.loss[lost], at_race.loss[lost], rtol=1e-12)


def test_a_float32_step_is_the_float64_step_to_float32_precision():
    """One Adam step in float32 against float64 (later steps part: a nonconvex fit amplifies rounding, so
    float32 and float64 trajectories of hundreds of steps end at different, equally good, points)."""
    X, A, r, w = problem(G=2, N=80)
    wd = torch.full((2,), 1e-3, dtype=torch.float64)
    net = init_mlp(F, 4, O, [7, 8], dtype=torch.float64)
    f64 = train_linearised(X, A, r, w, net, wd, steps=1, dtype=torch.float64)
    f32 = train_linearised(X, A, r, w, net, wd, steps=1, dtype=torch.float32)
    assert torch.allclose(f32.loss, f64.loss, rtol=1e-5)
    for a32, a64 in zip(f32.net.weights + f32.net.biases, f64.net.weights + f64.net.biases):
        assert torch.allclose(a32, a64, rtol=1e-4, atol=1e-6)


def test_training_leaves_its_start_untouched():
    X, A, r, w = problem(G=2)
    net = init_mlp(F, 4, O, [1, 2], dtype=torch.float64)
    before = [t.clone() for t in net.weights + net.biases]
    train_linearised(X, A, r, w, net, torch.full((2,), 1e-3, dtype=torch.float64), steps=30, dtype=torch.float64)
    assert all(torch.equal(a, b) for a, b in zip(before, net.weights + net.biases))
