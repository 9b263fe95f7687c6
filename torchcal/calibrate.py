"""Calibrating a robot from measured data: registration, model choice, regularisation, robust fit.

``calibrate(chain, data, model="geometric")`` runs the whole procedure on one
:class:`~torchcal.measurements.Measurements`:

1. joint readings in the chain's order (by joint name where both have names, else by position);
2. closed-form registration (:mod:`torchcal.registration`) of the instrument frame and the tool
   (probe frame or marker points) on the nominal chain -- large rotations are fine, the solver
   later refines small increments about it;
3. the model picked by name (:data:`MODELS`): ``registration`` (instrument and tool frames only),
   ``offsets`` (+ joint offsets), ``geometric`` (the complete model reduced to its identifiable
   set, dependency groups named), ``physical`` (geometric + gravity-driven joint deflections,
   :class:`~torchcal.nongeometric.GravityCompliance`, reduced likewise);
4. optional Tikhonov/MAP regularisation toward the nominal (``regularization`` a weight, or
   ``"cv"``: chosen by 5-fold cross-validation on the training data, or on ``validation`` data
   when given -- all candidate fits run as one batch);
5. optional robust loss (``robust="huber" | "cauchy"``: iteratively reweighted least squares with a
   MAD scale), and a per-sample residual report that flags outliers by row.

Data without an instrument (kind ``"fixed_point"``: the tool point sat at fixed unknown points, some
pairs a known distance apart; :mod:`torchcal.fixed_points`) take the same call: no registration (there is
no instrument frame), the identifiable set from the data's own gauge-free Jacobian (the base frame named
and removed), ``regularization="cv"`` by leaving one group of points (a placement) out at a time.

Everything is SI; reports convert to mm and degrees.
"""

from __future__ import annotations

import math
import warnings as _warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch

from .errors import check_choice
from .identifiability import Reduction, reduction_of
from .identify import IdentificationResult, identify, residuals
from .kinematics import Chain, forward_kinematics
from .measurement_setup import MeasurementSetup, euler_xyz_of
from .measurements import Measurements, joint_readings
from .fixed_point_fit import PRIOR_GRID, choose_prior_weight, fixed_point_reduction, fixed_point_setup, point_groups
from .fixed_points import FixedPoints
from .learned import fit_hybrid, physical_candidates, select
from .model import CalibrationModel
from .nongeometric import GravityCompliance, ScalarDrift
from .registration import register_points, register_pose
from .terms import as_context, term_builder
from .util import kfold
from . import thermal  # noqa: F401 - registers the "thermal" term

__all__ = ["MODELS", "Calibration", "calibrate", "joint_readings", "model_parameters", "build_model",
           "residual_report", "REGULARIZATION_GRID", "registered_setup", "reading_warnings", "fit_warnings"]

MODELS = ("registration", "offsets", "geometric", "physical", "hybrid")
REGULARIZATION_GRID = PRIOR_GRID + (1e4,)  # instrument data: the fixed points' grid and one weight more
OUTLIER_MAD = 5.0  # a sample is flagged when its residual exceeds median + 5 MAD-sigmas


def register(chain: Chain, data: Measurements, q: torch.Tensor | None = None,
             tool0: torch.Tensor | None = None) -> MeasurementSetup:
    """The measurement setup of ``data`` with instrument and tool frames from the closed-form
    registration on the nominal ``chain`` (whose end frame is the flange / tip). ``tool0``: a nominal
    tool to start from -- marker points ``(K, 3)`` m in the tip frame (default: the flange origin), or
    for pose data a probe frame ``(4, 4)`` (default: the file's nominal probe, ``tool_nominal``)."""
    q = joint_readings(chain, data) if q is None else q
    flange = forward_kinematics(chain, q)
    if data.kind == "pose":
        T_ib, tool = register_pose(flange, data.poses, data.tool_nominal if tool0 is None else tool0)
        rot = data.meta.get("rotation_weight")
        if rot is None and data.point_std is not None and data.rotation_std is not None:
            rot = float(data.point_std.median() / data.rotation_std.median().clamp_min(1e-12))
        return MeasurementSetup("pose", T_ib, tool, rotation_weight=0.1 if rot is None else min(max(rot, 0.01), 1.0))
    T_ib, markers = register_points(flange, data.points, tool0)
    return MeasurementSetup(data.kind, T_ib, markers)


