"""Identification of error parameters from measured TCP positions (or poses), batched.

``identify`` builds the residuals ``model(q, e) - measured`` of ``B`` calibration problems and
solves them together with :func:`torchcal.solve.least_squares`, Jacobians by autograd. Inside,
residuals are in mm and parameters in scaled units (eq. 33: one unit moves the TCP by at most
1 mm), which is the scale Marquardt's ``mu_0 = 1e-3`` is meant for; results are in SI.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .errors import NonFiniteError, ShapeError, check_choice, check_floating, check_names
from .identifiability import SCALINGS, extreme_scaling, jacobian_scaling
from .jacobian import METHODS, _tcp_and_jacobian, orientation_error
from .kinematics import Chain, _check_inputs, _compose, _tcp
from .solve import SolverResult, condition_number, least_squares

__all__ = ["IdentificationResult", "identify", "residuals"]

MM = 1e3  # internal residual unit: mm (and mrad for orientations)


@dataclass(frozen=True)
class IdentificationResult:
    """Outcome of :func:`identify` for ``B`` problems.

    Attributes:
        params: the identified columns (names).
        x: identified values of ``params``, SI, ``(B, P)``.
        errors: full error vectors (identified + fixed), SI, ``(B, n_params)``.
        mask: ``(B, P)`` bool, which of ``params`` were free in each problem.
        scale: column scale used, SI per scaled unit, ``(B, P)``.
        rms_residual: RMS of the position residual at the solution, m, ``(B,)``.
        cond_scaled: scaled condition number of the free columns at the solution, ``(B,)``.
        solver: the :class:`~torchcal.solve.SolverResult` (costs there are in mm^2).
    """

    params: tuple[str, ...]
    x: torch.Tensor
    errors: torch.Tensor
    mask: torch.Tensor
    scale: torch.Tensor
    rms_residual: torch.Tensor
    cond_scaled: torch.Tensor
    solver: SolverResult

    @property
    def status(self) -> torch.Tensor:
        return self.solver.status

    @property
    def success(self) -> torch.Tensor:
        return self.solver.success


def _full_errors(errors0: torch.Tensor, idx: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return errors0.index_copy(-1, idx, x) if errors0.shape[:-1] == x.shape[:-1] else \
        errors0.expand(x.shape[:-1] + errors0.shape[-1:]).index_copy(-1, idx, x)


def residuals(chain: Chain, q: torch.Tensor, measured: torch.Tensor, errors: torch.Tensor, *,
              data: str = "position") -> torch.Tensor:
    """Model minus measurement, m (and rad), ``(B, f N)``: q ``(B, N, n)``, errors ``(B, n_params)``."""
    e = errors.unsqueeze(-2)
    if data == "position":
        return (_tcp(chain, q, e) - measured).flatten(-2)
    R, p = _compose(chain, q, e)
    return torch.cat([p - measured[..., :3, 3], orientation_error(R, measured[..., :3, :3])], -1).flatten(-2)


def identify(
    chain: Chain,
    q: torch.Tensor,
    measured: torch.Tensor,
    params: Sequence[str] | None = None,
    *,
    mask: torch.Tensor | None = None,
    errors0: torch.Tensor | None = None,
    data: str = "position",
    scaling: str = "extreme",
    scale: torch.Tensor | None = None,
    method: str = "lm",
    jacobian: str = "autograd",
    on_nonfinite: str = "raise",
    scaling_seed: int = 0,
    **solver_options,
) -> IdentificationResult:
    """Identify error parameters of ``B`` robots from measured TCP positions (or poses).

    Args:
        chain: the identification model (EPM).
        q: joint readings, rad, ``(B, N, n_joints)`` or ``(N, n_joints)`` shared by all problems.
        measured: TCP positions, m, ``(B, N, 3)`` (``data="position"``) or frames ``(B, N, 4, 4)``
            (``data="pose"``); ``(N, 3)`` means one problem.
        params: names of the parameters to identify (default all of ``chain.error_names``).
        mask: ``(B, P)`` bool, True where a parameter of ``params`` is free in that problem
            (different identification models in one batch); fixed ones keep ``errors0``.
        errors0: initial (and fixed) error values, SI, ``(n_params,)`` or ``(B, n_params)``;
            default zero (the nominal model, as in the paper).
        scaling: ``"extreme"`` (eqs. 31-33), ``"jac"`` or ``"none"``; or pass ``scale (P,)``.
        method: ``"lm"`` or ``"gn"``. jacobian: a method of :func:`torchcal.jacobian.tcp_and_jacobian`.
        on_nonfinite: ``"raise"`` on NaN/Inf in ``q`` or ``measured``; ``"mark"`` solves the other
            problems and marks those with ``Status.NONFINITE``.
        **solver_options: passed to :func:`torchcal.solve.least_squares` (ftol, xtol, gtol,
            max_iter, damping, factor, history, ...).

    Returns:
        :class:`IdentificationResult`.
    """
    check_choice("data", data, ("position", "pose"))
    check_choice("on_nonfinite", on_nonfinite, ("raise", "mark"))
    check_floating("q", q)
    check_floating("measured", measured)
    params = tuple(check_names("params", params, chain.error_names)) if params is not None else chain.error_names
    P = len(params)
    tail = (3,) if data == "position" else (4, 4)
    if measured.shape[-len(tail):] != tail or measured.ndim < len(tail) + 1:
        raise ShapeError(f"measured must have shape (B, N, {', '.join(map(str, tail))}) for {data} data, "
                         f"got {tuple(measured.shape)}")
    if measured.ndim == len(tail) + 1:
        measured = measured.unsqueeze(0)
    B, N = measured.shape[:2]
    if q.ndim == 2:
        q = q.expand(B, *q.shape)
    if q.shape[:2] != (B, N) or q.shape[-1] != chain.n_joints or q.ndim != 3:
        raise ShapeError(f"q must have shape (B={B}, N={N}, {chain.n_joints}) to match measured "
                         f"{tuple(measured.shape)}, got {tuple(q.shape)}")
    f = 3 if data == "position" else 6
    n_eq = f * N
    free = torch.ones(B, P, dtype=torch.bool) if mask is None else mask
    if free.shape != (B, P):
        raise ShapeError(f"mask must have shape (B={B}, P={P}) for params {list(params)}, got {tuple(free.shape)}")
    n_free = int(free.sum(-1).max())
    if n_free > n_eq:
        raise ValueError(f"{n_free} parameters to identify but only {n_eq} equations ({N} poses x {f}); "
                         f"at least {-(-n_free // f)} poses are needed")
    bad = ~(torch.isfinite(q).flatten(1).all(-1) & torch.isfinite(measured).flatten(1).all(-1))
    if bool(bad.any()) and on_nonfinite == "raise":
        raise NonFiniteError(f"q or measured hold NaN/Inf in problem(s) {bad.nonzero()[:, 0].tolist()[:10]}; "
                             "fix the data or pass on_nonfinite='mark' to solve the others")
    dtype = q.dtype
    e0 = torch.zeros(chain.n_params, dtype=dtype) if errors0 is None else errors0.to(dtype)
    _check_inputs(chain, q[~bad] if bool(bad.any()) else q, e0, False)
    e0 = e0.expand(B, chain.n_params)
    col_list = chain.param_index(params)
    cols = torch.tensor(col_list, dtype=torch.long)
    check_choice("jacobian", jacobian, METHODS)

    q_, meas_ = q.contiguous(), measured  # an expanded (shared) q is slow to index in the model
    if bool(bad.any()):  # marked problems: finite readings (no NaN in the batched model), NaN data
        q_ = torch.where(bad[:, None, None], torch.zeros_like(q), q)
        meas_ = torch.where(bad.reshape((B,) + (1,) * (measured.ndim - 1)), torch.full_like(measured, float("nan")),
                            measured)

    def fun(x, idx=None):  # idx: the problems x belongs to (the solver computes active ones only)
        sel = slice(None) if idx is None else idx
        return MM * residuals(chain, q_[sel], meas_[sel], _full_errors(e0[sel], cols, x), data=data)

    def jac(x, idx=None):
        sel = slice(None) if idx is None else idx
        q_s, m_s = q_[sel], meas_[sel]
        out, J = _tcp_and_jacobian(chain, q_s, _full_errors(e0[sel], cols, x).unsqueeze(-2), col_list, jacobian,
                                   data == "pose", out_scale=MM)
        if data == "position":
            r = out - m_s
        else:
            R, p = out
            r = torch.cat([p - m_s[..., :3, 3], orientation_error(R, m_s[..., :3, :3])], -1)
        return MM * r.flatten(-2), J.reshape(x.shape[0], n_eq, P)

    x0 = e0[:, cols].clone()
    if scale is None:
        check_choice("scaling", scaling, SCALINGS)
        if scaling == "extreme":
            scale = extreme_scaling(chain, params, seed=scaling_seed).to(dtype)
        elif scaling == "jac":
            scale = jacobian_scaling(jac(x0)[1])
        else:
            scale = torch.ones(P, dtype=dtype)
    scale = scale.to(dtype).expand(B, P)
    res = least_squares(fun, x0, jac, method=method, scale=scale, mask=free, **solver_options)
    errors = _full_errors(e0, cols, res.x)
    r = fun(res.x) / MM
    rms = r.reshape(B, N, f)[..., :3].pow(2).mean((-1, -2)).sqrt()
    sv = res.singular_values  # of the scaled free columns: S_1 / S_r over the numerical rank
    cond = condition_number(sv, res.rank)
    return IdentificationResult(params=params, x=res.x, errors=errors, mask=free, scale=scale, rms_residual=rms,
                                cond_scaled=cond, solver=res)
