"""Identification of model parameters from measurements, batched.

``identify`` builds the residuals ``model(q, x) - measured`` of ``B`` calibration problems on one
:class:`~torchcal.model.CalibrationModel` (or a bare chain, whose end point or frame is measured)
and solves them together with :func:`torchcal.solve.least_squares`, Jacobians by autograd. The
solver works in scaled parameters (eq. 33: one unit moves the measurement by at most 1 mm) and,
internally, residuals in mm -- the scale Marquardt's ``mu_0 = 1e-3`` is meant for; everything it
returns is SI: parameters in m and rad, costs ``0.5 |r|^2`` in m^2, residuals in m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, is_dataclass, replace

import torch

from .fixed_points import FixedPoints
from .errors import NonFiniteError, ShapeError, check_choice, check_floating, check_names
from .identifiability import column_scale
from .jacobian import METHODS, orientation_error
from . import _kernels as kernels
from .kinematics import check_inputs
from .model import CalibrationModel, as_model
from .solve import SolverResult, condition_number, least_squares
from .terms import as_context

__all__ = ["IdentificationResult", "identify", "residuals", "measurement_shape"]

MM = 1e3  # internal residual unit of the solver: mm


@dataclass(frozen=True)
class IdentificationResult:
    """Outcome of :func:`identify` for ``B`` problems, SI throughout.

    Attributes:
        params: the identified columns (names).
        x: identified values of ``params``, SI, ``(B, P)``.
        errors: full parameter vectors of the model (identified + fixed), SI, ``(B, n_params)``.
        mask: ``(B, P)`` bool, which of ``params`` were free in each problem.
        scale: column scale used, SI per scaled unit, ``(B, P)``.
        rms_residual: RMS of the measured points' position residuals at the solution,
            ``sqrt(mean_n |e_n|^2)`` over samples and points (the probe origin for poses), m, ``(B,)``
            -- the same definition as :meth:`torchcal.evaluate.Evaluation.summary`'s ``position_rms_mm``.
        cost: ``0.5 |r|^2`` at the solution, m^2 (rotation rows weighted as the setup says), ``(B,)``.
        cond_scaled: scaled condition number of the free columns at the solution, ``(B,)``:
            ``S_1 / S_P``, infinite where the free columns are rank deficient.
        rank: numerical rank of the free columns, ``(B,)``.
        solver: the :class:`~torchcal.solve.SolverResult`, costs in m^2 and its Jacobian in SI.
        model: the :class:`~torchcal.model.CalibrationModel` identified.
    """

    params: tuple[str, ...]
    x: torch.Tensor
    errors: torch.Tensor
    mask: torch.Tensor
    scale: torch.Tensor
    rms_residual: torch.Tensor
    cost: torch.Tensor
    cond_scaled: torch.Tensor
    rank: torch.Tensor
    solver: SolverResult
    model: CalibrationModel | None = None

    @property
    def status(self) -> torch.Tensor:
        return self.solver.status

    @property
    def success(self) -> torch.Tensor:
        return self.solver.success

    def problem(self, b: int) -> IdentificationResult:
        """Problem ``b`` of the batch as a result of one problem (every per-problem field with ``B = 1``)."""
        B = self.x.shape[0]
        if not -B <= b < B:
            raise IndexError(f"problem {b} of a batch of {B}")
        return _take(self, b % B, B)


def _take(obj, b: int, B: int):
    """``obj`` (a result dataclass) with every per-problem field -- tensors and tuples of length ``B`` -- cut to
    problem ``b``; nested result dataclasses likewise."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == B:
            v = v[b:b + 1]
        elif isinstance(v, tuple) and len(v) == B and f.name not in ("params",):
            v = (v[b],)
        elif is_dataclass(v) and not isinstance(v, CalibrationModel):
            v = _take(v, b, B)
        out[f.name] = v
    return replace(obj, **out)