def registered_setup(chain: Chain, data: Measurements, q: torch.Tensor | None = None,
                     tool: torch.Tensor | None = None) -> tuple[MeasurementSetup, dict[str, float]]:
    """The measurement setup to calibrate on, and where its tool errors start.

    The closed-form registration (:func:`register`) finds the instrument frame and the tool. Without
    ``tool``, the registered tool is the setup's nominal tool and the start is empty. With ``tool`` -- the
    tool the user gives: marker points ``(K, 3)`` m in the tip frame (``(1, 3)`` for a point), or a probe
    frame ``(4, 4)`` -- the setup's nominal tool is the one given, so the identifiable set is chosen on
    the model the user asked for (deterministically, whatever registration estimates from noisy data)
    and the calibrated URDF holds the given tool plus its identified correction; registration's estimate
    is the start of the tool errors.

    Returns:
        ``(setup, start)``: ``start`` maps tool-error names to their starting values, SI.
    """
    q = joint_readings(chain, data) if q is None else q
    if tool is None:
        return register(chain, data, q), {}
    tool = torch.as_tensor(tool, dtype=torch.float64, device=q.device)
    if data.kind == "pose":
        if tool.shape != (4, 4):
            raise ValueError(f"tool for pose data must be the probe frame, a (4, 4) matrix in the tip frame, got "
                             f"shape {tuple(tool.shape)}")
    else:
        tool = tool.reshape(-1, 3) if tool.numel() % 3 == 0 else tool
        K = data.points.shape[1]
        if tool.shape != (K, 3):
            raise ValueError(f"tool must be {K} point(s) (K, 3) m in the tip frame, one per measured point of "
                             f"{data.source or 'the data'}, got shape {tuple(tool.shape)}")
    reg = register(chain, data, q, tool0=tool)
    setup = MeasurementSetup(reg.kind, reg.instrument, tool, rotation_weight=reg.rotation_weight)
    if data.kind == "pose":
        d = reg.tool[:3, 3] - tool[:3, 3]  # translations along the tip frame's axes
        angles = euler_xyz_of(tool[:3, :3].T @ reg.tool[:3, :3]).tolist()  # then about the tool frame's own axes
        start = dict(zip(("tool.x", "tool.y", "tool.z", "tool.rx", "tool.ry", "tool.rz"), d.tolist() + angles))
    elif data.kind == "point":
        start = dict(zip(("tool.x", "tool.y", "tool.z"), (reg.tool[0] - tool[0]).tolist()))
    else:
        start = {f"marker{k + 1}.{a}": float(v) for k, row in enumerate((reg.tool - tool).tolist())
                 for a, v in zip("xyz", row)}
    return setup, start


def model_parameters(model: CalibrationModel, name: str, *, reduction: Reduction | None = None) -> tuple[str, ...]:
    """The parameters a named model identifies (:data:`MODELS`); ``geometric`` and ``physical``
    take the kept set of ``reduction`` (computed when not given)."""
    check_choice("model", name, MODELS)
    frames = list(model.setup_names)
    if name == "registration":
        return tuple(frames)
    if name == "offsets":
        red = reduction_of(model, params=frames + list(model.offset_names))
        return red.kept
    red = reduction or reduction_of(model)
    return red.kept


def data_context(model: CalibrationModel, data: Measurements) -> dict | None:
    """The per-sample measured scalars ``model``'s terms need, from ``data`` (``{"temperature": (N,)}``);
    None when they need none. A scalar the data lack is a ValueError naming the file."""
    if not model.context_keys:
        return None
    out = {}
    for k in model.context_keys:
        v = getattr(data, k, None)
        if v is None:
            raise ValueError(f"{data.source or 'data'}: the model needs the per-sample {k!r}, which the data do not hold")
        out[k] = v
    return out


