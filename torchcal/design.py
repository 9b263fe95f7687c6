"""Optimal experiment design: which of many candidate poses to measure.

``select_poses(model, candidates_q, k, criterion="d")`` picks ``k`` of ``N`` candidate joint
configurations (a real data file's rows, drawn configurations, ...) so that the identification of
the model's parameters is as good as possible, judged at the nominal model before anything is
measured. It works on the per-sample identification Jacobian blocks ``J_i (rows, P)`` of every
candidate (:func:`torchcal.identifiability.sample_jacobian`; 3 rows for a point, ``3 K`` for a
marker body, 6 for a pose), column-scaled by ``column_scale(..., "jac")`` over *all* candidates
(each column of the stacked candidate Jacobian has unit norm), so the criteria are unit-free.

Information matrix of a selection ``S``: ``A(S) = sum_{i in S} J_i^T J_i + lambda I`` with the ridge
``lambda = 1e-9 trace(sum_all J_i^T J_i) / P`` (``1e-9`` with the ``jac`` scaling): it keeps the
early greedy steps (``k rows < P``, a singular sum) well defined and changes the criteria of a
full-rank selection by a relative ~1e-9 / (k / N), i.e. not at all in practice. Every
criterion is *maximised*; with ``lam_1 >= ... >= lam_P`` the eigenvalues of ``A`` (``s_j^2``, the
squared singular values of the stacked scaled Jacobian) and ``m = |S|``:

* ``"d"``: ``log det A`` (D-optimality);
* ``"o1"``: ``(prod s_j)^(1/P) / sqrt(m)`` (Borm & Menq's O1). At fixed ``m`` it ranks exactly like
  ``"d"`` (``log O1 = log det A / 2P - log m / 2``), so its greedy and exchange choices are D's;
* ``"o4"``: ``s_P^2 / s_1`` (noise amplification index, Nahvi & Hollerbach);
* ``"cond"``: ``-log(s_1 / s_P)`` (minus the log condition number);
* ``"test"``: ``-sqrt(mean_t trace(J_t A^-1 J_t^T))`` over test poses ``t`` (their position rows):
  minus the first-order predicted RMS position error at the test poses, per unit measurement noise
  (covariance ``A^-1`` of the estimate for unit, white noise; invariant to the column scaling).

Algorithm (deterministic; ties go to the lowest candidate index):

1. greedy: from the empty set (``"d"``, ``"o1"``) or from the D-greedy set of
   ``ceil(P / rows)`` poses (the other criteria, which are flat on a rank-deficient ``A``), add the
   candidate with the best criterion, evaluated for all candidates at once: for D by the rank
   update ``log det(A + J_c^T J_c) = log det A + log det(I + Y_c^T Y_c)``, ``Y_c = L^-1 J_c^T``
   (``A = L L^T``), batched small ``rows x rows`` determinants; for the others by the
   eigenvalues / solves of every candidate-augmented matrix, ``chunk`` matrices at a time;
2. exchange (Fedorov): over all pairs (selected ``i``, not selected ``c``) evaluate the swap
   ``A - J_i^T J_i + J_c^T J_c`` and accept the best one when it improves the criterion by more than
   a relative 1e-10; stop when none does or after ``max_exchange_rounds`` swaps. For D every pair
   is evaluated exactly with batched Woodbury updates; for the other criteria the pairs are the
   selected poses x the ``pool`` candidates that score best when added to the current design (all
   candidates with ``pool=None``). The exchange never lowers the criterion.

``random_value`` is the mean (``random_sd`` the standard deviation) of the criterion over
``n_random`` random selections of the same size from the same candidates, drawn with ``seed``.

The command ``python -m torchcal design`` (in :mod:`torchcal.cli`) selects poses
from a data file (the output is the selected rows in the file's own format, ready for
``python -m torchcal calibrate --data``) or from drawn configurations (:func:`draw_candidates`).
:class:`torchcal.reproduce.DesignCondition` runs the designed-vs-random experiments of
``experiments/design_*.py``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch

from .errors import UnreachableError, check_choice
from .identifiability import column_scale, identifiable_parameters, sample_jacobian
from .kinematics import random_configurations
from .measurements import Measurements, joint_readings
from .model import as_model
from .plan import draw_wrist_angles, is_puma_like, plan_poses, plan_poses_generic, solve_pose_policy

log = logging.getLogger("torchcal")

__all__ = ["CRITERIA", "CRITERION_FUNCTIONS", "register_criterion", "Design", "select_poses", "select_from_blocks", "design_blocks", "criterion_values",
           "draw_candidates", "position_rows", "RIDGE"]

RIDGE = 1e-9  # relative ridge of the information matrix (module docstring)
_IMPROVE = 1e-10  # relative improvement an exchange must bring


@dataclass(frozen=True)
class Design:
    """A selection of poses (module docstring).

    Attributes:
        indices: selected candidate indices (0-based), in selection order ``(K,)``.
        criterion: the criterion's name. value: its value for the selection (maximised).
        history: the value after the greedy phase, then after each accepted exchange (non-decreasing).
        greedy_history: the value after each greedy addition (O1 may fall as ``m`` grows).
        random_value, random_sd: mean and sd of the criterion over ``n_random`` random selections.
        params: the parameters designed for. n_candidates: ``N``. ridge: the ridge ``lambda``.
        seconds: wall time of the selection (blocks given: greedy + exchange + random baseline).
    """

    indices: tuple[int, ...]
    criterion: str
    value: float
    history: tuple[float, ...]
    greedy_history: tuple[float, ...]
    random_value: float
    random_sd: float
    params: tuple[str, ...]
    n_candidates: int
    ridge: float
    greedy_value: float
    n_exchanges: int
    seconds: float = field(default=0.0, compare=False)

    @property
    def k(self) -> int:
        return len(self.indices)

    def to_dict(self) -> dict:
        return {"criterion": self.criterion, "k": self.k, "value": self.value, "greedy_value": self.greedy_value,
                "random_value": self.random_value, "random_sd": self.random_sd, "n_exchanges": self.n_exchanges,
                "indices": list(self.indices), "params": list(self.params), "seconds": self.seconds}


# ----------------------------------------------------------------------------------------------
# blocks and criteria
# ----------------------------------------------------------------------------------------------
def design_blocks(model, q: torch.Tensor, params: Sequence[str] | None = None, *, scale: torch.Tensor | None = None,
                  x: torch.Tensor | None = None):
    """Scaled per-sample Jacobian blocks ``(N, rows, P)`` of ``q (N, n)``, the parameter names and the
    column scale ``(P,)`` (``column_scale(..., "jac")`` over all ``N`` unless ``scale`` is given)."""
    m = as_model(model)
    params = tuple(identifiable_parameters(m).kept) if params is None else tuple(params)
    J = sample_jacobian(m, q.to(torch.float64), params, x=x)
    if scale is None:
        scale = column_scale(m, params, "jac", J=J.reshape(-1, len(params)))
    return J * scale, params, scale


def position_rows(model, Jt: torch.Tensor) -> torch.Tensor:
    """The position rows of design blocks ``Jt (N, rows, P)``: the first 3 of a pose's 6, all of the others."""
    return Jt[:, :3] if as_model(model).kind == "pose" else Jt


