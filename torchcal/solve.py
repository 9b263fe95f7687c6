"""Batched nonlinear least squares: Levenberg-Marquardt and Gauss-Newton, one status per problem.

``B`` independent problems ``min_x 0.5 ||r_b(x_b)||^2`` with parameters ``x (B, P)`` and
residuals ``r (B, M)`` are solved together: every problem has its own damping ``mu``, its own
acceptance of steps and its own stopping test, and stops (is frozen) on its own. A problem that
fails -- non-finite residuals, a system that cannot be solved, no progress -- is marked in
``status`` and does not disturb the others.

Levenberg-Marquardt is eq. 18 of the paper with the transpose the printed equation drops,
``(J^T J + mu D) dx = -J^T r``, and Marquardt's schedule per problem: ``mu_0 = 1e-3``, multiplied
by ``factor`` on a rejected step and divided by it on an accepted one (``2.5 < factor <= 10``).
``D = I`` (``damping="identity"``) or ``D = diag(J^T J)`` (``damping="marquardt"``). The solver
works in scaled variables ``z = x / scale`` (column scaling ``J_z = J diag(scale)``) and reports
in the caller's units. Gauss-Newton takes the minimum-norm least-squares step
(``torch.linalg.lstsq``, gelsd), so rank-deficient problems give no NaN.

Gauss-Newton never takes a step that raises the cost: where the full step does not lower it, a
backtracking line search halves the step (up to ``GN_HALVINGS`` times) until the cost falls; a
problem where no halved step lowers it stops with ``NO_PROGRESS`` (``NONFINITE`` if the shortest
trial still gave NaN/Inf residuals). In both methods a trial step with non-finite residuals is a
rejected step (a step that is just too long recovers with more damping or a shorter step); a
problem ends ``NONFINITE`` when the residuals or the Jacobian at an accepted point are non-finite,
or when its last, most damped (or most halved) trial step still gave non-finite residuals.

Stopping tests follow SciPy/MINPACK names: ``ftol`` (relative reduction of the cost on an
accepted step, ``0 <= cost_old - cost_new <= ftol cost_old``; for Gauss-Newton only on a full,
not a halved, step: a halved step means the linear model did not fit), ``xtol``
(``||dz|| <= xtol (xtol + ||z||)``), ``gtol`` (the largest cosine between the residual and a
Jacobian column) and ``max_iter``. ``noise_tol`` (off by default) stops a problem at the noise
level of its data: when the full Gauss-Newton step would lower the cost by a change of chi^2 of at
most ``noise_tol``, ``g^T (J^T J)^+ g / sigma^2 <= noise_tol`` with ``sigma^2 = |r|^2 / (M - n_free)``
the residual variance -- the squared length of the remaining step in units of the parameters'
standard deviations. ``noise_tol = 1e-4`` stops when no step could move any parameter combination by
more than 1 % of its standard deviation: on real data, whose weakly determined directions make LM
crawl with ftol far below the noise, it ends the fit where more iterations change nothing that
matters. It is tested before every step and once more at ``max_iter`` (status ``NOISE``).
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import torch

from .errors import ShapeError, check_choice, check_floating

__all__ = ["Status", "SolverResult", "least_squares", "autograd_jacobian", "singular_values", "numerical_rank",
           "condition_number", "rank_rtol"]

log = logging.getLogger("torchcal")

GN_HALVINGS = 30  # step halvings of the Gauss-Newton line search before NO_PROGRESS

_NONFINITE_TRIAL = ("the residuals became NaN/Inf near the current parameters: every trial step, down to the "
                    "shortest (most damped or halved), gave non-finite residuals; x is the last finite point. "
                    "Check the model's domain and the data of this problem")


class Status(IntEnum):
    """Per-problem outcome; positive values are success (as SciPy's ``least_squares``)."""

    MAX_ITER = 0
    GTOL = 1
    FTOL = 2
    XTOL = 3
    FTOL_XTOL = 4
    NONFINITE = -2
    SINGULAR = -3
    NO_PROGRESS = -4
    RANK_DEFICIENT = -5
    NOISE = 5

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.MAX_ITER: "the maximum number of iterations was reached before convergence",
    Status.GTOL: "gtol: the residual is orthogonal to the Jacobian columns",
    Status.FTOL: "ftol: the relative reduction of the cost is below ftol",
    Status.XTOL: "xtol: the step is small relative to the parameters",
    Status.FTOL_XTOL: "ftol and xtol are both satisfied",
    Status.NOISE: "converged at the noise level: the full Gauss-Newton step would change chi^2 by less than "
    "noise_tol (no parameter combination would move by more than sqrt(noise_tol) of its standard deviation)",
    Status.NONFINITE: "residuals or Jacobian became NaN/Inf; check the data of this problem",
    Status.SINGULAR: "the normal equations could not be solved",
    Status.NO_PROGRESS: "no step lowered the cost: the damping grew past mu_max (LM) or the halved "
    "Gauss-Newton step never lowered it (GN); the Jacobian may be wrong or the problem at its rounding floor",
    Status.RANK_DEFICIENT: "converged, but the Jacobian of the free parameters is rank deficient: "
    "some parameters are not identifiable from these data (see torchcal.identifiability)",
}