def build_model(chain: Chain, setup: MeasurementSetup, name: str, scalars: Sequence[str] = (),
                data: Measurements | None = None, terms: Sequence[str] = ()) -> CalibrationModel:
    """The calibration model for a named model: ``physical`` adds gravity-driven deflections; every name
    in ``scalars`` (e.g. ``"temperature"``) adds joint offsets drifting linearly with that measured
    scalar (:class:`~torchcal.nongeometric.ScalarDrift`, referred to the mean of ``data``); every name in
    ``terms`` adds the error term registered under it (:func:`torchcal.terms.register_term`; e.g.
    ``"thermal"``, :class:`~torchcal.thermal.ThermalGrowth`), built on ``chain`` and ``data``."""
    check_choice("model", name, MODELS)
    extra = tuple(term_builder(t)(chain, data) for t in terms)
    terms = (GravityCompliance(chain),) if name == "physical" else ()
    for k in scalars:
        check_choice("scalars", k, ("temperature",))
        v = None if data is None else getattr(data, k, None)
        if data is not None and v is None:
            raise ValueError(f"{data.source or 'data'}: no per-sample {k!r} for a drift term")
        terms = terms + (ScalarDrift(chain, scalar=k, reference=0.0 if v is None else float(v.mean())),)
    if name == "hybrid":  # the richest physical candidate; calibrate() keeps what cross-validation selects
        terms = physical_candidates(chain, ("gravity+harmonics",))["gravity+harmonics"]
    return CalibrationModel(chain, setup, terms + extra)


@dataclass(frozen=True)
class Calibration:
    """A calibrated model and how it was obtained.

    Attributes:
        model: the :class:`~torchcal.model.CalibrationModel` (nominal frames from registration).
        name: the model name (:data:`MODELS`).
        params: identified parameters. x: every model parameter at the solution, SI, ``(n_params,)``.
        sd: standard deviations of ``params`` (residual variance x ``(J^T J)^-1``), SI; NaN where
            the data do not determine a direction.
        reduction: the identifiable-set reduction (dependency groups), or None.
        fit: the :class:`~torchcal.identify.IdentificationResult` of the final fit.
        regularization: the prior weight used; ``cv`` the cross-validation table (weight, error m).
        residuals: per-sample residual norm at the solution, m, ``(N,)`` (position part).
        outliers: rows (of the source file) flagged as outliers.
        weights: final robust weights per sample ``(N,)`` (ones without a robust loss).
        data: the training data.
        selection: for ``hybrid``, what the cross-validation on the training data kept
            (:func:`torchcal.learned.select`: ``physical``, ``learned`` or None with
            ``learned_off_reason``, the CV tables ``physical_cv`` / ``learned_cv``, ``history`` of the
            alternating fit's costs); empty for the other models.
        warnings: what the caller should know: readings past the joint limits or beyond +-2 pi, a fit
            that did not converge or is poorly conditioned (:func:`reading_warnings`, :func:`fit_warnings`).
    """

    model: CalibrationModel
    name: str
    params: tuple[str, ...]
    x: torch.Tensor
    sd: torch.Tensor
    reduction: Reduction | None
    fit: IdentificationResult
    regularization: float
    cv: tuple = ()
    residuals: torch.Tensor = field(default=None, repr=False)
    outliers: tuple[int, ...] = ()
    weights: torch.Tensor = field(default=None, repr=False)
    data: Measurements = field(default=None, repr=False)
    selection: dict = field(default_factory=dict, repr=False)
    warnings: tuple[str, ...] = ()

    @property
    def success(self) -> bool:
        return bool(self.fit.success[0])

    @property
    def dof(self) -> int:
        """Residual degrees of freedom: equations minus identified parameters (and, for fixed-point data, minus
        the 3 coordinates of every fixed point, eliminated)."""
        return _dof(self.data, self.model.setup, len(self.params))

    def tool_points(self) -> torch.Tensor:
        """The calibrated measured point(s) in the tip frame, m, ``(K, 3)``: the tool point (``K = 1``) or
        every marker of the body; for pose data the probe frame's origin."""
        if self.model.kind == "markers":
            return self.model.marker_points(self.x)
        fr = self.frames()
        if "tool" in fr:
            return fr["tool"][:3, 3][None]
        return torch.zeros(1, 3, dtype=self.x.dtype, device=self.x.device)

    def frames(self) -> dict[str, torch.Tensor]:
        """Calibrated ``instrument_from_base`` (``T_ib``: a base point ``p`` is measured at ``T_ib p``) and
        ``tool`` (tip-to-tool) transforms, ``(4, 4)`` m; the keys of RESULT.json's ``frames``."""
        w = self.model.wrapped
        e = self.model.chain_errors(self.x)
        e = e[0] if e.ndim > 1 else e
        names = w.error_names
        out = {}
        for link, key in (("instrument", "instrument_from_base"), ("tool", "tool")):
            ls = [L for L in w.links if L.name == link]
            if not ls:
                continue
            sub = Chain((ls[0],), None, name=link)
            idx = [names.index(n) for n in sub.error_names]
            out[key] = forward_kinematics(sub, torch.zeros(0, dtype=e.dtype, device=e.device), e[idx] if idx else None)
        return out