def _logdet_pd(A: torch.Tensor) -> torch.Tensor:
    """``log det`` of symmetric positive definite ``A (..., P, P)``; ``-inf`` where not PD."""
    L, info = torch.linalg.cholesky_ex(A)
    ld = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return torch.where(info == 0, ld, torch.full_like(ld, -math.inf))


def _logdet_small(M: torch.Tensor) -> torch.Tensor:
    """``log det`` of many small SPD matrices ``(..., r, r)`` by Gaussian elimination vectorised over
    the batch (much faster than batched LAPACK for r <= ~12); ``-inf`` where a pivot is not > 0."""
    M = M.clone()
    r = M.shape[-1]
    prod = M.new_ones(M.shape[:-2])  # product of the pivots (r small: no overflow), one log
    ok = torch.ones(M.shape[:-2], dtype=torch.bool, device=M.device)
    for j in range(r):
        d = M[..., j, j]
        ok &= d > 0
        dd = torch.where(d > 0, d, torch.ones_like(d))
        prod = prod * dd
        if j + 1 < r:
            v = M[..., j + 1:, j] / dd[..., None]
            M[..., j + 1:, j + 1:] -= v[..., :, None] * M[..., j, None, j + 1:]
    ld = torch.log(prod)
    return torch.where(ok, ld, torch.full_like(ld, -math.inf))


def _d_optimal(A, m, G):
    return _logdet_pd(A)