@dataclass(frozen=True)
class SolverResult:
    """Outcome of :func:`least_squares`, one entry per problem.

    Attributes:
        x: solution, ``(B, P)``, in the caller's units.
        cost: ``0.5 ||r||^2`` at ``x``, ``(B,)``.
        status: :class:`Status` codes, ``(B,)`` long.
        n_iter: iterations taken, ``(B,)``.
        nfev: residual evaluations, ``(B,)``.
        njev: Jacobian evaluations, ``(B,)``.
        rank: numerical rank of the scaled Jacobian of the free parameters at ``x``, ``(B,)``.
        n_free: number of free parameters, ``(B,)``.
        mu: final damping, ``(B,)``.
        singular_values: of the scaled Jacobian of the free parameters at ``x``, descending,
            ``(B, P)`` (fixed columns give zeros at the end).
        cost_history: ``(B, max_iter + 1)`` cost after every iteration (NaN once stopped), or None.
        jac: Jacobian at the last linearisation point, ``(B, M, P)`` in the caller's units, or None.
            A problem that stops on ftol/xtol keeps the Jacobian from before its final (converged)
            step rather than paying one more evaluation; rank and singular values refer to it.
        details: ``B`` strings refining the status's message ("" where the status says it all), or None.
    """

    x: torch.Tensor
    cost: torch.Tensor
    status: torch.Tensor
    n_iter: torch.Tensor
    nfev: torch.Tensor
    njev: torch.Tensor
    rank: torch.Tensor
    n_free: torch.Tensor
    mu: torch.Tensor
    singular_values: torch.Tensor | None = None
    cost_history: torch.Tensor | None = None
    jac: torch.Tensor | None = None
    details: tuple[str, ...] | None = None

    @property
    def success(self) -> torch.Tensor:
        """``(B,)`` bool: converged by ftol, xtol or gtol and full rank."""
        return self.status > 0

    @property
    def messages(self) -> list[str]:
        """One message per problem: the status's, or a more specific one where the solver has it
        (``details``, e.g. residuals that became NaN/Inf near the current parameters)."""
        d = self.details or ("",) * len(self.status)
        return [d[b] or Status(int(s)).message for b, s in enumerate(self.status)]


def autograd_jacobian(fun: Callable[[torch.Tensor], torch.Tensor]):
    """``x -> (r, J)`` for a batched residual ``fun`` whose problem ``b`` depends only on ``x[b]``:
    ``P`` forward-mode passes (one per parameter), vmapped."""
    from torch.func import jvp, vmap

    def jac(x):
        P = x.shape[-1]
        basis = torch.eye(P, dtype=x.dtype, device=x.device)[:, None, :].expand(P, *x.shape)
        r = fun(x)
        J = vmap(lambda t: jvp(fun, (x,), (t,))[1])(basis)  # (P, B, M)
        return r, J.movedim(0, -1)

    return jac


