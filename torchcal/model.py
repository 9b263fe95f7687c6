"""One calibration model: a chain, a measurement setup and error terms.

``CalibrationModel(chain, setup, terms)`` predicts what the instrument measures at joint readings
``q`` for a parameter vector ``x`` over :attr:`CalibrationModel.names`:

1. its parameter blocks (:attr:`CalibrationModel.blocks`, each a :class:`~torchcal.terms.ParameterBlock`):
   the instrument frame's errors, the chain's geometric errors (``chain.error_names``), the tool frame's
   errors (:class:`~torchcal.measurement_setup.MeasurementSetup`), marker points (:mod:`torchcal.blocks`),
   and every error term's parameters, in that order;
2. error terms (:class:`~torchcal.terms.ErrorTerm`) -- each linear in its parameters -- act where they
   say: joint terms (:mod:`torchcal.nongeometric`: compliance, gear harmonics, ...) turn the readings into
   the actual joint values, ``q_actual = q + sum_t B_t(q) theta_t`` with a *basis* ``B_t(q) (..., n_joints,
   P_t)``; elementary terms (:mod:`torchcal.thermal`) change the chain's elementary values per sample,
   ``e_n = e + sum_t E_t,n theta_t``; fixed (learned) terms add a joint or Cartesian offset;
3. the chain wrapped by the setup (instrument -> chain -> tool) gives the measured point(s) or
   pose in the instrument frame.

The residual of a sample is ``prediction - measurement``: ``3 K`` rows of m for points, or
``(p - p_meas, w * rot(R R_meas^T))`` for poses (``w = setup.rotation_weight`` m/rad). Fixed-point data
(no instrument) measure nothing but which fixed point a sample's tool point sat at: ``measured`` is a
:class:`~torchcal.fixed_points.FixedPoints`, the rows are the predicted tool points about their fixed
points' means and the known distances' errors (``3 N + D`` rows). Jacobians
come from the batched kernels of :mod:`torchcal.jacobian` (``"auto"``: twists for poses, the carried
point's reverse passes for points; ``"twist"`` or ``"autograd"`` to force one); joint terms add their
columns through the joint Jacobian, ``J_theta = J_q B(q)``, elementary terms through the error Jacobian,
``J_theta = J_e E_n``.

Shapes: ``q (B, N, n_joints)``; ``x (B, P)``; residuals ``(B, N * rows_per_sample)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import torch

from .errors import check_last_dim, check_names
from .jacobian import joint_jacobian, orientation_error
from . import _kernels as kernels
from .kinematics import Chain
from .fixed_points import FixedPoints
from .blocks import ElementaryErrors, MarkerPoints, model_blocks
from .measurement_setup import MARKER_PLACEHOLDER, MeasurementSetup
from .terms import ACTS_ON, ErrorTerm, ParameterBlock, as_context

__all__ = ["CalibrationModel", "as_model"]


@dataclass(frozen=True)
class CalibrationModel:
    """A chain + a measurement setup + error terms (module docstring).

    Attributes:
        chain: the robot's kinematic chain with its geometric error parameters.
        setup: what the instrument sees and the instrument / tool frames.
        terms: error terms, each an :class:`~torchcal.terms.ErrorTerm`.
    """

    chain: Chain
    setup: MeasurementSetup = field(default_factory=MeasurementSetup)
    terms: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "terms", tuple(self.terms))
        for t in self.terms:
            if not isinstance(t, ErrorTerm) or t.acts_on not in ACTS_ON:
                raise TypeError(f"CalibrationModel: every term must be a torchcal.terms.ErrorTerm acting on one of "
                                f"{ACTS_ON}, got {t!r}")
        names = self.names
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"CalibrationModel: parameter name(s) {dup} appear in more than one part of the model")

    # ---- parameters ------------------------------------------------------------------------
    @cached_property
    def wrapped(self) -> Chain:
        """The chain the instrument sees: instrument link -> chain -> tool link."""
        return self.setup.wrap(self.chain)

    @cached_property
    def blocks(self) -> tuple[ParameterBlock, ...]:
        """Every block of parameters (:mod:`torchcal.terms`), in the order of :attr:`names`: the instrument
        frame, the geometry, the tool frame, the marker points (:mod:`torchcal.blocks`; each where it has
        parameters), then the terms."""
        return model_blocks(self.wrapped, self.setup) + self.terms

    @cached_property
    def term_names(self) -> tuple[str, ...]:
        return tuple(n for t in self.terms for n in t.names)

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Every parameter: the blocks' names, block by block."""
        return tuple(n for b in self.blocks for n in b.names)

    @cached_property
    def setup_names(self) -> tuple[str, ...]:
        """The parameters of the measurement setup: the instrument and tool frames' errors, the marker points."""
        return tuple(n for b in self.blocks if b.role == "setup" for n in b.names)

    def block_of(self, name: str) -> ParameterBlock:
        """The block that holds parameter ``name``."""
        self.param_index([name])
        return next(b for b in self.blocks if name in b.names)

    @cached_property
    def offset_names(self) -> tuple[str, ...]:
        """The chain's joint offsets (the error parameters of its joint elementaries)."""
        return tuple(e.error for e in self.chain.elementaries if e.joint is not None and e.error is not None)

    @property
    def n_params(self) -> int:
        return len(self.names)

    @property
    def n_joints(self) -> int:
        return self.chain.n_joints

    @property
    def kind(self) -> str:
        return self.setup.kind

    @cached_property
    def param_is_rotation(self) -> tuple[bool, ...]:
        """Per parameter: True for an angle (rad) -- and for joint-term parameters, which are joint
        corrections per unit of their regressor -- False for a length (m) or another unit."""
        return tuple(u == "rad" for u in self.param_units)

    @cached_property
    def param_units(self) -> tuple[str, ...]:
        """Per parameter its SI unit (its block's): ``"m"``, ``"rad"``, or a term's (e.g. ``"1/K"``)."""
        return tuple(u for b in self.blocks for u in b.units)

    @cached_property
    def _term_columns(self) -> dict[str, list[tuple[ErrorTerm, list[int]]]]:
        """Per ``acts_on`` kind, the terms and the indices of their parameters in ``x``."""
        out: dict[str, list] = {k: [] for k in ACTS_ON}
        for t in self.terms:
            out[t.acts_on].append((t, [self.names.index(n) for n in t.names]))
        return out

    @cached_property
    def _kind_indices(self) -> dict[str, list[int]]:
        """Per kind of term, the columns of its parameters in ``x`` (built once: read on every Jacobian)."""
        return {kind: [i for _, idx in cols for i in idx] for kind, cols in self._term_columns.items()}

    def param_index(self, names: Sequence[str]) -> list[int]:
        names = check_names("params", names, self.names)
        return [self.names.index(n) for n in names]

    def zeros(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return torch.zeros(self.n_params, dtype=dtype, device=device)

    def vector(self, values: Mapping[str, float], dtype=torch.float64, device=None) -> torch.Tensor:
        """Parameter vector ``(P,)`` from ``{name: value}`` (SI); missing names are 0."""
        self.param_index(list(values))
        x = self.zeros(dtype, device)
        for k, v in values.items():
            x[self.names.index(k)] = float(v)
        return x

    def as_dict(self, x: torch.Tensor) -> dict[str, float]:
        check_last_dim("x", x, self.n_params, "one value per model parameter")
        return {n: float(v) for n, v in zip(self.names, x.tolist())}

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> CalibrationModel:
        """The same model with its setup's frames (and terms that have ``.to``) in ``dtype`` on ``device``;
        the chain holds plain numbers and follows its inputs."""
        terms = tuple(t.to(device=device, dtype=dtype) for t in self.terms)
        return CalibrationModel(self.chain, self.setup.to(dtype, device), terms)

    def points_model(self) -> CalibrationModel:
        """For fixed-point data, the same model measuring its tool point directly (in the base frame): what
        the rows of the fixed points are made of, and what a model-based analysis (random poses, no fixed
        points) can linearise; any other model itself."""
        if self.kind != "fixed_point":
            return self
        return CalibrationModel(self.chain, replace(self.setup, kind="point"), self.terms)

    def with_terms(self, *terms) -> CalibrationModel:
        return CalibrationModel(self.chain, self.setup, self.terms + tuple(terms))

    # ---- the pieces of x ---------------------------------------------------------------------
    @cached_property
    def _layout(self):
        """Where the structural blocks sit: ``frame_idx`` (columns of ``x``) set the wrapped chain's error columns
        ``frame_pos``; ``marker_idx`` (columns of ``x``) are the marker points, which go in the placeholder's
        columns ``marker_pos``."""
        frame_idx, frame_pos, marker_idx, i = [], [], [], 0
        for b in self.blocks:
            if isinstance(b, ElementaryErrors):
                frame_idx += range(i, i + len(b.names))
                frame_pos += b.columns
            elif isinstance(b, MarkerPoints):
                marker_idx += range(i, i + len(b.names))
            i += len(b.names)
        wn = self.wrapped.error_names
        marker_pos = [wn.index(n) for n in MARKER_PLACEHOLDER] if self.kind == "markers" else []
        return frame_idx, frame_pos, marker_pos, marker_idx

    def chain_errors(self, x: torch.Tensor) -> torch.Tensor:
        """Error vector of :attr:`wrapped` ``(..., [K,] P_wrapped)`` from ``x (..., P)``; for a marker
        body one vector per marker ``(..., K, P_wrapped)`` (the placeholder holds marker k)."""
        frame_idx, frame_pos, marker_pos, marker_idx = self._layout
        Pw = self.wrapped.n_params
        e = x.new_zeros(x.shape[:-1] + (Pw,))
        e[..., frame_pos] = x[..., frame_idx]
        if self.kind != "markers":
            return e
        K = self.setup.n_markers
        m = self.setup.marker_nominal(x.dtype).expand(x.shape[:-1] + (K, 3))
        if marker_idx:
            m = m + x[..., marker_idx].reshape(x.shape[:-1] + (K, 3))
        e = e.unsqueeze(-2).expand(x.shape[:-1] + (K, Pw)).clone()
        e[..., marker_pos] = m
        return e

    def marker_points(self, x: torch.Tensor) -> torch.Tensor:
        """The marker points of a marker body at ``x (P,)`` (nominal plus identified), m in the tip frame, ``(K, 3)``."""
        return self.chain_errors(x)[..., self._layout[2]]

    def elementary_bases(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor | None:
        """The elementary terms' bases side by side, ``(B, N, P_wrapped, P_elementary)`` (their parameters in
        model order), or None without such terms."""
        terms = self._term_columns["elementaries"]
        return torch.cat([t.elementary_basis(self.wrapped, q, context) for t, _ in terms], -1) if terms else None

    def sample_errors(self, x: torch.Tensor, q: torch.Tensor, context: dict | None = None,
                      E: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`chain_errors` with a sample axis: ``(B, 1, [K,] P_wrapped)``, or ``(B, N, [K,] P_wrapped)`` where
        elementary terms change the values per sample (``q (B, N, n)``, ``x (B, P)``; ``E`` their
        :meth:`elementary_bases` when already computed)."""
        e = self.chain_errors(x)[:, None]
        idx = self._kind_indices["elementaries"]
        if not idx:
            return e
        E = self.elementary_bases(q, context) if E is None else E
        inc = (E @ x[:, None, idx, None])[..., 0]  # (B, N, Pw)
        return e + (inc[:, :, None, :] if self.kind == "markers" else inc)

    def actual_joints(self, q: torch.Tensor, x: torch.Tensor, context: dict | None = None,
                      basis: torch.Tensor | None = None) -> torch.Tensor:
        """Readings plus the joint terms' corrections, ``(B, N, n)``; ``x (B, P)``. Fixed (learned) joint terms
        add their ``joint_offset(q) -> (B, N, n)`` (:mod:`torchcal.learned`). ``context``: per-sample measured
        scalars ``{name: (B, N)}`` for terms that need them; ``basis``: :meth:`term_basis` of ``q`` when the
        caller has it already."""
        joint_terms = self._term_columns["joints"]
        if not joint_terms:
            return q
        th = x[..., self._kind_indices["joints"]]
        if th.shape[-1] and basis is None:
            basis = self.term_basis(q, context)
        qa = q + (basis @ th[:, None, :, None])[..., 0] if th.shape[-1] else q
        for t, _ in joint_terms:
            f = t.joint_offset(q)
            if f is not None:
                qa = qa + f
        return qa

    def cartesian_offset(self, q: torch.Tensor) -> torch.Tensor | None:
        """Sum of the fixed Cartesian terms' offsets ``cartesian_offset(q) -> (B, N, 3)`` (m, robot base
        frame), turned into the instrument frame by the setup's nominal rotation; None without such terms."""
        offsets = [d for d in (t.cartesian_offset(q) for t, _ in self._term_columns["point"]) if d is not None]
        if not offsets:
            return None
        d = sum(offsets)
        if self.setup.instrument is not None:
            d = d @ self.setup.instrument[:3, :3].to(d.dtype).T
        return d

    @cached_property
    def context_keys(self) -> tuple[str, ...]:
        """The per-sample measured scalars the terms need (e.g. ``("temperature",)``)."""
        return tuple(dict.fromkeys(k for t in self.terms for k in t.context_keys))

    def term_basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(..., n_joints, P_joint_terms)``: joint correction per unit parameter of the joint terms; terms with
        ``context_keys`` get ``context`` (their measured scalars, broadcastable to ``q.shape[:-1]``)."""
        missing = [k for k in self.context_keys if context is None or k not in context]
        if missing:
            raise ValueError(f"the model's terms need the per-sample measurement(s) {missing}; pass "
                             f"context={{{missing[0]!r}: tensor of shape {tuple(q.shape[:-1])}}}")
        return torch.cat([t.basis(q, context) for t, _ in self._term_columns["joints"]], -1)

    # ---- prediction ---------------------------------------------------------------------------
    def predict(self, q: torch.Tensor, x: torch.Tensor | None = None, context: dict | None = None):
        """What the instrument would measure.

        Args:
            q: joint readings, rad (m prismatic), ``(B, N, n)`` or ``(N, n)``.
            x: parameters ``(B, P)`` or ``(P,)``; None = nominal.
            context: per-sample measured scalars ``{name: (B, N) or (N,)}`` for terms that need them.

        Returns:
            points ``(B, N, K, 3)`` m (point and fixed-point data: K = 1, in the base frame for the
            latter), or frames ``(B, N, 4, 4)`` for pose data (leading B dropped when neither input has it).
        """
        squeeze = q.ndim == 2 and (x is None or x.ndim == 1)
        x = self.zeros(q.dtype, q.device) if x is None else x
        qb, xb = (q if q.ndim == 3 else q[None]), (x if x.ndim == 2 else x[None])
        B = max(qb.shape[0], xb.shape[0])
        qb, xb = qb.expand(B, *qb.shape[1:]), xb.expand(B, xb.shape[-1])
        ctx = as_context(context, q, qb.shape[:-1])
        qa = self.actual_joints(qb, xb, ctx)
        es = self.sample_errors(xb, qb, ctx)  # (B, 1 or N, [K,] Pw)
        if self.kind == "pose":
            R, p = kernels.compose(self.wrapped, qa, es)
            out = torch.cat([torch.cat([R, p[..., None]], -1),
                             q.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(R.shape[:-2] + (1, 4))], -2)
        elif self.kind == "markers":
            out = kernels.tcp(self.wrapped, qa[:, :, None, :], es)
        else:
            out = kernels.tcp(self.wrapped, qa, es)[:, :, None, :]
        d = self.cartesian_offset(qb)
        if d is not None:
            if self.kind == "pose":
                out = out.clone()
                out[..., :3, 3] = out[..., :3, 3] + d
            else:
                out = out + d[:, :, None, :]
        return out[0] if squeeze else out

    def position_error(self, rows: torch.Tensor) -> torch.Tensor:
        """Per-sample position error ``(..., N)`` from this model's residual rows ``(..., N, R)`` (their units):
        the probe origin's for pose data, the RMS over the points for point and marker data."""
        if self.kind == "pose":
            return rows[..., :3].norm(dim=-1)
        return rows.reshape(rows.shape[:-1] + (-1, 3)).norm(dim=-1).pow(2).mean(-1).sqrt()

    def residual(self, q: torch.Tensor, x: torch.Tensor, measured: torch.Tensor | FixedPoints,
                 context: dict | None = None) -> torch.Tensor:
        """Prediction minus measurement, ``(B, N * rows_per_sample)`` m (module docstring); for fixed-point data
        the ``(B, 3 N + D)`` rows of ``measured``, a :class:`~torchcal.fixed_points.FixedPoints`."""
        if self.kind == "fixed_point":
            return _fixed(measured).rows(self.predict(q, x, context)[..., 0, :])
        if self.kind == "pose":
            T = self.predict(q, x, context)
            return _pose_residual(T[..., :3, :3], T[..., :3, 3], measured, self.setup.rotation_weight)
        return (self.predict(q, x, context) - measured).flatten(1)

    def residual_and_jacobian(self, q: torch.Tensor, x: torch.Tensor, measured: torch.Tensor,
                              cols: Sequence[int] | None = None, out_scale: float = 1.0, context: dict | None = None,
                              method: str = "auto"):
        """Residual ``(B, M)`` and its Jacobian ``(B, M, len(cols))`` w.r.t. ``x[:, cols]``, both
        multiplied by ``out_scale``; ``q (B, N, n)``, ``x (B, P)``, ``measured`` as :meth:`predict`.
        ``method``: ``"twist"`` (:func:`torchcal._kernels.twist_jacobian`), ``"autograd"`` (reverse passes)
        or ``"auto"`` (twists for poses, reverse passes for points: the faster of the two); they agree
        to rounding."""
        if self.kind == "fixed_point":  # the predicted points and their Jacobian, then the fixed points' rows
            fixed = _fixed(measured)
            p, J = self.tool_points_and_jacobian(q, x, cols, out_scale, context, method)
            r, Jr = fixed.rows_and_jacobian(p / out_scale, J)
            return out_scale * r, Jr
        cols = list(range(self.n_params)) if cols is None else list(cols)
        return self._point_rows_and_jacobian(q, x, measured, cols, out_scale, context, _method(method, self.kind))

    def tool_points_and_jacobian(self, q: torch.Tensor, x: torch.Tensor, cols: Sequence[int] | None = None,
                                 out_scale: float = 1.0, context: dict | None = None, method: str = "auto"):
        """The predicted tool points ``(B, N, 3)`` of point or fixed-point data (in the base frame for the latter)
        and their Jacobian ``(B, N, 3, len(cols))`` w.r.t. ``x[:, cols]``, both times ``out_scale``: what the
        fixed points' rows are made of (:meth:`residual_and_jacobian`, the data's reduction)."""
        cols = list(range(self.n_params)) if cols is None else list(cols)
        B, N = q.shape[:2]
        p, J = self._point_rows_and_jacobian(q, x, q.new_zeros(B, N, 1, 3), cols, out_scale, context,
                                             _method(method, self.kind))
        return p.reshape(B, N, 3), J.reshape(B, N, 3, -1)

    def _point_rows_and_jacobian(self, q, x, measured, cols, out_scale, context, method):
        """Rows and Jacobian columns ``cols`` of instrument data (and of the points of fixed-point data): the
        kernels' Jacobians w.r.t. the wrapped chain's errors and the joints, then each column -- a frame error,
        a marker coordinate, a joint term's ``J_q B`` or an elementary term's ``J_e E`` -- assembled."""
        B, N = q.shape[:2]
        frame_idx, frame_pos, marker_pos, marker_idx = self._layout
        joint_idx, elem_idx = self._kind_indices["joints"], self._kind_indices["elementaries"]
        Bt = self.term_basis(q, context) if joint_idx else None  # (B, N, n, P_joint): once, for qa and J
        qa = self.actual_joints(q, x, context, Bt).detach()
        E = self.elementary_bases(q, context) if elem_idx else None  # (B, N, Pw, P_elem)
        es = self.sample_errors(x, q, context, E).detach()
        Pw = self.wrapped.n_params
        with_elems = any(c in elem_idx for c in cols)
        wcols = sorted({frame_pos[frame_idx.index(c)] for c in cols if c in frame_idx} |
                       (set(marker_pos) if any(c in marker_idx for c in cols) else set()) |
                       (set(E.abs().sum((0, 1, 3)).nonzero()[:, 0].tolist()) if with_elems else set()))
        with_joints = any(c in joint_idx for c in cols)
        if self.kind == "pose":
            w = self.setup.rotation_weight
            Jq = None
            if method == "twist":
                outs = kernels.twist_jacobian(self.wrapped, qa, es, (B, N), with_joints=with_joints, pose=True)
                (R, p), Jw = outs[0], outs[1]
                if with_joints:
                    Jq = outs[2]
            else:
                (R, p), Jw = kernels.pose_jacobian_autograd(self.wrapped, qa, es, (B, N))
                if with_joints:
                    Jq = joint_jacobian(self.wrapped, qa, es, pose=True)
            Jw_full = torch.cat([Jw[..., :3, :], w * Jw[..., 3:, :]], -2) * out_scale  # (B, N, 6, Pw)
            d = self.cartesian_offset(q)
            r = out_scale * _pose_residual(R, p if d is None else p + d, measured, w)
            if Jq is not None:
                Jq = torch.cat([Jq[..., :3, :], w * Jq[..., 3:, :]], -2) * out_scale
        else:
            K = self.setup.n_markers
            qk = qa[:, :, None, :]
            ek = es if self.kind == "markers" else es[:, :, None, :]
            if method == "twist":
                outs = kernels.twist_jacobian(self.wrapped, qk, ek, (B, N, K), wcols, with_joints=with_joints,
                                              out_scale=out_scale)
            else:
                outs = kernels.position_jacobian_autograd(self.wrapped, qk, ek, (B, N, K), wcols or None,
                                                          with_joints=with_joints, out_scale=out_scale)
            y, Jsub = outs[0], outs[1]
            Jq = outs[2] if with_joints else None  # (B, N, K, 3, n)
            d = self.cartesian_offset(q)
            r = out_scale * ((y if d is None else y + d[:, :, None, :]) - measured).flatten(1)
            Jw_full = Jsub.new_zeros(Jsub.shape[:-1] + (Pw,))
            if wcols:
                Jw_full[..., wcols] = Jsub
        pose = self.kind == "pose"
        Jt = Jq @ (Bt if pose else Bt[:, :, None]) if with_joints else None
        Je = Jw_full @ (E if pose else E[:, :, None]) if with_elems else None
        blocks = []
        for c in cols:
            if c in frame_idx:
                blocks.append(Jw_full[..., frame_pos[frame_idx.index(c)]])
            elif c in marker_idx:
                k, a = divmod(marker_idx.index(c), 3)
                col = Jw_full[..., marker_pos[a]]  # (B, N, K, 3): marker k moves only its own point
                onehot = torch.zeros(self.setup.n_markers, dtype=col.dtype, device=col.device)
                onehot[k] = 1.0
                blocks.append(col * onehot[:, None])
            elif c in joint_idx:
                blocks.append(Jt[..., joint_idx.index(c)])
            else:
                blocks.append(Je[..., elem_idx.index(c)])
        J = torch.stack(blocks, -1).reshape(B, -1, len(cols))
        return r, J


def _method(method: str, kind: str) -> str:
    """The Jacobian method of :meth:`CalibrationModel.residual_and_jacobian` (``"auto"`` resolved for ``kind``)."""
    if method not in ("auto", "twist", "autograd"):
        raise ValueError(f"method must be 'auto', 'twist' or 'autograd', got {method!r}")
    return kernels.jacobian_method(method, kind == "pose")


def _fixed(measured) -> FixedPoints:
    if not isinstance(measured, FixedPoints):
        raise TypeError(f"fixed-point data are measured by a FixedPoints (which sample sat at which fixed point, the "
                        f"known distances), got {type(measured).__name__}")
    return measured


def _pose_residual(R, p, measured, w):
    return torch.cat([p - measured[..., :3, 3], w * orientation_error(R, measured[..., :3, :3])], -1).flatten(1)


def as_model(model, data: str = "position") -> CalibrationModel:
    """A :class:`CalibrationModel` from a model, or from a bare chain whose end point (``data="position"``)
    or end frame (``"pose"``) is what is measured, in the chain's base frame."""
    if isinstance(model, CalibrationModel):
        return model
    if isinstance(model, Chain):
        return CalibrationModel(model, MeasurementSetup(kind="pose" if data == "pose" else "point", rotation_weight=1.0))
    raise TypeError(f"model must be a CalibrationModel or a Chain, got {type(model).__name__}")