def _full_errors(errors0: torch.Tensor, idx: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return errors0.index_copy(-1, idx, x) if errors0.shape[:-1] == x.shape[:-1] else \
        errors0.expand(x.shape[:-1] + errors0.shape[-1:]).index_copy(-1, idx, x)


def measurement_shape(model: CalibrationModel) -> tuple[int, ...]:
    """Trailing shape of one sample's measurement: ``(3,)`` for a point, ``(K, 3)`` for a marker body,
    ``(4, 4)`` for a pose."""
    return {"point": (3,), "markers": (model.setup.n_markers, 3), "pose": (4, 4), "fixed_point": (3,)}[model.kind]


def residuals(model, q: torch.Tensor, measured: torch.Tensor, errors: torch.Tensor, *,
              data: str = "position", context: dict | None = None) -> torch.Tensor:
    """Model minus measurement, m (rotation rows weighted by the setup), ``(B, rows N)``:
    ``q (B, N, n)``, ``errors (B, n_params)``, ``measured`` as :func:`identify` takes it (with ``B``),
    ``context`` the per-sample scalars ``{name: (B, N)}`` of terms that need them."""
    m = as_model(model, data)
    return m.residual(q, errors, _as_samples(m, measured), context)


def _as_samples(m: CalibrationModel, measured: torch.Tensor) -> torch.Tensor:
    """``measured`` with a per-sample point axis: ``(B, N, K, 3)`` for points, ``(B, N, 4, 4)`` poses."""
    return measured.unsqueeze(-2) if m.kind == "point" else measured


def _fixed_points(m: CalibrationModel, measured, q: torch.Tensor) -> FixedPoints | None:
    """``measured`` of fixed-point data as a batch of :class:`FixedPoints` on ``q``'s device; None for an
    instrument's measurements."""
    if m.kind != "fixed_point":
        if isinstance(measured, FixedPoints):
            raise TypeError(f"measured is a FixedPoints, but the model measures {m.kind} data")
        return None
    if not isinstance(measured, FixedPoints):
        raise TypeError("the model measures fixed-point data: measured must be a FixedPoints "
                        f"(torchcal.fixed_points.FixedPoints.of(data)), got {type(measured).__name__}")
    B = q.shape[0] if q.ndim == 3 else measured.batch
    return measured.expand(B)


def _check_measured(m: CalibrationModel, q: torch.Tensor, measured: torch.Tensor):
    """``measured (B, N, ...)`` of an instrument, checked against the model's kind and ``q``'s dtype; with B, N."""
    check_floating("measured", measured)
    if q.dtype != measured.dtype:
        raise TypeError(f"q ({q.dtype}) and measured ({measured.dtype}) must have one dtype; convert both "
                        "with .to(torch.float64)")
    tail = measurement_shape(m)
    if m.kind == "point" and measured.ndim >= 3 and measured.shape[-2:] == (1, 3) and measured.ndim in (3, 4) \
            and (measured.ndim == 4 or q.ndim == 2 and measured.shape[0] == q.shape[0]):
        measured = measured[..., 0, :]  # what CalibrationModel.predict returns for a point: (.., N, 1, 3)
    if measured.shape[-len(tail):] != tail or measured.ndim < len(tail) + 1:
        raise ShapeError(f"measured must have shape (B, N, {', '.join(map(str, tail))}) for {m.kind} data, "
                         f"got {tuple(measured.shape)}")
    if measured.ndim == len(tail) + 1:
        measured = measured.unsqueeze(0)
    return measured, measured.shape[0], measured.shape[1]


def _check_sizes(m, fixed, q, measured, params, mask, B, N):
    """``q (B, N, n)`` (a shared pose set expanded), the mask of free parameters ``(B, P)``, rows per sample and
    equations per problem; ShapeError / ValueError naming what does not fit."""
    P = len(params)
    if q.ndim == 2:
        q = q.expand(B, *q.shape)
    if q.ndim != 3 or q.shape[:2] != (B, N) or q.shape[-1] != m.n_joints:
        raise ShapeError(f"q must have shape (B={B}, N={N}, {m.n_joints}) to match measured "
                         f"{tuple(measured.shape) if fixed is None else (B, N)}, got {tuple(q.shape)}")
    f = m.setup.rows_per_sample
    n_eq = f * N + (0 if fixed is None else fixed.n_distances)
    free = torch.ones(B, P, dtype=torch.bool, device=q.device) if mask is None else mask
    if free.shape != (B, P):
        raise ShapeError(f"mask must have shape (B={B}, P={P}) for params {list(params)}, got {tuple(free.shape)}")
    n_free = int(free.sum(-1).max())
    if fixed is not None:  # every fixed point's mean takes 3 of its samples' equations
        n_eq_free = n_eq - 3 * int((fixed.counts() > 0).sum(-1).max())
        if n_free > n_eq_free:
            raise ValueError(f"{n_free} parameters to identify but only {n_eq_free} equations ({N} samples x 3 + "
                             f"{fixed.n_distances} distance(s), less 3 per fixed point); measure more samples per point")
    if n_free > n_eq:
        raise ValueError(f"{n_free} parameters to identify but only {n_eq} equations ({N} poses x {f}); "
                         f"at least {-(-n_free // f)} poses are needed")
    return q, free, f, n_eq


def _row_weights(sample_weights, B, N, f, dtype, device):
    """Square roots of the samples' weights per residual row ``(B, f N)``, or None without weights."""
    if sample_weights is None:
        return None
    w = torch.as_tensor(sample_weights, dtype=dtype, device=device)
    if w.shape not in ((N,), (B, N), (1, N)):
        raise ShapeError(f"sample_weights must have shape (N={N},) or (B={B}, N={N}), got {tuple(w.shape)}")
    w = w.expand(B, N)
    if not bool((w >= 0).all() & torch.isfinite(w).all()):
        raise ValueError("sample_weights must be finite and >= 0")
    return w.sqrt().repeat_interleave(f, -1)


def _prior_sqrt(prior_weight, B, P, dtype, device):
    """Square roots of the prior weights, ``(B, P)`` or ``(B, 1)``: a float, one per problem or one per problem
    and parameter."""
    pw = torch.as_tensor(prior_weight, dtype=dtype, device=device)
    if pw.ndim == 2:  # one weight per problem and parameter
        if pw.shape not in ((B, P), (1, P)):
            raise ShapeError(f"prior_weight per parameter must have shape (B={B}, P={P}), got {tuple(pw.shape)}")
        pw = pw.expand(B, P)
    else:
        pw = pw.expand(B)[:, None]
    if not bool((pw >= 0).all() & torch.isfinite(pw).all()):
        raise ValueError(f"prior_weight must be finite and >= 0, got {prior_weight}")
    return pw.sqrt()


def _result(m, res, params, errors, r, fixed, free, scale, f, N) -> IdentificationResult:
    """The :class:`IdentificationResult` in SI of the solver's result ``res`` (mm inside), with the data rows
    ``r (B, rows)`` m at the solution: the position RMS, the scaled condition number of the free columns."""
    B = r.shape[0]
    rows = r[:, :f * N].reshape(B, N, f)
    pos = rows[..., :3] if m.kind == "pose" else rows.reshape(B, N, -1, 3)
    if fixed is None:
        rms = pos.pow(2).sum(-1).reshape(B, -1).mean(-1).sqrt()
    else:  # about the fixed points' means, over the samples that are not padding
        rms = (pos.pow(2).sum((-1, -2)).sum(-1) / fixed.valid.sum(-1).clamp_min(1).to(r.dtype)).sqrt()
    sv = res.singular_values  # of the scaled free columns
    cond = torch.where(res.rank < res.n_free, torch.full_like(sv[:, 0], float("inf")),
                       condition_number(sv, res.rank))
    solver = replace(res, cost=res.cost / MM**2,
                     cost_history=None if res.cost_history is None else res.cost_history / MM**2,
                     jac=None if res.jac is None else res.jac / MM)
    return IdentificationResult(params=params, x=res.x, errors=errors, mask=free, scale=scale, rms_residual=rms,
                                cost=solver.cost, cond_scaled=cond, rank=res.rank, solver=solver, model=m)


def _nonfinite_problems(fixed, q, measured, on_nonfinite) -> torch.Tensor:
    """``(B,)`` bool: the problems with NaN/Inf readings or measurements; NonFiniteError naming them and their
    samples unless ``on_nonfinite="mark"``."""
    meas_ok = torch.isfinite(measured).flatten(2).all(-1) if fixed is None else torch.ones_like(q[..., 0], dtype=torch.bool)
    bad = ~(torch.isfinite(q).flatten(1).all(-1) & meas_ok.all(-1))
    if bool(bad.any()) and on_nonfinite == "raise":
        rows = sorted({int(r) for r in (~meas_ok | ~torch.isfinite(q).all(-1)).nonzero()[:, 1].tolist()})
        raise NonFiniteError(f"q or measured hold NaN/Inf in problem(s) {bad.nonzero()[:, 0].tolist()[:10]}, "
                             f"sample(s) {rows[:10]} (0-based); remove those samples or pass on_nonfinite='mark' "
                             "to solve the other problems")
    return bad


def _data_functions(m, q, measured, fixed, bad, e0, col_list, cols, ctx, jacobian, n_eq):
    """``data_rows(x, sel)`` and ``data_jac(x, sel)``: the data rows (mm) of the problems ``sel`` at the identified
    values ``x`` (the other parameters at ``e0``), and with their Jacobian. Marked problems (``bad``) see finite
    readings and NaN data, so the batched model never meets a NaN."""
    B = q.shape[0]
    q_ = q.contiguous()  # an expanded (shared) q is slow to index in the model
    meas_ = _as_samples(m, measured) if fixed is None else fixed
    if bool(bad.any()):
        q_ = torch.where(bad[:, None, None], torch.zeros_like(q), q)
        if fixed is None:
            meas_ = torch.where(bad.reshape((B,) + (1,) * (meas_.ndim - 1)), torch.full_like(meas_, float("nan")),
                                meas_)

    def ctx_at(sel):
        return None if ctx is None else {k: v[sel] for k, v in ctx.items()}

    def meas_at(sel):
        return meas_[sel] if fixed is None else fixed.select(sel)

    def data_rows(x, sel):
        return MM * m.residual(q_[sel], _full_errors(e0[sel], cols, x), meas_at(sel), ctx_at(sel))

    # a bare chain (no setup frames, no terms) takes the chain's own kernels directly
    chain_only = not m.terms and m.wrapped is m.chain and m.kind in ("point", "pose")

    def data_jac(x, sel):
        q_s, m_s, e_s = q_[sel], meas_at(sel), _full_errors(e0[sel], cols, x)
        if jacobian in ("auto", "twist", "autograd") and not chain_only:
            return m.residual_and_jacobian(q_s, e_s, m_s, col_list, out_scale=MM, context=ctx_at(sel), method=jacobian)
        out, J = kernels.tcp_and_jacobian_unchecked(m.chain, q_s, e_s.unsqueeze(-2), col_list, jacobian,
                                                    m.kind == "pose", out_scale=MM)
        if m.kind == "pose":
            R, p = out
            w = m.setup.rotation_weight
            r = torch.cat([p - m_s[..., :3, 3], w * orientation_error(R, m_s[..., :3, :3])], -1)
            J = torch.cat([J[..., :3, :], w * J[..., 3:, :]], -2)
        else:
            r = out - m_s[..., 0, :]
        return MM * r.flatten(1), J.reshape(x.shape[0], n_eq, len(col_list))

    return data_rows, data_jac


def _solver_functions(data_rows, data_jac, x0, row_w, sq, scale):
    """``fun(x, idx)`` and ``jac(x, idx)`` for :func:`torchcal.solve.least_squares` (the problems ``idx`` only) and
    ``weighted(x, sel, r, J)``: the data rows with the samples' weights ``row_w`` and the prior rows
    ``sq (x - x0) / scale`` added."""
    prior = bool((sq > 0).any())

    def weighted(x, sel, r, J=None):
        if row_w is not None:
            r = r * row_w[sel]
            J = None if J is None else J * row_w[sel][..., None]
        if prior:
            r = torch.cat([r, sq[sel] * (x - x0[sel]) / scale[sel]], -1)
            J = None if J is None else torch.cat([J, torch.diag_embed(sq[sel] / scale[sel])], -2)
        return r if J is None else (r, J)

    def fun(x, idx=None):  # idx: the problems x belongs to (the solver computes active ones only)
        sel = slice(None) if idx is None else idx
        return weighted(x, sel, data_rows(x, sel))

    def jac(x, idx=None):
        sel = slice(None) if idx is None else idx
        return weighted(x, sel, *data_jac(x, sel))

    return fun, jac, weighted


def identify(
    model,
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
    jacobian: str = "auto",
    on_nonfinite: str = "raise",
    scaling_seed: int = 0,
    sample_weights: torch.Tensor | None = None,
    prior_weight: float | torch.Tensor = 0.0,
    context: dict | None = None,
    **solver_options,
) -> IdentificationResult:
    """Identify the parameters of ``B`` calibration problems from measurements.

    Args:
        model: a :class:`~torchcal.model.CalibrationModel`, or a chain whose end point
            (``data="position"``) or end frame (``data="pose"``) is measured in its base frame.
        q: joint readings, rad (m prismatic), ``(B, N, n_joints)`` or ``(N, n_joints)`` shared.
        measured: per sample what the instrument saw, SI: points ``(B, N, 3)``, marker bodies
            ``(B, N, K, 3)`` or frames ``(B, N, 4, 4)``; without the leading ``B``: one problem.
        params: names of the parameters to identify (default all of the model's).
        mask: ``(B, P)`` bool, True where a parameter of ``params`` is free in that problem
            (different identification models in one batch); fixed ones keep ``errors0``.
        errors0: initial (and fixed) parameter values, SI, ``(n_params,)`` or ``(B, n_params)``;
            default zero (the nominal model, as in the paper).
        scaling: ``"extreme"`` (eqs. 31-33), ``"jac"`` or ``"none"`` (see
            :func:`torchcal.identifiability.column_scale`); or pass ``scale (P,)``.
        method: ``"lm"`` or ``"gn"``. jacobian: ``"twist"`` (a few large batched products), ``"autograd"``
            (reverse passes) or ``"auto"`` (twists for poses, reverse passes for points: the faster;
            all agree to rounding); for a bare chain
            also the other methods of :func:`torchcal.jacobian.tcp_and_jacobian` (references).
        on_nonfinite: ``"raise"`` on NaN/Inf in ``q`` or ``measured``; ``"mark"`` solves the other
            problems and marks those with ``Status.NONFINITE``.
        sample_weights: ``(B, N)`` or ``(N,)`` weights >= 0 of the samples' squared residuals
            (robust reweighting, cross-validation folds); default 1.
        prior_weight: Tikhonov / MAP regularisation toward ``errors0``: adds
            ``prior_weight * |(x - x0) / scale|^2`` (mm^2: one scaled unit moves the measurement by
            at most 1 mm) to the cost; a float, one value per problem ``(B,)`` or one per problem and
            parameter ``(B, P)`` (a prior of another spread per parameter, e.g. a fleet's).
        context: per-sample measured scalars ``{name: (N,) or (B, N)}`` for terms that need them
            (e.g. ``{"temperature": deg C}`` for :class:`~torchcal.nongeometric.ScalarDrift`).
        **solver_options: passed to :func:`torchcal.solve.least_squares` (ftol, xtol, gtol,
            max_iter, damping, factor, history, ...).

    Returns:
        :class:`IdentificationResult` (SI).
    """
    check_choice("data", data, ("position", "pose"))
    check_choice("on_nonfinite", on_nonfinite, ("raise", "mark"))
    check_choice("jacobian", jacobian, METHODS)
    bare = not isinstance(model, CalibrationModel)
    m = as_model(model, data)
    check_floating("q", q)
    fixed = _fixed_points(m, measured, q)
    if fixed is None:
        measured, B, N = _check_measured(m, q, measured)
    else:
        B, N = fixed.batch, fixed.n_samples
        if sample_weights is not None:
            raise ValueError("sample_weights are not supported for fixed-point data (each fixed point's mean is "
                             "over all of its samples); subset the Measurements instead")
    others = {"errors0": errors0, "mask": mask, "sample_weights": sample_weights, "scale": scale}
    for name, t in (("measured", fixed.point_id if fixed is not None else measured),) + tuple(others.items()):
        if isinstance(t, torch.Tensor) and t.device != q.device:
            raise TypeError(f"{name} is on {t.device} but q is on {q.device}: put every input on one device "
                            f"(e.g. {name}.to(q.device), or Measurements.to / CalibrationModel.to)")
    params = tuple(check_names("params", params, m.names)) if params is not None else m.names
    P = len(params)
    shared_q = q.ndim == 2  # one pose set for every problem
    q, free, f, n_eq = _check_sizes(m, fixed, q, measured, params, mask, B, N)
    bad = _nonfinite_problems(fixed, q, measured, on_nonfinite)
    dtype = q.dtype
    e0 = torch.zeros(m.n_params, dtype=dtype, device=q.device) if errors0 is None else errors0.to(dtype)
    if e0.shape[-1] != m.n_params:
        raise ShapeError(f"errors0 must have shape (..., {m.n_params}) (one value per model parameter), "
                         f"got {tuple(e0.shape)}")
    check_inputs(m.chain, q[~bad] if bool(bad.any()) else q, None, False)
    e0 = e0.expand(B, m.n_params)
    col_list = m.param_index(params)
    cols = torch.tensor(col_list, dtype=torch.long, device=q.device)
    if jacobian not in ("auto", "twist", "autograd") and not (bare and not m.terms):
        raise ValueError(f"jacobian={jacobian!r} is a reference method for a bare chain; models use 'auto', "
                         "'twist' or 'autograd'")
    ctx = as_context(context, q, (B, N))
    data_rows, data_jac = _data_functions(m, q, measured, fixed, bad, e0, col_list, cols, ctx, jacobian, n_eq)

    x0 = e0[:, cols].clone()
    # every problem starts at the same model on the same poses: one Jacobian at x0 serves them all
    shared_start = (shared_q and B > 1 and fixed is None and (errors0 is None or errors0.ndim == 1) and not bool(bad.any())
                    and all(torch.as_tensor(v).ndim <= 1 for v in (context or {}).values()))

    def start():
        if shared_start:
            return data_rows(x0, slice(None)), data_jac(x0[:1], slice(0, 1))[1].expand(B, -1, -1)
        return data_jac(x0, slice(None))

    at_x0 = None  # (rows, J) at x0: the scaling's, and the solver's first
    if scale is None:
        if scaling == "jac":
            at_x0 = start()
        scale = column_scale(m, params, scaling, J=at_x0[1] / MM if at_x0 is not None else None, data=data,
                             seed=scaling_seed, dtype=dtype, device=q.device)
    scale = scale.to(dtype).expand(B, P)
    row_w = _row_weights(sample_weights, B, N, f, dtype, q.device)
    sq = _prior_sqrt(prior_weight, B, P, dtype, q.device)
    fun, jac, weighted = _solver_functions(data_rows, data_jac, x0, row_w, sq, scale)

    initial = weighted(x0, slice(None), *(at_x0 if at_x0 is not None else start()))
    res = least_squares(fun, x0, jac, initial=initial, method=method, scale=scale, mask=free, **solver_options)
    return _result(m, res, params, _full_errors(e0, cols, res.x), data_rows(res.x, slice(None)) / MM, fixed, free,
                   scale, f, N)