def _takes_idx(f) -> bool:
    """Whether a residual/Jacobian callable accepts ``idx`` (then only active problems are computed)."""
    try:
        return "idx" in inspect.signature(f).parameters
    except (TypeError, ValueError):
        return False


def _finite_rows(J: torch.Tensor) -> torch.Tensor:
    """``(B,)``: True where problem ``b``'s ``J[b]`` has no NaN/Inf. A NaN/Inf makes the sum non-finite;
    only problems whose sum is not finite (or overflowed from huge finite entries) are checked entry by entry."""
    ok = torch.isfinite(J.sum(tuple(range(1, J.ndim))))
    if not bool(ok.all()):
        ok = ok.clone()
        ok[~ok] = torch.isfinite(J[~ok]).flatten(1).all(-1)
    return ok


def singular_values(J: torch.Tensor, gram: torch.Tensor | None = None) -> torch.Tensor:
    """Singular values of ``J (..., M, P)``, descending, ``(..., P)``.

    From the eigenvalues of ``J^T J`` (several times faster than an SVD for many small
    problems; pass ``gram = J^T J`` when it is at hand), accurate while ``s_min / s_max > 1e-6``;
    where it is not, an SVD of ``J`` recomputes them, so exact rank deficiencies are still
    resolved to ``eps``.
    """
    lam = torch.linalg.eigvalsh(J.transpose(-1, -2) @ J if gram is None else gram).flip(-1)
    s = lam.clamp_min(0).sqrt()
    weak = s[..., -1] <= 1e-6 * s[..., 0]
    if bool(weak.any()):
        s = s.clone()
        s[weak] = torch.linalg.svdvals(J[weak])
    return s


def rank_rtol(shape, dtype, rtol: float | None = None) -> float:
    """The relative rank tolerance: ``rtol`` or numpy's ``max(M, P) * eps(dtype)``."""
    return rtol if rtol is not None else max(shape) * torch.finfo(dtype).eps


def numerical_rank(s: torch.Tensor, shape, rtol: float | None = None) -> torch.Tensor:
    """Rank from descending singular values ``s (..., P)`` of matrices of ``shape (M, P)``."""
    return (s > s[..., :1] * rank_rtol(shape, s.dtype, rtol)).sum(-1)


def condition_number(s: torch.Tensor, rank: torch.Tensor) -> torch.Tensor:
    """``S_1 / S_r`` (eq. 30) from descending singular values ``s (..., P)`` and the rank ``(...,)``."""
    s_r = torch.gather(s, -1, (rank - 1).clamp_min(0)[..., None])[..., 0]
    return s[..., 0] / s_r


def _at_noise_level(JtJ: torch.Tensor, g: torch.Tensor, free: torch.Tensor, rnorm: torch.Tensor, dof: torch.Tensor,
                    tol: float) -> torch.Tensor:
    """``(n,)`` bool: the full Gauss-Newton step of each problem changes chi^2 by at most ``tol``:
    ``g^T (J^T J)^+ g <= tol |r|^2 / dof`` (scaled ``JtJ (n, P, P)`` and ``g (n, P)`` of the free
    columns, ``free (n, P)`` as 0/1). A ridge of ``10 P eps`` times the largest diagonal entry keeps the
    Cholesky factorisation defined where the data cannot see a direction (``g`` has no part there); a
    problem whose factorisation still fails is never at the noise level. No degrees of freedom left: never.
    The threshold is at least ``100 eps |r|^2``, the rounding of the cost in the problem's dtype."""
    d = torch.diagonal(JtJ, dim1=1, dim2=2)
    ridge = d.amax(-1, keepdim=True).clamp_min(torch.finfo(JtJ.dtype).tiny) * (10 * JtJ.shape[-1] * torch.finfo(JtJ.dtype).eps)
    A = JtJ.clone()
    A.diagonal(dim1=1, dim2=2).add_(ridge * free + (1.0 - free))
    L, info = torch.linalg.cholesky_ex(A)
    ok = info == 0
    if not bool(ok.all()):
        L = torch.where(ok[:, None, None], L, torch.eye(JtJ.shape[-1], dtype=JtJ.dtype, device=JtJ.device))
    step = torch.cholesky_solve(g[..., None], L)[..., 0]
    dec = (g * step).sum(-1)
    r2 = rnorm * rnorm
    # and never below what the dtype resolves of the cost: in float32 a chi^2 change of 1e-4 over
    # thousands of rows is below the rounding of |r|^2 (float64: 100 eps |r|^2 is far below tol |r|^2 / dof)
    floor = 100 * torch.finfo(JtJ.dtype).eps * r2
    return ok & (dof > 0) & (dec <= torch.maximum(tol * r2 / dof.clamp_min(1).to(JtJ.dtype), floor))


