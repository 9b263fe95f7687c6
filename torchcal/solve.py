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

Stopping tests follow SciPy/MINPACK names: ``ftol`` (relative reduction of the cost on an
accepted step), ``xtol`` (``||dz|| <= xtol (xtol + ||z||)``), ``gtol`` (the largest cosine
between the residual and a Jacobian column) and ``max_iter``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import torch

from .errors import ShapeError, check_floating

__all__ = ["Status", "SolverResult", "least_squares", "autograd_jacobian"]

log = logging.getLogger("torchcal")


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

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    Status.MAX_ITER: "the maximum number of iterations was reached before convergence",
    Status.GTOL: "gtol: the residual is orthogonal to the Jacobian columns",
    Status.FTOL: "ftol: the relative reduction of the cost is below ftol",
    Status.XTOL: "xtol: the step is small relative to the parameters",
    Status.FTOL_XTOL: "ftol and xtol are both satisfied",
    Status.NONFINITE: "residuals or Jacobian became NaN/Inf; check the data of this problem",
    Status.SINGULAR: "the normal equations could not be solved",
    Status.NO_PROGRESS: "the damping grew past mu_max without an accepted step",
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
        cost_history: ``(B, max_iter + 1)`` cost after every iteration (NaN once stopped), or None.
        jac: Jacobian at ``x``, ``(B, M, P)`` in the caller's units, or None.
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
    cost_history: torch.Tensor | None = None
    jac: torch.Tensor | None = None

    @property
    def success(self) -> torch.Tensor:
        """``(B,)`` bool: converged by ftol, xtol or gtol and full rank."""
        return self.status > 0

    @property
    def messages(self) -> list[str]:
        return [Status(int(s)).message for s in self.status]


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


def _rank(Jz, mask, rtol):
    s = torch.linalg.svdvals(Jz * mask[:, None, :])
    tol = s[:, :1] * (rtol if rtol is not None else max(Jz.shape[-2:]) * torch.finfo(Jz.dtype).eps)
    return (s > tol).sum(-1)