def _dof(data: Measurements, setup: MeasurementSetup, n_params: int) -> int:
    if data.kind == "fixed_point":
        return 3 * len(data) + len(data.distances) - 3 * data.n_points - n_params
    return len(data) * setup.rows_per_sample - n_params


def residual_report(model: CalibrationModel, q: torch.Tensor, x: torch.Tensor, measured: torch.Tensor,
                    context: dict | None = None):
    """Per-sample position residual norm, m, ``(N,)`` (the probe origin for pose data, the RMS
    over markers for a marker body, the distance to the fixed point's mean for fixed-point data, whose
    ``measured`` is a :class:`~torchcal.fixed_points.FixedPoints`)."""
    if model.kind == "fixed_point":
        return model.residual(q[None], x[None], measured)[0, :3 * q.shape[0]].reshape(-1, 3).norm(dim=-1)
    ctx = as_context(context, q, (1, q.shape[0]))
    return _batched_residual_report(model, q[None], x[None], measured[None], ctx)[0]


def _batched_residual_report(model: CalibrationModel, q: torch.Tensor, x: torch.Tensor, measured: torch.Tensor,
                             context: dict | None = None) -> torch.Tensor:
    """:func:`residual_report` of ``B`` problems at once: ``q (B, N, n)``, ``x (B, n_params)``,
    ``measured (B, N, ...)`` as :func:`measured_tensor` gives it with a leading ``B``, ``context``
    ``{name: (B, N)}``; per-sample position residual norms, m, ``(B, N)`` (row ``b`` equals
    ``residual_report`` of problem ``b``)."""
    B, N = q.shape[:2]
    ctx = as_context(context, q, (B, N))
    return model.position_error(residuals(model, q, measured, x, context=ctx).reshape(B, N, -1))


def measured_tensor(data: Measurements) -> torch.Tensor:
    """What :func:`~torchcal.identify.identify` takes: ``(N, 4, 4)`` poses, ``(N, K, 3)`` points, or the
    :class:`~torchcal.fixed_points.FixedPoints` of fixed-point data (default distance weights)."""
    if data.kind == "fixed_point":
        return FixedPoints.of(data, dtype=data.q.dtype, device=data.q.device)
    if data.kind == "pose":
        return data.poses
    return data.points[:, 0] if data.kind == "point" else data.points


def _reweighted_fit(fit_once, report, robust, rounds, q, x0):
    """``fit_once(weights (N,), errors0)`` once, or -- with a robust loss -- ``rounds`` times, each time with the
    weights of the residuals ``report(x) -> (N,)`` m of the fit before (iteratively reweighted least squares).
    Returns ``(fit, weights, residuals at the solution)``; one weight per reading of ``q (N, n)``."""
    weights, fit, res = torch.ones(q.shape[0], dtype=q.dtype, device=q.device), None, None
    for _ in range(rounds if robust else 1):
        fit = fit_once(weights, x0 if fit is None else fit.errors[0])
        res = report(fit.errors[0])
        if robust is None:
            break
        weights = _robust_weights(res, robust)
    return fit, weights, res


def _outlier_rows(data: Measurements, res: torch.Tensor) -> tuple:
    """The source rows of the samples whose residual ``res (N,)`` exceeds median + OUTLIER_MAD MAD-sigmas."""
    med = res.median()
    mad = (res - med).abs().median() * 1.4826
    flagged = res > med + OUTLIER_MAD * mad.clamp_min(1e-12)
    return tuple(data.rows[i] for i in flagged.nonzero()[:, 0].tolist())


def _robust_weights(res: torch.Tensor, loss: str) -> torch.Tensor:
    s = ((res - res.median()).abs().median() * 1.4826).clamp_min(1e-12) + 1e-12
    u = res / (s * (1.345 if loss == "huber" else 2.385))
    return torch.where(u <= 1, torch.ones_like(u), 1.0 / u) if loss == "huber" else 1.0 / (1.0 + u * u)