def least_squares(
    fun: Callable[[torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    jac: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    *,
    initial: tuple[torch.Tensor, torch.Tensor] | None = None,
    method: str = "lm",
    scale: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    damping: str = "identity",
    mu0: float = 1e-3,
    factor: float = 10.0,
    mu_max: float = 1e12,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    max_iter: int = 100,
    noise_tol: float | None = None,
    rank_rtol: float | None = None,
    history: bool = False,
    return_jac: bool = False,
    callback: Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor], None] | None = None,
) -> SolverResult:
    """Solve ``B`` independent nonlinear least-squares problems at once.

    Args:
        fun: residuals, ``x (B, P) -> r (B, M)``; problem ``b`` may depend only on ``x[b]``.
            If ``fun`` and ``jac`` both accept a keyword ``idx``, they are called as
            ``fun(x[idx], idx=idx)`` for the still active problems ``idx`` only (much cheaper
            once most problems have stopped; ``idx=None`` while every problem is active);
            otherwise on the whole batch.
        x0: initial parameters, ``(B, P)``.
        jac: ``x -> (r, J)`` with ``J (B, M, P)`` (it may be an expanded view, e.g. one Jacobian shared by
            every problem; it is copied before the first per-problem update); default
            :func:`autograd_jacobian` of ``fun``.
        initial: ``(r, J)`` at ``x0`` when the caller has them (e.g. from its scaling); default
            ``jac(x0)``.
        method: ``"lm"`` (Levenberg-Marquardt) or ``"gn"`` (Gauss-Newton with a step-halving line
            search: a step that would raise the cost is never taken).
        scale: column scale, ``(P,)`` or ``(B, P)``: the solver works in ``z = x / scale``.
        mask: ``(B, P)`` bool, True where a parameter is free; fixed ones stay at ``x0``.
        damping: ``"identity"`` or ``"marquardt"`` (``mu diag(J^T J)``), LM only.
        mu0, factor, mu_max: Marquardt's schedule; ``factor`` must lie in ``(2.5, 10]``.
        ftol, xtol, gtol, max_iter: stopping tests (module docstring).
        noise_tol: stop at the noise level when the full Gauss-Newton step would change chi^2 by at
            most this (module docstring); None (default) disables the test.
        rank_rtol: singular values below ``rank_rtol * s_max`` count as zero for the final rank
            check; default ``max(M, P) * eps``.
        history: keep the cost after every iteration.
        return_jac: return the Jacobian at the solution.
        callback: called as ``callback(iteration, x, cost, active)`` after every iteration.

    Returns:
        :class:`SolverResult`.
    """
    check_choice("method", method, ("lm", "gn"))
    check_choice("damping", damping, ("identity", "marquardt"))
    if not 2.5 < factor <= 10:
        raise ValueError(f"factor must lie in (2.5, 10] (Marquardt's lambda), got {factor}")
    if noise_tol is not None and not (noise_tol >= 0 and noise_tol == noise_tol):
        raise ValueError(f"noise_tol must be >= 0 (a change of chi^2) or None, got {noise_tol}")
    jac = jac if jac is not None else autograd_jacobian(fun)
    st = _init(fun, x0, jac, initial, scale, mask, mu0, max_iter, history)
    opts = _Options(method, damping, factor, mu_max, ftol, xtol, gtol, noise_tol)
    for it in range(max_iter):
        if not _iterate(st, opts, it):
            break
        if callback is not None:
            callback(it, st.x, st.cost, st.active)
        log.debug("iteration %d: %d active, mean cost %.3e", it, int(st.active.sum()), float(st.cost.mean()))
    return _finish(st, noise_tol, rank_rtol, return_jac)