def _o1(A, m, G):
    return torch.exp(_logdet_pd(A) / (2 * A.shape[-1])) / math.sqrt(m)


def _test(A, m, G):
    if G is None:
        raise ValueError("criterion 'test' needs test poses")
    L, info = torch.linalg.cholesky_ex(A)
    X = torch.cholesky_solve(G.expand(A.shape), L)
    tr = torch.diagonal(X, dim1=-2, dim2=-1).sum(-1).clamp_min(0)
    v = -tr.sqrt()
    return torch.where(info == 0, v, torch.full_like(v, -math.inf))


def _o4(A, m, G):
    lam = torch.linalg.eigvalsh(A).clamp_min(0)
    return lam[..., 0] / lam[..., -1].sqrt()


def _cond(A, m, G):
    lam = torch.linalg.eigvalsh(A).clamp_min(0)
    return -0.5 * (torch.log(lam[..., -1]) - torch.log(lam[..., 0].clamp_min(1e-300)))


# criterion name -> f(A (..., P, P) information matrices (ridge included), m poses, G test matrix or None) ->
# (...) values, larger is better; register_criterion adds one
CRITERION_FUNCTIONS = {"d": _d_optimal, "o1": _o1, "o4": _o4, "cond": _cond, "test": _test}
CRITERIA = tuple(CRITERION_FUNCTIONS)  # the built-in criteria (register_criterion adds more)


def register_criterion(name: str, fn) -> None:
    """Make ``fn(A, m, G) -> values`` (module docstring's criteria: ``A (..., P, P)`` the scaled information
    matrices of ``m`` poses, ridge included, ``G`` the test poses' matrix or None; larger is better) known as
    ``name`` to :func:`select_poses`, :func:`select_from_blocks` and ``design --criterion``. Selection uses the
    generic greedy and exchange steps (rank-one shortcuts exist for ``"d"`` only)."""
    CRITERION_FUNCTIONS[str(name)] = fn


def criterion_values(A: torch.Tensor, m: int, criterion: str, G: torch.Tensor | None = None) -> torch.Tensor:
    """The criterion of information matrices ``A (..., P, P)`` (ridge included) of ``m`` poses;
    ``G (P, P)`` the test poses' ``sum J_t^T J_t / n_t`` for ``"test"``. Larger is better."""
    check_choice("criterion", criterion, tuple(CRITERION_FUNCTIONS))
    return CRITERION_FUNCTIONS[criterion](A, m, G)


def _info(Js: torch.Tensor, idx, ridge: float) -> torch.Tensor:
    B = Js[list(idx)]
    P = Js.shape[-1]
    return torch.einsum("nrp,nrq->pq", B, B) + ridge * torch.eye(P, dtype=Js.dtype, device=Js.device)


def _argmax(v: torch.Tensor) -> int:
    return int(torch.argmax(v))  # the first maximum


def _chunks(n: int, chunk: int):
    for a in range(0, n, chunk):
        yield a, min(n, a + chunk)


def _d_gains(A: torch.Tensor, Js: torch.Tensor, chunk: int) -> torch.Tensor:
    """``log det(A + J_c^T J_c) - log det A`` for every candidate ``c``, ``(N,)``."""
    N, r, P = Js.shape
    L = torch.linalg.cholesky(A)
    out = torch.empty(N, dtype=Js.dtype, device=Js.device)
    eye = torch.eye(r, dtype=Js.dtype, device=Js.device)
    for a, b in _chunks(N, chunk):
        Y = torch.linalg.solve_triangular(L, Js[a:b].reshape(-1, P).T, upper=False).T.reshape(b - a, r, P)
        out[a:b] = _logdet_small(eye + (Y[:, :, None, :] * Y[:, None, :, :]).sum(-1))
    return out


def _generic_add(A: torch.Tensor, m: int, Js: torch.Tensor, cand: torch.Tensor, criterion: str, G, chunk: int):
    JtJ = Js.mT @ Js  # (N, P, P)
    out = torch.empty(len(cand), dtype=Js.dtype, device=Js.device)
    for a, b in _chunks(len(cand), chunk):
        out[a:b] = criterion_values(A + JtJ[cand[a:b]], m + 1, criterion, G)
    return out