def _parameter_sd(fit: IdentificationResult, dof: int) -> torch.Tensor:
    J = fit.solver.jac[0] if fit.solver.jac is not None else None
    if J is None or dof <= 0:
        return torch.full((len(fit.params),), float("nan"), dtype=fit.x.dtype, device=fit.x.device)
    sigma2 = 2 * float(fit.cost[0]) / dof
    A = J.T @ J
    evals, evecs = torch.linalg.eigh(A)
    tol = evals.max() * A.shape[0] * torch.finfo(A.dtype).eps * 10
    inv = torch.where(evals > tol, 1.0 / evals.clamp_min(1e-300), torch.zeros_like(evals))
    cov = sigma2 * (evecs * inv) @ evecs.T
    sd = torch.diagonal(cov).clamp_min(0).sqrt()
    # a parameter with weight in a direction the data cannot see gets no number
    unseen = (evecs[:, evals <= tol].abs() > 1e-6).any(-1)
    return torch.where(unseen, torch.full_like(sd, float("nan")), sd)


NOISE_TOL = 1e-4  # calibrate's noise-level stop: no parameter combination would move by 1 % of its SD
COND_WARN = 1e5  # a fit whose scaled condition number is above this gets a warning naming its weakest direction


def reading_warnings(chain: Chain, q: torch.Tensor, data: Measurements) -> list[str]:
    """What the readers' checks say of joint readings ``q (N, n)`` rad (m prismatic) given to the API:
    readings past the chain's joint limits, and revolute readings beyond +-2 pi (degrees read as
    radians?), each naming the data source, row and joint."""
    out = []
    names = chain.meta.get("joints") or [f"q{j + 1}" for j in range(chain.n_joints)]
    src = data.source or "data"
    rows = data.rows or tuple(range(1, len(data) + 1))
    revolute = torch.tensor(chain.joint_is_rotation, dtype=torch.bool, device=q.device)
    big = (q.abs() > 2 * math.pi * 1.01) & revolute
    if bool(big.any()):
        i, j = (int(v) for v in big.nonzero()[0])
        out.append(f"{src}, row {rows[i]}: joint {names[j]} = {float(q[i, j]):.6g} rad is beyond +-2 pi "
                   f"({int(big.sum())} reading(s) like it): were degrees given as radians?")
    out_ = chain.outside_limits(q)  # only limits the robot file states
    if bool(out_.any()):
        lim = chain.limits_tensor(q.dtype, q.device)
        i, j = (int(v) for v in out_.nonzero()[0])
        more = f" ({int(out_.sum()) - 1} more reading(s) outside the limits)" if int(out_.sum()) > 1 else ""
        f, unit = (180 / math.pi, "deg") if bool(revolute[j]) else (1e3, "mm")  # reports in deg and mm
        out.append(f"{src}, row {rows[i]}: joint {names[j]} = {float(q[i, j]) * f:.6g} {unit} is outside its "
                   f"limits [{float(lim[j, 0]) * f:.6g}, {float(lim[j, 1]) * f:.6g}] {unit}{more}; calibrating anyway")
    return out


def fit_warnings(fit: IdentificationResult, model: CalibrationModel, params: Sequence[str]) -> list[str]:
    """Warnings about a finished fit: it did not converge, or it converged on a poorly conditioned set
    (scaled condition number above :data:`COND_WARN`, the parameters of its weakest direction named)."""
    out = []
    if not bool(fit.success[0]):
        out.append(f"the fit did not converge: {fit.solver.messages[0]} (after {int(fit.solver.n_iter[0])} "
                   "iterations)")
    cond = float(fit.cond_scaled[0])
    if cond > COND_WARN and fit.solver.singular_values is not None and fit.solver.jac is not None:
        Js = fit.solver.jac[0] * fit.scale[0]
        _, _, Vh = torch.linalg.svd(Js, full_matrices=False)
        v = Vh[-1].abs()
        top = [params[i] for i in v.argsort(descending=True)[:3].tolist()]
        out.append(f"the identified parameters are poorly conditioned (scaled condition number {cond:.3g} > "
                   f"{COND_WARN:g}): the weakest direction is mostly {', '.join(top)}; their values are "
                   "uncertain (see their standard deviations)")
    return out


VALIDATION_RATIO = 10.0  # validation error this many times the training residual: not data of this robot and setup


def _validation_warnings(m: CalibrationModel, x: torch.Tensor, train_res: torch.Tensor,
                         validation: Measurements) -> list[str]:
    """A validation set the calibrated model fits :data:`VALIDATION_RATIO` times worse than its training
    data is another robot, another instrument placement or joints in another order: its choice of the
    regularisation means nothing."""
    qv = joint_readings(m.chain, validation)
    v = residual_report(m, qv, x, measured_tensor(validation), data_context(m, validation)).mean()
    t = train_res.mean()
    if float(v) > VALIDATION_RATIO * float(t):
        return [f"the validation data {validation.source or ''} are fitted {float(v / t):.0f} times worse than the "
                f"training data (mean {float(v) * 1e3:.3f} mm against {float(t) * 1e3:.3f} mm): are they of another "
                "robot, another instrument placement, or joints in another order? The regularisation chosen on "
                "them is not meaningful"]
    return []