@dataclass(frozen=True)
class _Options:
    """The solver's settings that the steps read (:func:`least_squares`' arguments)."""

    method: str
    damping: str
    factor: float
    mu_max: float
    ftol: float
    xtol: float
    gtol: float
    noise_tol: float | None


@dataclass
class _State:
    """Everything :func:`least_squares` carries from one iteration to the next, per problem: the parameters ``x``,
    the residual ``r`` and Jacobian ``J`` of the last linearisation point with its cached ``J^T J`` and ``J^T r``
    (``JtJr``; they change only where a step was accepted), the cost, status, activity, damping and counters."""

    f_at: Callable
    j_at: Callable
    x: torch.Tensor
    r: torch.Tensor
    J: torch.Tensor
    JtJr: tuple
    s: torch.Tensor
    freef: torch.Tensor
    n_free: torch.Tensor
    M: int
    cost: torch.Tensor
    status: torch.Tensor
    active: torch.Tensor
    mu: torch.Tensor
    n_iter: torch.Tensor
    nfev: torch.Tensor
    njev: torch.Tensor
    hist: torch.Tensor | None
    details: list
    all_finite: bool


def _init(fun, x0, jac, initial, scale, mask, mu0, max_iter, history) -> _State:
    """Checked inputs and the state at ``x0``: residual and Jacobian there, their normal equations cached."""
    check_floating("x0", x0)
    if x0.ndim != 2:
        raise ShapeError(f"x0 must have shape (B, P), got {tuple(x0.shape)}")
    B, P = x0.shape
    dtype, device = x0.dtype, x0.device
    s = torch.ones(P, dtype=dtype, device=device) if scale is None else scale.to(dtype)
    s = s.expand(B, P)
    if not bool((s > 0).all() & torch.isfinite(s).all()):
        raise ValueError("scale must be positive and finite")
    free = torch.ones(B, P, dtype=torch.bool, device=device) if mask is None else mask.to(torch.bool)
    if free.shape != (B, P):
        raise ShapeError(f"mask must have shape {(B, P)} like x0, got {tuple(free.shape)}")
    x = x0.detach().clone()
    r, J = jac(x) if initial is None else initial
    if r.ndim != 2 or r.shape[0] != B:
        raise ShapeError(f"fun must return residuals of shape (B={B}, M), got {tuple(r.shape)}")
    M = r.shape[1]
    if J.shape != (B, M, P):
        raise ShapeError(f"jac must return J of shape {(B, M, P)}, got {tuple(J.shape)}")
    n_free = free.sum(-1)
    if int(n_free.max()) > M:
        raise ValueError(f"{int(n_free.max())} free parameters but only {M} residuals per problem; "
                         "add measurements or fix parameters")
    cost = 0.5 * (r * r).sum(-1)
    status = torch.full((B,), int(Status.MAX_ITER), dtype=torch.long, device=device)
    finite = torch.isfinite(cost) & _finite_rows(J)
    status[~finite] = int(Status.NONFINITE)
    hist = torch.full((B, max_iter + 1), float("nan"), dtype=dtype, device=device) if history else None
    if hist is not None:
        hist[:, 0] = cost
    subset = _takes_idx(fun) and _takes_idx(jac)

    def f_at(xa, a):  # residuals of problems ``a`` (sorted) at ``xa``; all of them: no gather
        if subset:
            return fun(xa, idx=None if a.numel() == B else a)
        return fun(x.index_copy(0, a, xa))[a]

    def j_at(xa, a):
        if subset:
            return jac(xa, idx=None if a.numel() == B else a)
        r_full, J_full = jac(x.index_copy(0, a, xa))
        return r_full[a], J_full[a]

    all_finite = bool(finite.all())
    J0, r0 = (J, r) if all_finite else (torch.nan_to_num(J), torch.nan_to_num(r))  # failed ones never run
    if J0.stride(0) == 0 and B > 1:  # one Jacobian for every problem: one J^T J, and J^T r as one product
        J1 = J0[0]
        JtJr = ((J1.T @ J1).expand(B, P, P).clone(), r0 @ J1)
    else:
        JtJr = (J0.transpose(1, 2) @ J0, (J0.transpose(1, 2) @ r0[..., None])[..., 0])
    ones = torch.ones(B, dtype=torch.long, device=device)
    return _State(f_at, j_at, x, r, J, JtJr, s, free.to(dtype), n_free, M, cost, status, finite.clone(),
                  torch.full((B,), mu0, dtype=dtype, device=device), torch.zeros(B, dtype=torch.long, device=device),
                  ones, ones.clone(), hist, [""] * B, all_finite)