def _greedy(Js, k, criterion, G, ridge, chunk, start=()):
    N, r, P = Js.shape
    sel = list(start)
    A = _info(Js, sel, ridge)
    hist = []
    while len(sel) < k:
        free = torch.ones(N, dtype=torch.bool, device=Js.device)
        free[sel] = False
        if criterion in ("d", "o1"):
            g = _d_gains(A, Js, chunk)
            g[~free] = -math.inf
            c = _argmax(g)
        else:
            cand = free.nonzero()[:, 0]
            v = _generic_add(A, len(sel), Js, cand, criterion, G, chunk)
            c = int(cand[_argmax(v)])
        sel.append(c)
        A = _info(Js, sel, ridge)
        hist.append(float(criterion_values(A, len(sel), criterion, G)))
    return sel, hist


def _d_swaps(A: torch.Tensor, Js: torch.Tensor, sel: list[int], chunk: int) -> torch.Tensor:
    """``log det(A - J_i^T J_i + J_c^T J_c) - log det A`` for every selected position ``i`` and every
    candidate ``c``, ``(K, N)`` (Woodbury; see the module docstring)."""
    N, r, P = Js.shape
    L = torch.linalg.cholesky(A)
    Y = torch.linalg.solve_triangular(L, Js.reshape(-1, P).T, upper=False).T.reshape(N, r, P)  # rows of L^-1 J^T
    eye = torch.eye(r, dtype=Js.dtype, device=Js.device)
    Yi = Y[sel]  # (K, r, P)
    Mi = eye - (Yi[:, :, None, :] * Yi[:, None, :, :]).sum(-1)  # I - Y_i^T Y_i  (K, r, r)
    rm = _logdet_small(Mi)  # log det(A_-i) - log det A
    R = torch.linalg.cholesky(torch.linalg.inv(Mi))  # Minv = R R^T
    Z = (R.mT @ Yi).reshape(-1, P)  # (K r, P): rows of (Y_i R)^T
    K = len(sel)
    out = torch.empty(K, N, dtype=Js.dtype, device=Js.device)
    cc_all = eye + (Y[:, :, None, :] * Y[:, None, :, :]).sum(-1)  # (N, r, r)
    step = max(1, chunk // max(1, K))
    for a, b in _chunks(N, step):
        W = (Y[a:b].reshape(-1, P) @ Z.T).reshape(b - a, r, K, r).permute(2, 0, 1, 3)  # (K, n, r, r) = Y_c^T Y_i R
        T = (W[..., :, None, :] * W[..., None, :, :]).sum(-1)
        out[:, a:b] = rm[:, None] + _logdet_small(cc_all[None, a:b] + T)
    return out


def _exchange(Js, sel, criterion, G, ridge, chunk, rounds, pool):
    N, r, P = Js.shape
    A = _info(Js, sel, ridge)
    value = float(criterion_values(A, len(sel), criterion, G))
    hist = [value]
    n_swaps = 0
    JtJ = Js.mT @ Js if criterion not in ("d", "o1") else None
    while n_swaps < rounds:
        free = torch.ones(N, dtype=torch.bool, device=Js.device)
        free[sel] = False
        if criterion in ("d", "o1"):
            g = _d_swaps(A, Js, sel, chunk)
            g[:, ~free] = -math.inf
            flat = _argmax(g.reshape(-1))
            i, c = divmod(flat, N)
            best_gain = float(g[i, c])
            if not best_gain > _IMPROVE * max(1.0, abs(value)):
                break
        else:
            cand = free.nonzero()[:, 0]
            if pool is not None and len(cand) > pool:
                add = _generic_add(A, len(sel), Js, cand, criterion, G, chunk)
                order = torch.argsort(-add, stable=True)[:pool]
                cand = cand[torch.sort(order).values]
            K, M = len(sel), len(cand)
            pairs = torch.empty(K * M, dtype=Js.dtype, device=Js.device)
            ii = torch.arange(K, device=Js.device).repeat_interleave(M)
            cc = cand.repeat(K)
            selt = torch.tensor(sel, device=Js.device)
            for a, b in _chunks(K * M, chunk):
                pairs[a:b] = criterion_values(A - JtJ[selt[ii[a:b]]] + JtJ[cc[a:b]], len(sel), criterion, G)
            j = _argmax(pairs)
            if not float(pairs[j]) - value > _IMPROVE * max(1.0, abs(value)):
                break
            i, c = int(ii[j]), int(cc[j])
        new = list(sel)
        new[i] = c
        A_new = _info(Js, new, ridge)
        v_new = float(criterion_values(A_new, len(new), criterion, G))
        log.info("design: exchange %d: candidate %d for %d, %s %.6g -> %.6g", n_swaps + 1, c, sel[i], criterion,
                 value, v_new)
        if not v_new > value:  # rounding: the exact value does not improve
            break
        sel, A, value = new, A_new, v_new
        hist.append(value)
        n_swaps += 1
    return sel, hist, n_swaps


def _random_baseline(Js, k, criterion, G, ridge, seed, n_random):
    N = Js.shape[0]
    g = torch.Generator().manual_seed(seed)
    draws = [torch.randperm(N, generator=g, device=g.device)[:k].tolist() for _ in range(n_random)]
    A = torch.stack([_info(Js, idx, ridge) for idx in draws])
    v = criterion_values(A, k, criterion, G)
    v = v[torch.isfinite(v)]
    if v.numel() == 0:
        return -math.inf, 0.0
    return float(v.mean()), float(v.std()) if v.numel() > 1 else 0.0


def select_from_blocks(Js: torch.Tensor, k: int, *, criterion: str = "d", test_blocks: torch.Tensor | None = None,
                       params: Sequence[str] = (), seed: int = 0, exchange: bool = True,
                       max_exchange_rounds: int = 200, chunk: int = 4096, pool: int | None = 64,
                       n_random: int = 32) -> Design:
    """:func:`select_poses` on given scaled blocks ``Js (N, rows, P)`` (``test_blocks (N_t, rows_t, P)``
    for ``"test"``, scaled alike). ``chunk``: matrices evaluated per batch (the result does not
    depend on it). Module docstring for the algorithm."""
    check_choice("criterion", criterion, tuple(CRITERION_FUNCTIONS))
    t0 = time.perf_counter()
    Js = Js.to(torch.float64)
    N, r, P = Js.shape
    if not 1 <= k <= N:
        raise ValueError(f"select: k must lie in 1..{N} (the number of candidates), got {k}")
    if not bool(torch.isfinite(Js).all()):
        raise ValueError("the candidates' Jacobian holds NaN/Inf; check the candidate poses")
    G = None
    if criterion == "test":
        if test_blocks is None:
            raise ValueError("criterion 'test' needs test poses (test_q / --test-poses)")
        Tb = test_blocks.to(torch.float64)
        G = torch.einsum("nrp,nrq->pq", Tb, Tb) / Tb.shape[0]
    total = torch.einsum("nrp,nrp->", Js, Js)
    ridge = RIDGE * float(total) / P if float(total) > 0 else RIDGE
    start = ()
    if criterion not in ("d", "o1"):
        n0 = min(k, -(-P // r))
        start, _ = _greedy(Js, n0, "d", None, ridge, chunk)
    sel, ghist = _greedy(Js, k, criterion, G, ridge, chunk, start)
    if len(ghist) < 1:  # k == n0: the seed set itself
        ghist = [float(criterion_values(_info(Js, sel, ridge), k, criterion, G))]
    n_sw = 0
    if exchange and k < N:
        sel, hist, n_sw = _exchange(Js, sel, criterion, G, ridge, chunk, max_exchange_rounds, pool)
    else:
        hist = [ghist[-1]]
    rv, rsd = _random_baseline(Js, k, criterion, G, ridge, seed, n_random)
    return Design(indices=tuple(sel), criterion=criterion, value=hist[-1], history=tuple(hist),
                  greedy_history=tuple(ghist), random_value=rv, random_sd=rsd, params=tuple(params), n_candidates=N,
                  ridge=ridge, greedy_value=ghist[-1], n_exchanges=n_sw, seconds=time.perf_counter() - t0)


def _as_readings(q) -> torch.Tensor:
    """Joint readings as float64 where they are (a list or array: on the CPU)."""
    return q.to(torch.float64) if isinstance(q, torch.Tensor) else torch.as_tensor(q, dtype=torch.float64, device="cpu")


def select_poses(model, candidates_q, k: int, *, criterion: str = "d", params: Sequence[str] | None = None,
                 test_q: torch.Tensor | None = None, seed: int = 0, exchange: bool = True,
                 max_exchange_rounds: int = 200, chunk: int = 4096, pool: int | None = 64,
                 n_random: int = 32) -> Design:
    """Select ``k`` of the candidate poses for calibrating ``model`` (module docstring).

    Args:
        model: a :class:`~torchcal.model.CalibrationModel` (any measurement setup) or a chain.
        candidates_q: ``(N, n_joints)`` rad, or :class:`~torchcal.measurements.Measurements` (its joint
            readings in the chain's order).
        k: poses to select. criterion: one of :data:`CRITERIA` (all maximised).
        params: parameters to design for (default: the model's identifiable set,
            :func:`~torchcal.identifiability.identifiable_parameters`).
        test_q: evaluation poses for ``"test"`` (default: the candidates themselves).
        seed: seed of the random-selection baseline. exchange: run the exchange phase.
        max_exchange_rounds: at most this many accepted swaps. chunk: matrices per batch.
        pool: candidates per exchange round for criteria other than D (None: all).
        n_random: random selections of the baseline.

    Returns:
        :class:`Design` (``seconds`` includes the Jacobians).
    """
    t0 = time.perf_counter()
    check_choice("criterion", criterion, tuple(CRITERION_FUNCTIONS))  # before any Jacobian is built
    m = as_model(model)
    if isinstance(candidates_q, Measurements):
        candidates_q = joint_readings(m.chain, candidates_q)
    q = _as_readings(candidates_q)
    if q.ndim != 2 or q.shape[1] != m.n_joints:
        raise ValueError(f"candidates must have shape (N, {m.n_joints}), got {tuple(q.shape)}")
    Js, params, scale = design_blocks(m, q, params)
    Tb = None
    if criterion == "test":
        Tb = Js if test_q is None else design_blocks(m, _as_readings(test_q), params,
                                                   scale=scale)[0]
        Tb = position_rows(m, Tb)
    d = select_from_blocks(Js, k, criterion=criterion, test_blocks=Tb, params=params, seed=seed, exchange=exchange,
                           max_exchange_rounds=max_exchange_rounds, chunk=chunk, pool=pool, n_random=n_random)
    return replace(d, seconds=time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------
# candidates
# ----------------------------------------------------------------------------------------------
def _box_points_inside(box, n, g):
    lo = torch.tensor(box.lo, dtype=torch.float64, device=g.device)
    hi = torch.tensor(box.hi, dtype=torch.float64, device=g.device)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64, device=g.device)


def draw_candidates(chain, n: int, seed: int = 0, box=None, *, inside: bool = False,
                    max_rounds: int = 20) -> torch.Tensor:
    """``n`` candidate configurations ``(n, n_joints)`` rad.

    ``box=None``: uniform inside the joint limits (generator seeded with ``seed``). With a
    :class:`~torchcal.plan.Box`: its surface points in layers reached by :func:`~torchcal.plan.plan_poses`
    (``inside=False``), or points uniform inside the box (``inside=True``), reached by the PUMA pose
    policy (the paper's chain) or the generic IK; unreachable points are replaced by new draws
    (up to ``max_rounds`` times, then a ValueError).
    """
    if n < 1:
        raise ValueError(f"draw_candidates: n must be >= 1, got {n}")
    g = torch.Generator().manual_seed(seed)
    if box is None:
        return random_configurations(chain, n, g)
    if not inside:
        return plan_poses(chain, box, n, seed=seed).q
    out = []
    have = 0
    for _ in range(max_rounds):
        need = n - have
        if need <= 0:
            break
        m = need + need // 4 + 4
        pts = _box_points_inside(box, m, g)
        if is_puma_like(chain):
            q, found = solve_pose_policy(chain, pts, draw_wrist_angles(m, g))
            q = q[found]
        else:
            try:
                seed_k = int(torch.randint(0, 2**31 - 1, (1,), generator=g, device=g.device))
                q = plan_poses_generic(chain, pts, seed=seed_k)
            except UnreachableError:
                keep = []
                for i in range(m):  # slow path: keep what one point at a time reaches
                    try:
                        keep.append(plan_poses_generic(chain, pts[i:i + 1], seed=seed + i))
                    except UnreachableError:
                        pass
                q = torch.cat(keep) if keep else torch.zeros(0, chain.n_joints, dtype=torch.float64, device="cpu")
        out.append(q[:need])
        have += min(need, q.shape[0])
    if have < n:
        raise ValueError(f"draw_candidates: only {have} of {n} points inside box {box.name!r} could be reached")
    return torch.cat(out)[:n]