def calibrate(chain: Chain, data: Measurements, model: str = "geometric", *, regularization: float | str = 0.0,
              validation: Measurements | None = None, robust: str | None = None, robust_rounds: int = 5,
              setup: MeasurementSetup | None = None, tool: torch.Tensor | None = None, max_iter: int = 100,
              noise_tol: float | None = NOISE_TOL, folds: int = 5, seed: int = 0,
              scalars: Sequence[str] = (), check_readings: bool = True,
              distance_weight: float | None = None, terms: Sequence[str] = ()) -> Calibration:
    """Calibrate ``chain`` from measured ``data`` (module docstring).

    Args:
        chain: the robot chain ending at the flange / tip (built without a tool link).
        data: the training measurements.
        model: one of :data:`MODELS`.
        regularization: prior weight toward the nominal (``identify(prior_weight=...)``), or ``"cv"``.
        validation: data to choose the regularisation on (instead of cross-validation).
        robust: None, ``"huber"`` or ``"cauchy"``.
        setup: the measurement setup (default: from the closed-form registration).
        tool: the nominal tool the user gives (marker points ``(K, 3)`` m in the tip frame, or the probe
            frame ``(4, 4)``): the model and its identifiable set are built on it, registration's estimate
            is the start of its errors (:func:`registered_setup`). Default: the registered tool.
        max_iter: LM iterations. noise_tol: stop at the noise level (:func:`torchcal.solve.least_squares`;
            None: MINPACK's tests alone). folds, seed: cross-validation folds and their seed.
        scalars: measured per-sample scalars whose linear drift of the joint offsets is identified too
            (``("temperature",)``: :class:`~torchcal.nongeometric.ScalarDrift`).
        check_readings: warn about readings past the joint limits or beyond +-2 pi
            (:func:`reading_warnings`; off where a reader has already checked them in the file's units).
        terms: names of registered error terms to identify with the model (:func:`build_model`; e.g.
            ``("thermal",)``: link lengths growing with the measured temperature).
        distance_weight: fixed-point data only: the weight of a known distance's row
            (:meth:`torchcal.fixed_points.FixedPoints.of`; default ``sqrt(N_i + N_j)``).

    Returns:
        :class:`Calibration`; its ``warnings`` say what the caller should know (readings past the
        limits, a fit that did not converge or is poorly conditioned).
    """
    check_choice("model", model, MODELS)
    if robust is not None:
        check_choice("robust", robust, ("huber", "cauchy"))
    if isinstance(regularization, str):
        check_choice("regularization", regularization, ("cv",))
    elif not (regularization >= 0 and math.isfinite(regularization)):
        raise ValueError(f"regularization must be a weight >= 0 or 'cv', got {regularization!r}")
    if setup is not None and tool is not None:
        raise ValueError("give either setup= (the whole measurement setup) or tool= (the nominal tool), not both")
    if validation is not None:
        validation.check_same_kind(data, f"validation data {validation.source or ''}",
                                   f"validate a calibration on the {data.kind} data of {data.source or 'the training data'}")
    q = joint_readings(chain, data)
    if validation is not None:
        joint_readings(chain, validation)  # the validation joints must match the robot's too
    notes = reading_warnings(chain, q, data) if check_readings else []
    for n in notes:
        _warnings.warn(n, UserWarning, stacklevel=2)
    if data.kind == "fixed_point":
        return _calibrate_fixed_points(chain, data, q, model, tool, regularization, validation, robust, robust_rounds,
                                       max_iter, noise_tol, distance_weight, tuple(scalars) + tuple(terms), notes)
    start = {}
    if setup is None:
        setup, start = registered_setup(chain, data, q, tool)
    if model == "hybrid":
        if scalars or terms:
            raise ValueError("model='hybrid' does not take drift or other extra terms yet; use geometric or physical")
        cal = _calibrate_hybrid(chain, data, q, setup, regularization, validation, robust, folds, seed, max_iter,
                                start, noise_tol)
        return replace(cal, warnings=tuple(notes) + tuple(fit_warnings(cal.fit, cal.model, cal.params)))
    m = build_model(chain, setup, model, scalars, data, terms)
    ctx = data_context(m, data)
    reduction = reduction_of(m) if model in ("geometric", "physical") else None
    params = model_parameters(m, model, reduction=reduction)
    if model in ("registration", "offsets") and (scalars or terms):  # the extra terms' parameters too
        params = params + m.term_names  # (build_model adds gravity to physical models only)
    meas = measured_tensor(data)
    x0 = m.vector(start, q.dtype, q.device)
    cv_table = ()
    if regularization == "cv":
        regularization, cv_table = _choose_regularization(m, params, q, meas, data, validation, folds, seed, max_iter,
                                                          x0, noise_tol)
    fit, weights, res = _reweighted_fit(
        lambda w, e0: identify(m, q, meas, params, scaling="jac", prior_weight=regularization, sample_weights=w,
                               max_iter=max_iter, return_jac=True, context=ctx, noise_tol=noise_tol, errors0=e0),
        lambda x: residual_report(m, q, x, meas, ctx), robust, robust_rounds, q, x0)
    x = fit.errors[0]
    sd = _parameter_sd(fit, _dof(data, setup, len(params)))
    outliers = _outlier_rows(data, res)
    notes += fit_warnings(fit, m, params)
    if validation is not None:
        notes += _validation_warnings(m, x, res, validation)
    return Calibration(model=m, name=model, params=params, x=x, sd=sd, reduction=reduction, fit=fit,
                       regularization=float(regularization), cv=cv_table, residuals=res, outliers=outliers,
                       weights=weights, data=data, warnings=tuple(notes))