def _iterate(st: _State, o: _Options, it: int) -> bool:
    """One iteration over the active problems: check (gtol, noise level), step, accept, relinearise. False when
    no problem is active any more."""
    a = st.active.nonzero()[:, 0]  # only the active problems are computed
    if a.numel() == 0:
        return False
    B = st.x.shape[0]
    whole = a.numel() == B  # no gather while every problem is still running
    sa, fa = (st.s, st.freef) if whole else (st.s[a], st.freef[a])
    sf = sa * fa
    ra = st.r if whole else st.r[a]
    # normal equations in scaled variables from the cached unscaled J^T J and J^T r
    g = (st.JtJr[1] if whole else st.JtJr[1][a]) * sf
    JtJ = (st.JtJr[0] if whole else st.JtJr[0][a]) * sf[:, :, None] * sf[:, None, :]
    keep = _check(st, o, a, fa, ra, g, JtJ)
    if keep is not None:
        a, sa, fa, sf, ra, g, JtJ = a[keep], sa[keep], fa[keep], sf[keep], ra[keep], g[keep], JtJ[keep]
    if a.numel() == 0:
        return False
    dz, ok = _step(st, o, a, fa, sf, ra, g, JtJ)
    small = ok & (dz.norm(dim=-1) <= o.xtol * (o.xtol + (st.x[a] / sa).norm(dim=-1)))
    if o.method == "gn":
        st.status[a[~ok]] = int(Status.SINGULAR)
        st.active[a[~ok]] = False
        a, sa, dz, small = a[ok], sa[ok], dz[ok], small[ok]
        ok = ok[ok]
        if a.numel() == 0:
            return False
    x_try, r_try, cost_try, finite, accept, full, search = _trial(st, o, a, sa, dz, ok, small)
    _accept(st, o, a, x_try, r_try, cost_try, finite, accept, full, search, small)
    if st.hist is not None:
        st.hist[a, it + 1] = st.cost[a]
    return True


def _check(st: _State, o: _Options, a, fa, ra, g, JtJ):
    """The tests before a step: gtol (the largest |cos| between r and a column of J, MINPACK; column norms from
    diag(J^T J)) and the noise level; stops those problems. Returns the mask of the others, or None if none stopped."""
    rnorm = ra.norm(dim=1)
    cnorm = torch.diagonal(JtJ, dim1=1, dim2=2).clamp_min(0).sqrt()
    cos = (g.abs() / (cnorm * rnorm[:, None]).clamp_min(torch.finfo(g.dtype).tiny)).amax(-1)
    gdone = (rnorm == 0) | (cos <= o.gtol)
    stop = gdone
    if o.noise_tol is not None:  # at the noise level (gtol decides first where both hold)
        ndone = _at_noise_level(JtJ, g, fa, rnorm, st.M - st.n_free[a], o.noise_tol) & ~gdone
        st.status[a[ndone]] = int(Status.NOISE)
        stop = gdone | ndone
    if not bool(stop.any()):
        return None
    st.status[a[gdone]] = int(Status.GTOL)
    st.active[a[stop]] = False
    return ~stop


