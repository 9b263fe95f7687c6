"""One calibration model: a chain, a measurement setup and error terms.

``CalibrationModel(chain, setup, terms)`` predicts what the instrument measures at joint readings
``q`` for a parameter vector ``x`` over :attr:`CalibrationModel.names`:

1. the chain's geometric errors (``chain.error_names``), the instrument and tool frames'
   errors (:class:`~torchcal.measurement_setup.MeasurementSetup`), marker points, and the
   parameters of every error term, in that order;
2. joint-space error terms (:mod:`torchcal.nongeometric`: compliance, gear harmonics, ...) turn
   the readings into the actual joint values, ``q_actual = q + sum_t B_t(q) theta_t`` -- each term
   is linear in its parameters, with a *basis* ``B_t(q) (..., n_joints, P_t)``;
3. the chain wrapped by the setup (instrument -> chain -> tool) gives the measured point(s) or
   pose in the instrument frame.

The residual of a sample is ``prediction - measurement``: ``3 K`` rows of m for points, or
``(p - p_meas, w * rot(R R_meas^T))`` for poses (``w = setup.rotation_weight`` m/rad). Fixed-point data
(no instrument) measure nothing but which fixed point a sample's tool point sat at: ``measured`` is a
:class:`~torchcal.fixed_points.FixedPoints`, the rows are the predicted tool points about their fixed
points' means and the known distances' errors (``3 N + D`` rows). Jacobians
come from the batched kernels of :mod:`torchcal.jacobian` (``"auto"``: twists for poses, the carried
point's reverse passes for points; ``"twist"`` or ``"autograd"`` to force one); joint-space terms add their columns through the joint Jacobian, ``J_theta = J_q B(q)``.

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
from .measurement_setup import MARKER_PLACEHOLDER, MeasurementSetup

__all__ = ["CalibrationModel", "as_model"]


@dataclass(frozen=True)
class CalibrationModel:
    """A chain + a measurement setup + error terms (module docstring).

    Attributes:
        chain: the robot's kinematic chain with its geometric error parameters.
        setup: what the instrument sees and the instrument / tool frames.
        terms: joint-space error terms, each with ``names`` and ``basis(q) -> (..., n, P_t)``.
    """

    chain: Chain
    setup: MeasurementSetup = field(default_factory=MeasurementSetup)
    terms: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "terms", tuple(self.terms))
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
    def _frame_names(self) -> tuple[str, ...]:
        return tuple(n for n in self.wrapped.error_names if n not in MARKER_PLACEHOLDER)

    @cached_property
    def term_names(self) -> tuple[str, ...]:
        return tuple(n for t in self.terms for n in t.names)

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Every parameter: geometric and frame errors, marker points, term parameters."""
        return self._frame_names + self.setup.marker_names() + self.term_names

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
        """Per parameter: True for an angle (rad) -- and for term parameters, which are joint
        corrections per unit of their regressor -- False for a length (m)."""
        w = self.wrapped
        rot = dict(zip(w.error_names, w.param_is_rotation))
        return tuple(rot.get(n, False) if n in rot else not n.startswith("marker") for n in self.names)

    def param_index(self, names: Sequence[str]) -> list[int]:
        names = check_names("params", names, self.names)
        return [self.names.index(n) for n in names]

    def zeros(self, dtype=torch.float64) -> torch.Tensor:
        return torch.zeros(self.n_params, dtype=dtype)

    def vector(self, values: Mapping[str, float], dtype=torch.float64) -> torch.Tensor:
        """Parameter vector ``(P,)`` from ``{name: value}`` (SI); missing names are 0."""
        self.param_index(list(values))
        x = self.zeros(dtype)
        for k, v in values.items():
            x[self.names.index(k)] = float(v)
        return x

    def as_dict(self, x: torch.Tensor) -> dict[str, float]:
        check_last_dim("x", x, self.n_params, "one value per model parameter")
        return {n: float(v) for n, v in zip(self.names, x.tolist())}

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> CalibrationModel:
        """The same model with its setup's frames (and terms that have ``.to``) in ``dtype`` on ``device``;
        the chain holds plain numbers and follows its inputs."""
        terms = tuple(t.to(device=device, dtype=dtype) if callable(getattr(t, "to", None)) else t for t in self.terms)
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
        wn = self.wrapped.error_names
        frame_idx = [self.names.index(n) for n in wn if n not in MARKER_PLACEHOLDER]  # x -> wrapped columns
        frame_pos = [i for i, n in enumerate(wn) if n not in MARKER_PLACEHOLDER]
        marker_pos = [wn.index(n) for n in MARKER_PLACEHOLDER] if self.kind == "markers" else []
        n0 = len(self._frame_names)
        K = self.setup.n_markers
        marker_idx = list(range(n0, n0 + 3 * K)) if self.setup.marker_names() else []
        term_idx = list(range(n0 + len(marker_idx), self.n_params))
        return frame_idx, frame_pos, marker_pos, marker_idx, term_idx

    def chain_errors(self, x: torch.Tensor) -> torch.Tensor:
        """Error vector of :attr:`wrapped` ``(..., [K,] P_wrapped)`` from ``x (..., P)``; for a marker
        body one vector per marker ``(..., K, P_wrapped)`` (the placeholder holds marker k)."""
        frame_idx, frame_pos, marker_pos, marker_idx, _ = self._layout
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

    def actual_joints(self, q: torch.Tensor, x: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Readings plus the joint-space terms' corrections, ``(B, N, n)``; ``x (B, P)``. Terms with a
        ``joint_offset(q) -> (B, N, n)`` method (fixed learned terms, :mod:`torchcal.learned`) add it.
        ``context``: per-sample measured scalars ``{name: (B, N)}`` for terms that need them."""
        if not self.terms:
            return q
        th = x[..., self._layout[4]]
        qa = q + (self.term_basis(q, context) @ th[:, None, :, None])[..., 0]
        for t in self.terms:
            f = getattr(t, "joint_offset", None)
            if f is not None:
                qa = qa + f(q)
        return qa

    @cached_property
    def _cartesian_terms(self) -> tuple:
        return tuple(t for t in self.terms if getattr(t, "cartesian_offset", None) is not None)

    def cartesian_offset(self, q: torch.Tensor) -> torch.Tensor | None:
        """Sum of the fixed Cartesian terms' offsets ``cartesian_offset(q) -> (B, N, 3)`` (m, robot base
        frame), turned into the instrument frame by the setup's nominal rotation; None without such terms."""
        if not self._cartesian_terms:
            return None
        d = sum(t.cartesian_offset(q) for t in self._cartesian_terms)
        if self.setup.instrument is not None:
            d = d @ self.setup.instrument[:3, :3].to(d.dtype).T
        return d

    @cached_property
    def context_keys(self) -> tuple[str, ...]:
        """The per-sample measured scalars the terms need (e.g. ``("temperature",)``)."""
        return tuple(dict.fromkeys(k for t in self.terms for k in getattr(t, "context_keys", ())))

    def term_basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(..., n_joints, P_terms)``: joint correction per unit term parameter; terms with
        ``context_keys`` get ``context`` (their measured scalars, broadcastable to ``q.shape[:-1]``)."""
        missing = [k for k in self.context_keys if context is None or k not in context]
        if missing:
            raise ValueError(f"the model's terms need the per-sample measurement(s) {missing}; pass "
                             f"context={{{missing[0]!r}: tensor of shape {tuple(q.shape[:-1])}}}")
        return torch.cat([t.basis(q, context) if getattr(t, "context_keys", ()) else t.basis(q) for t in self.terms],
                         -1)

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
        x = self.zeros(q.dtype) if x is None else x
        qb, xb = (q if q.ndim == 3 else q[None]), (x if x.ndim == 2 else x[None])
        B = max(qb.shape[0], xb.shape[0])
        qb, xb = qb.expand(B, *qb.shape[1:]), xb.expand(B, xb.shape[-1])
        ctx = None if context is None else {k: torch.as_tensor(v, dtype=q.dtype).expand(qb.shape[:-1])
                                             for k, v in context.items()}
        qa = self.actual_joints(qb, xb, ctx)
        e = self.chain_errors(xb)
        if self.kind == "pose":
            R, p = kernels.compose(self.wrapped, qa, e[:, None])
            out = torch.cat([torch.cat([R, p[..., None]], -1),
                             torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=q.dtype).expand(R.shape[:-2] + (1, 4))], -2)
        elif self.kind == "markers":
            out = kernels.tcp(self.wrapped, qa[:, :, None, :], e[:, None])
        else:
            out = kernels.tcp(self.wrapped, qa, e[:, None])[:, :, None, :]
        d = self.cartesian_offset(qb)
        if d is not None:
            if self.kind == "pose":
                out = out.clone()
                out[..., :3, 3] = out[..., :3, 3] + d
            else:
                out = out + d[:, :, None, :]
        return out[0] if squeeze else out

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
        if method not in ("auto", "twist", "autograd"):
            raise ValueError(f"method must be 'auto', 'twist' or 'autograd', got {method!r}")
        method = kernels.jacobian_method(method, self.kind == "pose")
        cols = list(range(self.n_params)) if cols is None else list(cols)
        B, N = q.shape[:2]
        if self.kind == "fixed_point":  # the predicted points and their Jacobian, then the fixed points' rows
            fixed = _fixed(measured)
            zeros = q.new_zeros(B, N, 1, 3)
            p, J = self._point_rows_and_jacobian(q, x, zeros, cols, out_scale, context, method)
            r, Jr = fixed.rows_and_jacobian(p.reshape(B, N, 3) / out_scale, J.reshape(B, N, 3, -1))
            return out_scale * r, Jr
        return self._point_rows_and_jacobian(q, x, measured, cols, out_scale, context, method)

    def _point_rows_and_jacobian(self, q, x, measured, cols, out_scale, context, method):
        B, N = q.shape[:2]
        frame_idx, frame_pos, marker_pos, marker_idx, term_idx = self._layout
        qa = self.actual_joints(q, x, context).detach()
        e = self.chain_errors(x).detach()
        Pw = self.wrapped.n_params
        want_frames = [c for c in cols if c in frame_idx]
        wcols = sorted({frame_pos[frame_idx.index(c)] for c in want_frames} |
                       (set(marker_pos) if any(c in marker_idx for c in cols) else set()))
        with_joints = any(c in term_idx for c in cols)
        if self.kind == "pose":
            w = self.setup.rotation_weight
            Jq = None
            if method == "twist":
                outs = kernels.twist_jacobian(self.wrapped, qa, e[:, None], (B, N), with_joints=with_joints, pose=True)
                (R, p), Jw = outs[0], outs[1]
                if with_joints:
                    Jq = outs[2]
            else:
                (R, p), Jw = kernels.pose_jacobian_autograd(self.wrapped, qa, e[:, None], (B, N))
                if with_joints:
                    Jq = joint_jacobian(self.wrapped, qa, e[:, None], pose=True)
            Jw = torch.cat([Jw[..., :3, :], w * Jw[..., 3:, :]], -2) * out_scale  # (B, N, 6, Pw)
            d = self.cartesian_offset(q)
            r = out_scale * _pose_residual(R, p if d is None else p + d, measured, w)
            if Jq is not None:
                Jq = torch.cat([Jq[..., :3, :], w * Jq[..., 3:, :]], -2) * out_scale
            Jw_full = Jw
        else:
            K = self.setup.n_markers
            qk = qa[:, :, None, :]
            ek = e[:, None] if self.kind == "markers" else e[:, None, None, :]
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
        # assemble the requested columns
        blocks = []
        for c in cols:
            if c in frame_idx:
                blocks.append(Jw_full[..., frame_pos[frame_idx.index(c)]])
            elif c in marker_idx:
                k, a = divmod(marker_idx.index(c), 3)
                col = Jw_full[..., marker_pos[a]]  # (B, N, K, 3): marker k moves only its own point
                onehot = torch.zeros(self.setup.n_markers, dtype=col.dtype)
                onehot[k] = 1.0
                blocks.append(col * onehot[:, None])
            else:
                blocks.append(None)
        if with_joints:
            Bt = self.term_basis(q, context)  # (B, N, n, Pt)
            Jt = Jq @ (Bt if self.kind == "pose" else Bt[:, :, None])
            for i, c in enumerate(cols):
                if blocks[i] is None:
                    blocks[i] = Jt[..., term_idx.index(c)]
        J = torch.stack(blocks, -1).reshape(B, -1, len(cols))
        return r, J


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