def _calibrate_fixed_points(chain, data, q, model, tool, regularization, validation, robust, robust_rounds, max_iter,
                            noise_tol, distance_weight, scalars, notes) -> Calibration:
    """:func:`calibrate` of fixed-point data (module docstring): no instrument, the identifiable set on the
    data's Jacobian, the prior weight by leaving one group of points out (or on ``validation``)."""
    for what, bad in (("scalars / terms", bool(scalars)), ("model='hybrid'", model == "hybrid")):
        if bad:
            raise ValueError(f"{what} is not supported for fixed-point data ({data.source or 'data'}) yet; use "
                             "model='offsets', 'geometric' or 'physical' without it")
    setup = fixed_point_setup(chain, tool, q.dtype, q.device)
    m = build_model(chain, setup, model)
    fixed = FixedPoints.of(data, distance_weight=distance_weight, dtype=q.dtype, device=q.device)
    reduction = fixed_point_reduction(m, model, q, fixed)
    params = reduction.kept
    cv_table = ()
    if regularization == "cv":
        regularization, cv_table = choose_prior_weight(m, params, lambda d: joint_readings(chain, d), data,
                                                       validation=validation, distance_weight=distance_weight,
                                                       max_iter=max_iter, noise_tol=noise_tol)
    fit, weights, res = _reweighted_fit(  # reweighted: each point at its samples' weighted mean
        lambda w, e0: identify(m, q, fixed.with_weights(w), params, scaling="jac", prior_weight=regularization,
                               max_iter=max_iter, return_jac=True, noise_tol=noise_tol, errors0=e0),
        lambda x: residual_report(m, q, x, fixed), robust, robust_rounds, q, None)
    x = fit.errors[0]
    outliers = _outlier_rows(data, res)
    notes = notes + fit_warnings(fit, m, params)
    if len(point_groups(data)) < 2:
        notes.append(f"{data.source or 'the data'}: one group of fixed points (one placement): nothing tells how "
                     "the calibrated model does elsewhere; measure several placements and judge it on one left out")
    return Calibration(model=m, name=model, params=params, x=x, sd=_parameter_sd(fit, _dof(data, setup, len(params))),
                       reduction=reduction, fit=fit, regularization=float(regularization), cv=cv_table, residuals=res,
                       outliers=outliers, weights=weights, data=data, warnings=tuple(notes))