def _step(st: _State, o: _Options, a, fa, sf, ra, g, JtJ):
    """The scaled step ``dz`` of every problem ``a`` and whether it could be solved: LM, ``(J^T J + mu D) dz = -g``
    on the free block (1 on the diagonal of fixed parameters), or GN's minimum-norm least-squares step."""
    n, P = a.numel(), JtJ.shape[-1]
    if o.method == "lm":
        d = torch.diagonal(JtJ, dim1=1, dim2=2).clamp_min(1e-300) if o.damping == "marquardt" else 1.0
        A = JtJ.clone()
        A.diagonal(dim1=1, dim2=2).add_(st.mu[a, None] * d * fa + (1.0 - fa))
        L, info = torch.linalg.cholesky_ex(A)
        ok = info == 0
        if not bool(ok.all()):
            L = torch.where(ok[:, None, None], L, torch.eye(P, dtype=JtJ.dtype, device=JtJ.device).expand(n, P, P))
        dz = -torch.cholesky_solve(g[..., None], L)[..., 0]
    else:
        Jz = st.J[a] * sf[:, None, :]
        dz = torch.linalg.lstsq(Jz, -ra[..., None], driver="gelsd" if Jz.device.type == "cpu" else None).solution[..., 0]
        ok = torch.isfinite(dz).all(-1)
    return torch.where(ok[:, None], dz, torch.zeros_like(dz)) * fa, ok


def _trial(st: _State, o: _Options, a, sa, dz, ok, small):
    """The trial point of every problem ``a``: LM's step, or GN's full step halved until the cost falls.
    Returns ``x_try, r_try, cost_try, finite, accept, full`` (the accepted step is the full one) and ``search``
    (GN problems whose halving found no lower cost)."""
    x_try = st.x[a] + sa * dz
    r_try = st.f_at(x_try, a)
    cost_try = 0.5 * (r_try * r_try).sum(-1)
    st.nfev[a] += 1
    st.n_iter[a] += 1
    cost_a = st.cost[a]
    finite = torch.isfinite(cost_try)  # of the last trial of each problem
    if o.method == "lm":
        accept = ok & finite & (cost_try < cost_a)
        return x_try, r_try, cost_try, finite, accept, accept, None
    # the full GN step, if it does not raise the cost; else halve it until the cost falls
    accept = finite & (cost_try <= cost_a)
    full = accept.clone()
    search = ~accept & ~small  # a small step ends the problem anyway (xtol below)
    t = 1.0
    for _ in range(GN_HALVINGS):
        k = search.nonzero()[:, 0]
        if k.numel() == 0:
            break
        t *= 0.5
        x_k = st.x[a[k]] + sa[k] * (t * dz[k])
        r_k = st.f_at(x_k, a[k])
        c_k = 0.5 * (r_k * r_k).sum(-1)
        st.nfev[a[k]] += 1
        f_k = torch.isfinite(c_k)
        lower = f_k & (c_k < cost_a[k])  # strictly: a vanishing step leaves the cost equal
        x_try[k], r_try[k], cost_try[k], finite[k] = x_k, r_k, c_k, f_k
        accept[k[lower]] = True
        search[k[lower]] = False
    return x_try, r_try, cost_try, finite, accept, full, search


def _accept(st: _State, o: _Options, a, x_try, r_try, cost_try, finite, accept, full, search, small) -> None:
    """Take the accepted steps, update the damping, decide the stopping tests (ftol, xtol, no progress) and
    relinearise the problems that moved and go on."""
    cost_a = st.cost[a]
    # ftol needs a decrease, on a step the linear model predicted (not a halved GN step)
    decrease = cost_a - cost_try
    ftol_ok = full & (decrease >= 0) & (decrease <= o.ftol * cost_a)
    acc = a[accept]
    st.x[acc] = x_try[accept]
    st.cost[acc] = cost_try[accept]
    if o.method == "lm":
        st.mu[a] = torch.where(accept, st.mu[a] / o.factor, st.mu[a] * o.factor)
        failed = st.mu[a] > o.mu_max
    else:
        failed = search
    # no step lowered the cost: NaN/Inf residuals even on the shortest trial step, or none
    nan_near = failed & ~finite
    st.status[a[failed & finite]] = int(Status.NO_PROGRESS)
    st.status[a[nan_near]] = int(Status.NONFINITE)
    for b in a[nan_near].tolist():
        st.details[b] = _NONFINITE_TRIAL
    # a small step ends the problem whether or not it was accepted (at the rounding floor no
    # step is accepted any more); it was taken if it reduced the cost
    xtol_ok = small & ~failed
    st.status[a[ftol_ok & xtol_ok]] = int(Status.FTOL_XTOL)
    st.status[a[ftol_ok & ~xtol_ok]] = int(Status.FTOL)
    st.status[a[xtol_ok & ~ftol_ok]] = int(Status.XTOL)
    done = failed | ftol_ok | xtol_ok
    st.active[a[done]] = False
    # problems that stop now keep the Jacobian of their last linearisation point (one
    # converged step away: the same rank and condition), only their residual moves on
    fin = accept & done
    st.r[a[fin]] = r_try[fin]
    _relinearize(st, a[accept & ~done])