def least_squares(
    fun: Callable[[torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    jac: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    *,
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
    rank_rtol: float | None = None,
    history: bool = False,
    return_jac: bool = False,
    callback: Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor], None] | None = None,
) -> SolverResult:
    """Solve ``B`` independent nonlinear least-squares problems at once.

    Args:
        fun: residuals, ``x (B, P) -> r (B, M)``; problem ``b`` may depend only on ``x[b]``.
        x0: initial parameters, ``(B, P)``.
        jac: ``x -> (r, J)`` with ``J (B, M, P)``; default :func:`autograd_jacobian` of ``fun``.
        method: ``"lm"`` (Levenberg-Marquardt) or ``"gn"`` (Gauss-Newton).
        scale: column scale, ``(P,)`` or ``(B, P)``: the solver works in ``z = x / scale``.
        mask: ``(B, P)`` bool, True where a parameter is free; fixed ones stay at ``x0``.
        damping: ``"identity"`` or ``"marquardt"`` (``mu diag(J^T J)``), LM only.
        mu0, factor, mu_max: Marquardt's schedule; ``factor`` must lie in ``(2.5, 10]``.
        ftol, xtol, gtol, max_iter: stopping tests (module docstring).
        rank_rtol: singular values below ``rank_rtol * s_max`` count as zero for the final rank
            check; default ``max(M, P) * eps``.
        history: keep the cost after every iteration.
        return_jac: return the Jacobian at the solution.
        callback: called as ``callback(iteration, x, cost, active)`` after every iteration.

    Returns:
        :class:`SolverResult`.
    """
    if method not in ("lm", "gn"):
        raise ValueError(f"method must be 'lm' or 'gn', got {method!r}")
    if damping not in ("identity", "marquardt"):
        raise ValueError(f"damping must be 'identity' or 'marquardt', got {damping!r}")
    if not 2.5 < factor <= 10:
        raise ValueError(f"factor must lie in (2.5, 10] (Marquardt's lambda), got {factor}")
    check_floating("x0", x0)
    if x0.ndim != 2:
        raise ShapeError(f"x0 must have shape (B, P), got {tuple(x0.shape)}")
    B, P = x0.shape
    dtype, device = x0.dtype, x0.device
    jac = jac if jac is not None else autograd_jacobian(fun)
    s = torch.ones(P, dtype=dtype, device=device) if scale is None else scale.to(dtype)
    s = s.expand(B, P)
    if not bool((s > 0).all() & torch.isfinite(s).all()):
        raise ValueError("scale must be positive and finite")
    free = torch.ones(B, P, dtype=torch.bool, device=device) if mask is None else mask.to(torch.bool)
    if free.shape != (B, P):
        raise ShapeError(f"mask must have shape {(B, P)} like x0, got {tuple(free.shape)}")
    freef = free.to(dtype)
    eyeP = torch.eye(P, dtype=dtype, device=device)

    x = x0.detach().clone()
    r, J = jac(x)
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
    finite = torch.isfinite(cost) & torch.isfinite(J).flatten(1).all(-1)
    status[~finite] = int(Status.NONFINITE)
    active = finite.clone()
    mu = torch.full((B,), mu0, dtype=dtype, device=device)
    n_iter = torch.zeros(B, dtype=torch.long, device=device)
    nfev = torch.ones(B, dtype=torch.long, device=device)
    njev = torch.ones(B, dtype=torch.long, device=device)
    hist = torch.full((B, max_iter + 1), float("nan"), dtype=dtype, device=device) if history else None
    if hist is not None:
        hist[:, 0] = cost

    def safe(t):  # keep frozen/failed problems from leaking NaN into batched linear algebra
        return torch.where(active.reshape((B,) + (1,) * (t.ndim - 1)), t, torch.zeros_like(t))

    for it in range(max_iter):
        if not bool(active.any()):
            break
        Jz = safe(J) * (s * freef)[:, None, :]
        rr = safe(r)
        g = (Jz.transpose(1, 2) @ rr[..., None])[..., 0]  # (B, P)
        # gtol: largest |cos| between r and a column of J (MINPACK)
        cnorm = Jz.norm(dim=1)
        rnorm = rr.norm(dim=1)
        cos = (g.abs() / (cnorm * rnorm[:, None]).clamp_min(torch.finfo(dtype).tiny)).amax(-1)
        gdone = active & ((rnorm == 0) | (cos <= gtol))
        status[gdone] = int(Status.GTOL)
        active = active & ~gdone
        if not bool(active.any()):
            break
        fixed_diag = eyeP * (1.0 - freef)[:, None, :]
        if method == "lm":
            A = Jz.transpose(1, 2) @ Jz
            D = torch.diag_embed(torch.diagonal(A, dim1=1, dim2=2).clamp_min(1e-300)) if damping == "marquardt" else eyeP
            A = A + mu[:, None, None] * D * freef[:, None, :] * freef[:, :, None] + fixed_diag
            L, info = torch.linalg.cholesky_ex(A)
            ok = info == 0
            L = torch.where(ok[:, None, None], L, eyeP.expand(B, P, P))
            dz = -torch.cholesky_solve(g[..., None], L)[..., 0]
        else:
            dz = torch.linalg.lstsq(Jz, -rr[..., None], driver="gelsd" if Jz.device.type == "cpu" else None).solution[..., 0]
            ok = torch.isfinite(dz).all(-1)
        dz = torch.where(ok[:, None], dz, torch.zeros_like(dz)) * freef
        zn = (x / s).norm(dim=-1)
        small = ok & (dz.norm(dim=-1) <= xtol * (xtol + zn))
        if method == "gn":
            bad = active & ~ok
            status[bad] = int(Status.SINGULAR)
            active = active & ~bad
        if not bool(active.any()):
            break
        x_try = torch.where(active[:, None], x + s * dz, x)
        r_try = fun(x_try)
        cost_try = 0.5 * (r_try * r_try).sum(-1)
        nfev = nfev + active.long()
        n_iter = n_iter + active.long()
        if method == "lm":
            accept = active & ok & torch.isfinite(cost_try) & (cost_try < cost)
        else:
            accept = active & torch.isfinite(cost_try)
        reduction = cost - cost_try
        ftol_ok = accept & (reduction <= ftol * cost)
        x = torch.where(accept[:, None], x_try, x)
        cost = torch.where(accept, cost_try, cost)
        if method == "lm":
            mu = torch.where(accept, mu / factor, torch.where(active, mu * factor, mu))
            stuck = active & (mu > mu_max)
            status[stuck] = int(Status.NO_PROGRESS)
            active = active & ~stuck
        else:
            nonfinite = active & ~torch.isfinite(cost_try)
            status[nonfinite] = int(Status.NONFINITE)
            active = active & ~nonfinite
        # a small step ends the problem whether or not it was accepted (at the rounding floor
        # no step is accepted any more); it was taken if it reduced the cost
        xtol_ok = active & small
        status[ftol_ok & xtol_ok] = int(Status.FTOL_XTOL)
        status[ftol_ok & ~xtol_ok] = int(Status.FTOL)
        status[xtol_ok & ~ftol_ok] = int(Status.XTOL)
        active = active & ~ftol_ok & ~xtol_ok
        if bool(accept.any()):
            r_new, J_new = jac(x)
            njev = njev + accept.long()
            r = torch.where(accept[:, None], r_new, r)
            J = torch.where(accept[:, None, None], J_new, J)
            bad = accept & ~(torch.isfinite(J_new).flatten(1).all(-1))
            status[bad] = int(Status.NONFINITE)
            active = active & ~bad
        if hist is not None:
            hist[:, it + 1] = torch.where(active | accept, cost, torch.full_like(cost, float("nan")))
        if callback is not None:
            callback(it, x, cost, active)
        log.debug("iteration %d: %d active, mean cost %.3e", it, int(active.sum()), float(cost.mean()))

    converged = status > 0
    rank = _rank(torch.where(torch.isfinite(J), J, torch.zeros_like(J)) * s[:, None, :], freef, rank_rtol)
    deficient = converged & (rank < n_free)
    status[deficient] = int(Status.RANK_DEFICIENT)
    return SolverResult(x=x, cost=cost, status=status, n_iter=n_iter, nfev=nfev, njev=njev, rank=rank,
                        n_free=n_free, mu=mu, cost_history=hist, jac=J if return_jac else None)