def _choose_regularization(m, params, q, meas, data, validation, folds, seed, max_iter, x0=None, noise_tol=None):
    """The prior weight of :data:`REGULARIZATION_GRID` with the lowest held-out mean position error:
    on ``validation`` (every weight fitted on all of ``data``) or by ``folds``-fold cross-validation
    (equal fold sizes, the remainder always in training); all fits in one batch."""
    grid = REGULARIZATION_GRID
    G = len(grid)
    ctx = data_context(m, data)
    if validation is not None:
        qv = joint_readings(m.chain, validation)
        weights = torch.tensor(grid, dtype=q.dtype, device=q.device)
        fit = identify(m, q.expand(G, *q.shape), meas.expand((G,) + meas.shape), params, scaling="jac",
                       prior_weight=weights, max_iter=max_iter, context=ctx, errors0=x0,
                       noise_tol=noise_tol)
        cv_ctx = data_context(m, validation)
        mv = measured_tensor(validation)
        res = _batched_residual_report(m, qv.expand(G, *qv.shape), fit.errors, mv.expand((G,) + mv.shape),
                                       None if cv_ctx is None else {k: v.expand(G, -1) for k, v in cv_ctx.items()})
        err = [float(res[g].mean()) for g in range(G)]
    else:
        train, test = zip(*kfold(q.shape[0], folds, seed))
        qs = torch.stack([q[t] for t in train]).repeat_interleave(G, 0)
        ms = torch.stack([meas[t] for t in train]).repeat_interleave(G, 0)
        pw = torch.tensor(grid, dtype=q.dtype, device=q.device).repeat(folds)
        fctx = None if ctx is None else {k: torch.stack([v[t] for t in train]).repeat_interleave(G, 0)
                                         for k, v in ctx.items()}
        fit = identify(m, qs, ms, params, scaling="jac", prior_weight=pw, max_iter=max_iter, context=fctx, errors0=x0,
                       noise_tol=noise_tol)
        # every (fold, weight) fit on its fold's held-out samples in one residual evaluation
        tidx = torch.stack(test).repeat_interleave(G, 0)  # (folds * G, size), fold-major like the fits
        tctx = None if ctx is None else {n: v[tidx] for n, v in ctx.items()}
        res = _batched_residual_report(m, q[tidx], fit.errors, meas[tidx], tctx)
        errs = torch.zeros(folds, G, dtype=q.dtype, device=q.device)
        for k in range(folds):
            for j in range(G):
                errs[k, j] = res[k * G + j].mean()
        err = errs.mean(0).tolist()
    best = min(range(G), key=lambda j: (round(err[j], 12), -grid[j]))
    return grid[best], tuple(zip(grid, err))


def _calibrate_hybrid(chain, data, q, setup, regularization, validation, robust, folds, seed, max_iter, start=None,
                      noise_tol=None):
    """``hybrid``: geometry + physical terms + a learned residual, each kept only where the
    cross-validation on the training data shows a gain beyond its fold-to-fold noise
    (:mod:`torchcal.learned`); then one alternating fit (LM for the parameters, Adam for the network)."""
    if robust is not None:
        raise ValueError("model='hybrid' does not support a robust loss yet; use robust=None")
    meas = measured_tensor(data)
    reg = 0.0 if regularization == "cv" else float(regularization)
    # the selection ranks candidates by CV differences of a few um, below what the noise-level stop leaves
    # undecided: its fits converge by MINPACK's tests (noise_tol=None); the final fit stops at the noise level
    sel = select(chain, setup, q, meas, folds=folds, seed=seed, prior_weight=reg, max_iter=max_iter, start=start,
                 noise_tol=None)
    cv_table = ()
    if regularization == "cv":
        m = CalibrationModel(chain, setup, physical_candidates(chain, (sel["physical"],), q)[sel["physical"]])
        params = reduction_of(m).kept
        reg, cv_table = _choose_regularization(m, params, q, meas, data, validation, folds, seed, max_iter,
                                               m.vector(start or {}, q.dtype, q.device), noise_tol)
    hf = fit_hybrid(chain, setup, q, meas, sel, prior_weight=reg, max_iter=max_iter, seed=seed, start=start,
                    noise_tol=noise_tol)
    sel = {**sel, "history": hf.history, "terms": [type(t).__name__ for t in hf.model.terms]}
    m, fit = hf.model, hf.fit
    x = fit.errors[0]
    res = residual_report(m, q, x, meas)
    sd = _parameter_sd(fit, _dof(data, setup, len(hf.params)))
    outliers = _outlier_rows(data, res)
    return Calibration(model=m, name="hybrid", params=hf.params, x=x, sd=sd, reduction=hf.reduction, fit=fit,
                       regularization=float(reg), cv=cv_table, residuals=res, outliers=outliers,
                       weights=torch.ones(len(data), dtype=q.dtype, device=q.device), data=data, selection=sel)