def _relinearize(st: _State, acc) -> None:
    """New residual, Jacobian and cached normal equations at the accepted points of the problems ``acc``."""
    if not acc.numel():
        return
    r_new, J_new = st.j_at(st.x[acc], acc)
    st.njev[acc] += 1
    JtJ_new = J_new.transpose(1, 2) @ J_new
    Jtr_new = (J_new.transpose(1, 2) @ r_new[..., None])[..., 0]
    if acc.numel() == st.x.shape[0]:  # every problem moved: take the new tensors, no copy
        st.r, st.J, st.JtJr = r_new, J_new, (JtJ_new, Jtr_new)
    else:
        if st.J.stride(0) == 0:  # one Jacobian shared by every problem (identify's common start)
            st.J = st.J.contiguous()
        st.r[acc], st.J[acc] = r_new, J_new
        st.JtJr[0][acc], st.JtJr[1][acc] = JtJ_new, Jtr_new
    bad = acc[~(_finite_rows(J_new) & torch.isfinite(r_new.sum(-1)))]
    st.status[bad] = int(Status.NONFINITE)
    st.active[bad] = False


def _finish(st: _State, noise_tol, rank_rtol, return_jac) -> SolverResult:
    """The noise-level test at the iteration limit, the rank check of the scaled free columns, the result."""
    status, s, freef = st.status, st.s, st.freef
    if noise_tol is not None:  # the limit reached where the cost no longer falls is convergence at the noise level
        a = (status == int(Status.MAX_ITER)).nonzero()[:, 0]
        if a.numel():  # the cache holds J^T J, J^T r and r at x: a step that ends no problem relinearises there
            sf_a = (s * freef)[a]
            ok = _at_noise_level(st.JtJr[0][a] * sf_a[:, :, None] * sf_a[:, None, :], st.JtJr[1][a] * sf_a,
                                 freef[a], st.r[a].norm(dim=1), st.M - st.n_free[a], noise_tol)
            status[a[ok]] = int(Status.NOISE)
    converged = status > 0
    # singular values of the scaled free columns, from the cached J^T J of the last linearisation
    # point (exactly what the solver used; a NaN/Inf problem's J is zeroed first)
    sf = s * freef
    J = st.J
    if st.all_finite and not bool((status == int(Status.NONFINITE)).any()):
        sv = singular_values(J * sf[:, None, :], gram=st.JtJr[0] * sf[:, :, None] * sf[:, None, :])
    else:
        sv = singular_values(torch.where(torch.isfinite(J), J, torch.zeros_like(J)) * sf[:, None, :])
    rank = numerical_rank(sv, J.shape[-2:], rank_rtol)
    deficient = converged & (rank < st.n_free)
    status[deficient] = int(Status.RANK_DEFICIENT)
    return SolverResult(x=st.x, cost=st.cost, status=status, n_iter=st.n_iter, nfev=st.nfev, njev=st.njev, rank=rank,
                        n_free=st.n_free, mu=st.mu, singular_values=sv, cost_history=st.hist,
                        jac=J.contiguous() if return_jac else None, details=tuple(st.details))
