"""Column scaling, SVD, condition numbers, observability indices and model pruning.

Scaling (eqs. 31-33). ``"extreme"``: the paper's model-based extreme values,
``sigma_i = 1 mm / max_q ||d p_tcp / d k_i (q)||`` over a large pose set (the standard scenario
names 20000 configurations uniform inside the joint limits): the parameter change that moves
the TCP by at most 1 mm anywhere. ``"jac"``: ``sigma_i = 1 / ||J_i||`` on the data at hand
(SciPy's ``x_scale="jac"``). ``"none"``: SI units. The scaled Jacobian is ``J diag(sigma)``.

Condition number (eq. 30): ``S_1 / S_r`` with ``S_r`` the smallest singular value above the rank
tolerance (eq. 29 in the 2-norm would give its square). The numerical rank counts singular
values above ``rtol * S_1``, ``rtol = max(M, P) * eps(dtype)`` unless given (numpy's
``matrix_rank`` rule).

Weakest direction (eqs. 34-35): the right singular vector of the smallest singular value;
parameters ranked by ``|v_P|``. Exact dependencies (singular values below the tolerance) are
reported as groups of parameters: connected components of the null-space projector
``N N^T`` (basis independent) with ``|(N N^T)_ij| > 1e-3``.

Observability indices on the scaled Jacobian, singular values ``s_1 >= ... >= s_L``, ``m``
poses: ``O1 = (s_1 ... s_L)^(1/L) / sqrt(m)`` (Borm & Menq), ``O2 = s_L / s_1`` (Driels & Pathre),
``O3 = s_L`` (Nahvi et al.), ``O4 = s_L^2 / s_1`` (noise amplification, Nahvi & Hollerbach),
``O5 = 1 / (1/s_1 + ... + 1/s_L)`` (Sun & Hollerbach).

Pruning (the paper's model optimisation): while the scaled condition number is at or above
the threshold (default 100) or the Jacobian is rank deficient, remove the parameter with the
largest ``|v_P|`` -- or, when exactly dependent, the largest diagonal entry of the null-space
projector -- and recompute. Ties (within a relative 1e-3 of the largest) go to the parameter
that comes first in the model's order, so float32 and float64 agree wherever the singular
values are well separated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from .errors import IdentifiabilityError, check_choice, check_names
from .kinematics import random_configurations
from .model import CalibrationModel, as_model
from .solve import condition_number, numerical_rank, rank_rtol
from .terms import as_context

__all__ = [
    "SCALINGS",
    "extreme_scaling",
    "jacobian_scaling",
    "scaled_jacobian",
    "Identifiability",
    "PruneStep",
    "analyze",
    "prune",
    "identifiability",
    "condition_numbers",
    "random_joint_configurations",
    "column_scale",
    "sample_jacobian",
    "Reduction",
    "identifiable_parameters",
    "DEFAULT_REDUCTION_RTOL",
    "reduction_of",
]

SCALINGS = ("extreme", "jac", "none")
UNOBSERVED_RTOL = 1e-9  # a column below this fraction of the strongest is zero to rounding: not observed at all
_TIE = 1e-3


def random_joint_configurations(chain, n: int, generator: torch.Generator | None = None,
                                dtype=torch.float64, device=None) -> torch.Tensor:
    """``n`` configurations uniform inside the joint limits, rad, ``(n, n_joints)`` (see
    :func:`torchcal.kinematics.random_configurations`); ``chain`` may be a model."""
    return random_configurations(getattr(chain, "chain", chain), n, generator, dtype, device)


def sample_jacobian(model, q: torch.Tensor, params: Sequence[str] | None = None, *, x: torch.Tensor | None = None,
                    data: str = "position", context: dict | None = None) -> torch.Tensor:
    """Identification Jacobian of one pose set, one block per sample: ``(N, rows, P)``, SI.

    Args:
        model: a :class:`~torchcal.model.CalibrationModel` or a chain (whose end point, or end frame
            with ``data="pose"``, is measured).
        q: poses, rad, ``(N, n_joints)``. params: columns (default all of the model's).
        x: linearise at these parameters, SI ``(n_params,)`` of the model (default nominal).
        context: the samples' measured scalars ``{name: (N,)}`` for terms that need them (default:
            drawn uniform in +-1 unit about each term's reference).
    """
    m = as_model(model, data).points_model()
    names = m.names if params is None else tuple(check_names("params", params, m.names))
    x = m.zeros(q.dtype, q.device) if x is None else x.to(q.dtype)
    qb, xb = q[None], x.reshape(1, -1)
    if context is None and m.context_keys:
        # no measured scalars given (random poses): draw them uniform in +-1 unit about each term's reference,
        # enough to tell a drift from a constant offset
        g = torch.Generator().manual_seed(0)
        context = {k: torch.rand(q.shape[0], generator=g, dtype=q.dtype).to(q.device) * 2 - 1 +
                   next(getattr(t, "reference", 0.0) for t in m.terms if k in t.context_keys)
                   for k in m.context_keys}
    ctx = as_context(context, q, (1, q.shape[-2]))
    measured = m.predict(qb, xb, ctx).detach()
    _, J = m.residual_and_jacobian(qb, xb, measured, m.param_index(names), context=ctx)
    return J.reshape(q.shape[0], -1, len(names))


def extreme_scaling(model, params: Sequence[str], *, q: torch.Tensor | None = None, n_poses: int = 20000,
                    seed: int = 0, errors: torch.Tensor | None = None, deviation: float = 1e-3,
                    data: str = "position", device=None) -> torch.Tensor:
    """Model-based extreme-value scaling (eqs. 31-33), ``(P,)`` in SI per unit scaled parameter.

    Args:
        model, params: the model (or a chain) and the parameter columns.
        q: the pose set, rad, ``(n, n_joints)``; default ``n_poses`` configurations uniform inside
            the joint limits drawn with ``seed``.
        errors: where to linearise (default the nominal model).
        deviation: the measurement deviation of one scaled unit, m (the paper's 1 mm).
        data: for a bare chain: ``"position"`` or ``"pose"`` (position and orientation, 1 mrad
            counting as 1 mm); a model's own setup decides otherwise (its residual rows, with the
            setup's rotation weight).
    """
    if q is None:
        q = random_joint_configurations(model, n_poses, torch.Generator().manual_seed(seed), device=device)
    J = sample_jacobian(model, q, params, x=errors, data=data)  # (n, rows, P)
    worst = (J * J).sum(-2).amax(0).sqrt()  # the largest column norm (6x faster than norm over a 3-axis)
    dead = [p for p, w in zip(params, worst.tolist()) if w == 0.0]
    if dead:
        raise IdentifiabilityError(f"parameter(s) {dead} do not move the measurement at any of the {q.shape[0]} "
                                   "poses; remove them from the identification model")
    return deviation / worst


def jacobian_scaling(J: torch.Tensor) -> torch.Tensor:
    """SciPy's ``x_scale="jac"``: inverse column norms of ``J (..., M, P)`` -> ``(..., P)``.

    A column at rounding level -- norm at most ``max(M, P) eps`` times the largest of its problem
    (numpy's rank tolerance), e.g. a rotation about an axis through the measured point -- is a zero
    column, scale 1 (as SciPy does for exact zeros): ``1 / norm`` would blow rounding noise up to a
    unit column and let the solver take arbitrary steps along it."""
    n = J.norm(dim=-2)
    floor = n.amax(-1, keepdim=True) * max(J.shape[-2:]) * torch.finfo(J.dtype).eps
    return torch.where(n > floor, 1.0 / n.clamp_min(torch.finfo(J.dtype).tiny), torch.ones_like(n))


def column_scale(model, params: Sequence[str], scaling: str, *, J: torch.Tensor | None = None, data: str = "position",
                 seed: int = 0, n_poses: int = 20000, dtype=torch.float64, device=None) -> torch.Tensor:
    """The one scaling dispatch of torchcal (identify, identifiability, campaigns and the CLI use it).

    Args:
        scaling: ``"extreme"`` (eqs. 31-33 over ``n_poses`` random configurations drawn with
            ``seed``), ``"jac"`` (inverse column norms of the data's Jacobian ``J (..., M, P)``) or
            ``"none"``.

    Returns:
        ``(P,)`` (or ``J``'s batch + ``(P,)`` for ``"jac"``), SI per scaled unit.
    """
    check_choice("scaling", scaling, SCALINGS)
    if scaling == "extreme":
        return extreme_scaling(model, params, seed=seed, n_poses=n_poses, data=data, device=device).to(dtype)
    if scaling == "jac":
        if J is None:
            raise ValueError("scaling='jac' needs the Jacobian of the data")
        return jacobian_scaling(J)
    return torch.ones(len(params), dtype=dtype, device=device)


def scaled_jacobian(model, q: torch.Tensor, params: Sequence[str], *, errors=None, scaling="extreme",
                    scale: torch.Tensor | None = None, data: str = "position", scaling_seed: int = 0):
    """Stacked identification Jacobian of a pose set and its column scale.

    Args:
        model: a model or a chain. q: poses, rad, ``(N, n_joints)``; ``errors`` ``(n_params,)``.
        scaling: one of :data:`SCALINGS`; ignored when ``scale`` is given.
        data: for a bare chain, ``"position"`` (3 rows a pose) or ``"pose"`` (6 rows).

    Returns:
        ``(J, Js, scale)``: unscaled ``(rows N, P)`` (SI), scaled ``J diag(scale)``, and ``scale (P,)``.
    """
    check_choice("data", data, ("position", "pose"))
    J = sample_jacobian(model, q, params, x=errors, data=data)
    J = J.reshape(-1, J.shape[-1])
    if scale is None:
        scale = column_scale(model, params, scaling, J=J, data=data, seed=scaling_seed, dtype=J.dtype)
    return J, J * scale.unsqueeze(-2), scale


def condition_numbers(J: torch.Tensor, rtol: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cond, rank)`` of ``J (..., M, P)``: ``S_1 / S_r`` (eq. 30) and the numerical rank."""
    s = torch.linalg.svdvals(J)
    rank = numerical_rank(s, J.shape[-2:], rtol)
    return condition_number(s, rank), rank


@dataclass(frozen=True)
class PruneStep:
    """One step of the model optimisation: ``removed`` and the scaled condition number after."""

    removed: str
    cond_scaled_after: float
    rank_after: int


@dataclass(frozen=True)
class Identifiability:
    """SVD analysis of one scaled identification Jacobian (see the module docstring).

    ``singular_values`` descending; ``weakest`` ``[(name, |v_P| entry)]`` largest first;
    ``dependencies`` groups of exactly dependent parameters; ``indices`` O1..O5;
    ``pruning`` the model optimisation steps and ``kept`` the parameters left.
    """

    params: tuple[str, ...]
    n_equations: int
    n_poses: int
    singular_values: tuple[float, ...]
    rank: int
    rtol: float
    cond_scaled: float
    cond_unscaled: float | None
    weakest: tuple[tuple[str, float], ...]
    dependencies: tuple[tuple[str, ...], ...]
    indices: dict
    pruning: tuple[PruneStep, ...] = ()
    kept: tuple[str, ...] = ()
    threshold: float = 100.0
    scale: tuple[float, ...] = field(default=(), repr=False)
    scaling: str = "extreme"
    cond_scaled_rank: float | None = None

    @property
    def n_params(self) -> int:
        return len(self.params)

    @property
    def removed(self) -> tuple[str, ...]:
        return tuple(s.removed for s in self.pruning)

    def to_dict(self) -> dict:
        """The JSON form used by ``python -m torchcal identifiability --json``."""
        return {
            "n_params": self.n_params,
            "params": list(self.params),
            "n_equations": self.n_equations,
            "rank": self.rank,
            "rank_rtol": self.rtol,
            "cond_unscaled": self.cond_unscaled,
            "cond_scaled": self.cond_scaled if math.isfinite(self.cond_scaled) else None,
            "cond_scaled_over_rank": self.cond_scaled_rank,
            "scaling": self.scaling,
            "singular_values": list(self.singular_values),
            "weakest": [{"name": n, "weight": w} for n, w in self.weakest],
            "dependencies": [list(g) for g in self.dependencies],
            "pruning": [{"removed": s.removed, "cond_scaled_after": s.cond_scaled_after, "rank_after": s.rank_after}
                        for s in self.pruning],
            "kept": list(self.kept),
            "threshold": self.threshold,
            "indices": self.indices,
        }


def _svd(J, rtol):
    U, s, Vh = torch.linalg.svd(J, full_matrices=False)
    rt = rank_rtol(J.shape, J.dtype, rtol)
    rank = int((s > s[0] * rt).sum())
    return s, Vh.transpose(0, 1), rank, rt


def _pick(weights: torch.Tensor) -> int:
    """Index of the largest weight; ties within a relative _TIE go to the first."""
    w = weights.abs()
    return int(torch.nonzero(w >= w.max() * (1 - _TIE))[0])


def _null_projector(V, rank):
    N = V[:, rank:]
    return N @ N.T


def _groups(Pn: torch.Tensor, names: Sequence[str]) -> list[tuple[str, ...]]:
    involved = [i for i in range(len(names)) if float(Pn[i, i]) > _TIE]
    groups, seen = [], set()
    for i in involved:
        if i in seen:
            continue
        stack, comp = [i], set()
        while stack:
            a = stack.pop()
            if a in comp:
                continue
            comp.add(a)
            stack += [b for b in involved if b not in comp and abs(float(Pn[a, b])) > _TIE]
        seen |= comp
        groups.append(tuple(names[k] for k in sorted(comp)))
    return groups


def _indices(s: torch.Tensor, n_poses: int) -> dict:
    s = s.double()
    L = s.numel()
    sL, s1 = float(s[-1]), float(s[0])
    with torch.no_grad():
        o1 = float(torch.exp(torch.log(s.clamp_min(1e-300)).mean())) / math.sqrt(n_poses)
        o5 = float(1.0 / (1.0 / s.clamp_min(1e-300)).sum()) if sL > 0 else 0.0
    return {"O1": o1, "O2": sL / s1 if s1 > 0 else 0.0, "O3": sL, "O4": sL * sL / s1 if s1 > 0 else 0.0, "O5": o5,
            "L": L}


def check_threshold(threshold) -> float:
    """A pruning threshold must be a finite condition number > 1 (a negative or NaN one would
    prune the model down to a single parameter)."""
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        raise TypeError(f"threshold must be a number (a condition number > 1, e.g. 100), got {threshold!r}") from None
    if not (math.isfinite(t) and t > 1):
        raise ValueError(f"threshold must be a finite condition number > 1 (e.g. 100), got {threshold!r}")
    return t


def prune(Js: torch.Tensor, params: Sequence[str], *, threshold: float = 100.0, rtol: float | None = None,
          min_params: int = 1, max_steps: int | None = None, exactly: int | None = None
          ) -> tuple[list[PruneStep], tuple[str, ...]]:
    """The paper's model optimisation on a scaled Jacobian ``(M, P)``.

    Returns the steps and the kept parameter names (module docstring for the rule); at most
    ``max_steps`` removals; ``exactly=k`` removes k parameters by the SVD rule whatever the
    condition number (``exactly=1``: the paper's single step from 27 to 26 parameters).
    """
    if exactly is not None:
        max_steps = exactly
    threshold = check_threshold(threshold)
    names = list(params)
    cols = list(range(len(names)))
    steps = []
    while len(cols) > min_params and (max_steps is None or len(steps) < max_steps):
        s, V, rank, _ = _svd(Js[:, cols], rtol)
        cond = float(s[0] / s[rank - 1])
        if rank == len(cols) and cond < threshold and exactly is None:
            break
        k = _pick(torch.diagonal(_null_projector(V, rank)) if rank < len(cols) else V[:, -1])
        removed = names[cols[k]]
        del cols[k]
        s2, _, rank2, _ = _svd(Js[:, cols], rtol)
        steps.append(PruneStep(removed, float(s2[0] / s2[rank2 - 1]), rank2))
    return steps, tuple(names[c] for c in cols)


def analyze(Js: torch.Tensor, params: Sequence[str], *, n_poses: int, J_unscaled: torch.Tensor | None = None,
            rtol: float | None = None, threshold: float = 100.0, scale: torch.Tensor | None = None,
            scaling: str = "given") -> Identifiability:
    """SVD analysis of a scaled Jacobian ``Js (M, P)`` (module docstring). A rank-deficient
    Jacobian reports ``cond_scaled = inf`` (``cond_scaled_rank`` holds ``S_1 / S_r`` over its rank)."""
    threshold = check_threshold(threshold)
    if Js.ndim != 2 or Js.shape[1] != len(params):
        raise ValueError(f"Js must have shape (M, {len(params)}), got {tuple(Js.shape)}")
    if Js.shape[0] < Js.shape[1]:
        raise IdentifiabilityError(f"{Js.shape[0]} equations for {Js.shape[1]} parameters: at least as many "
                                   "equations as parameters are needed; add poses")
    if not bool(torch.isfinite(Js).all()):
        raise IdentifiabilityError("the Jacobian holds NaN/Inf; check the poses and errors")
    s, V, rank, rt = _svd(Js, rtol)
    cond_r = float(s[0] / s[rank - 1])
    cond = cond_r if rank == len(params) else math.inf
    order = sorted(range(len(params)), key=lambda i: (-round(abs(float(V[i, -1])), 12), i))
    weakest = tuple((params[i], abs(float(V[i, -1]))) for i in order)
    deps = _groups(_null_projector(V, rank), params) if rank < len(params) else []
    cond_u = None
    if J_unscaled is not None:
        cond_u = float(condition_numbers(J_unscaled, rt)[0])
    steps, kept = prune(Js, params, threshold=threshold, rtol=rtol)
    return Identifiability(
        params=tuple(params), n_equations=Js.shape[0], n_poses=n_poses, singular_values=tuple(s.tolist()),
        rank=rank, rtol=rt, cond_scaled=cond, cond_unscaled=cond_u, weakest=weakest,
        dependencies=tuple(deps), indices=_indices(s, n_poses), pruning=tuple(steps), kept=kept,
        threshold=threshold, scale=tuple(scale.tolist()) if scale is not None else (), scaling=scaling,
        cond_scaled_rank=cond_r,
    )


def identifiability(model, q: torch.Tensor, params: Sequence[str] | None = None, *,
                    errors: torch.Tensor | None = None, scaling: str = "extreme", scale: torch.Tensor | None = None,
                    data: str = "position", threshold: float = 100.0, rtol: float | None = None,
                    scaling_seed: int = 0) -> Identifiability:
    """Is this pose set good? SVD analysis of its identification Jacobian.

    Args:
        model: a :class:`~torchcal.model.CalibrationModel` or a chain. q: the pose set, rad,
            ``(N, n_joints)``.
        params: columns (default all of the model's parameters).
        errors: linearise at these parameters, SI ``(n_params,)`` (default nominal).
        scaling, scale, data: as in :func:`scaled_jacobian`; the report names the scaling used.
        threshold: condition number the pruning aims below. rtol: rank tolerance.

    Returns:
        :class:`Identifiability`.
    """
    m = as_model(model, data)
    params = tuple(check_names("params", params, m.names)) if params is not None else m.names
    if q.ndim != 2:
        raise ValueError(f"q must be one pose set of shape (N, {m.n_joints}), got {tuple(q.shape)}")
    check_threshold(threshold)
    J, Js, sc = scaled_jacobian(m, q, params, errors=errors, scaling=scaling, scale=scale, data=data,
                                scaling_seed=scaling_seed)
    return analyze(Js, params, n_poses=q.shape[0], J_unscaled=J, rtol=rtol, threshold=threshold, scale=sc,
                   scaling="given" if scale is not None else scaling)


# ----------------------------------------------------------------------------------------------
# Reduction of a complete (redundant) model to an identifiable set
# ----------------------------------------------------------------------------------------------
DEFAULT_REDUCTION_RTOL = 1e-4  # float64 and float32 (1000 eps = 1.2e-4 there)


@dataclass(frozen=True)
class Reduction:
    """Outcome of :func:`identifiable_parameters`.

    ``kept`` identifiable parameters (model order); ``removed`` with, for each, the kept
    parameters it duplicates (``groups``); ``rank`` of the kept columns (always ``len(kept)``),
    ``cond`` their condition number (column-normalised Jacobian) and ``rtol`` the tolerance used;
    ``unobserved`` the parameters whose columns are zero to rounding (below :data:`UNOBSERVED_RTOL` of the
    strongest): they move nothing the data see (for fixed-point data, the base frame's gauge);
    ``negligible`` those whose columns are not zero but below ``rtol`` of the strongest (a tool point
    0.1 mm off a joint axis makes that joint's offset one).
    """

    kept: tuple[str, ...]
    removed: tuple[str, ...]
    groups: tuple[tuple[str, ...], ...]
    rank: int
    cond: float
    data: str
    rtol: float = DEFAULT_REDUCTION_RTOL
    unobserved: tuple[str, ...] = ()
    negligible: tuple[str, ...] = ()

    def to_dict(self):
        return {"data": self.data, "n_identifiable": len(self.kept), "kept": list(self.kept),
                "removed": list(self.removed), "groups": [list(g) for g in self.groups], "rank": self.rank,
                "cond_scaled": self.cond, "rtol": self.rtol, "unobserved": list(self.unobserved),
                "negligible": list(self.negligible)}


def identifiable_parameters(model, data: str = "position", *, params: Sequence[str] | None = None,
                            n_poses: int = 256, seed: int = 0, rtol: float | None = None,
                            dtype=torch.float64) -> Reduction:
    """Reduce a (redundant) error model to the parameters identifiable from its data.

    Rule (deterministic): over ``n_poses`` configurations uniform inside the joint limits, the
    columns of the column-normalised identification Jacobian are taken in model order (base to
    tool) and a parameter is kept unless its column lies within ``rtol`` of the span of the
    columns already kept (its distance to an orthonormal basis of the kept columns, grown one
    column at a time by Gram-Schmidt applied twice -- orthogonal to rounding even for nearly
    dependent columns -- so the whole pass costs one QR factorisation, not one per column). Then the kept set itself is checked: while its
    smallest singular value is below ``rtol`` times its largest, the parameter with the largest
    weight in the null direction (the last in model order among ties) is removed too. So the
    kept set's own rank always equals its size. ``rtol`` defaults to ``max(1e-4, 1000 eps(dtype))``:
    a column closer than that to the span of the others moves the measurement independently by less
    than 1e-4 of its own effect (0.1 um for an error that moves the point by 1 mm) -- nothing an
    instrument sees -- and URDF angles rounded to 5 digits (``1.5708``, ``3.14159``) leave exactly
    dependent columns 1e-6..3e-5 apart.

    Args:
        model: a :class:`~torchcal.model.CalibrationModel` or a chain.
        data: for a bare chain, ``"position"`` (3 equations a pose) or ``"pose"`` (6).
        params: candidate parameters (default all of the model's).
    """
    check_choice("data", data, ("position", "pose"))
    m = as_model(model, data)
    names = list(params) if params is not None else list(m.names)
    q = random_joint_configurations(m, n_poses, torch.Generator().manual_seed(seed), dtype=dtype)
    J = sample_jacobian(m, q, names, x=m.zeros(dtype, q.device), data=data).reshape(-1, len(names))
    return reduce_columns(J, names, rtol=rtol, data=data)


def data_reduction(model: CalibrationModel, q: torch.Tensor, measured, *, params: Sequence[str] | None = None,
                   x: torch.Tensor | None = None, rtol: float | None = None) -> Reduction:
    """:func:`identifiable_parameters` on the data's own Jacobian: the rows of ``model`` at the data's joint
    readings ``q (N, n)`` and measurements (``measured`` as :func:`torchcal.identify.identify` takes it, one
    problem), linearised at ``x`` (default nominal). For fixed-point data (``measured`` a
    :class:`~torchcal.fixed_points.FixedPoints`) the Jacobian is taken gauge-free
    (:meth:`~torchcal.fixed_points.FixedPoints.gauge_free`), so the base frame's directions come out as
    columns that move nothing the data see: ``Reduction.unobserved`` names them."""
    names = list(params) if params is not None else list(model.names)
    x = model.zeros(q.dtype, q.device) if x is None else x.to(q.dtype)
    cols = model.param_index(names)
    if model.kind == "fixed_point":  # the points' Jacobian, then the fixed points' rows, gauge-free
        p, Jp = model.tool_points_and_jacobian(q[None], x[None], cols)
        J = measured.gauge_free(p, measured.rows_and_jacobian(p, Jp)[1])[0]
    else:
        _, J = model.residual_and_jacobian(q[None], x[None], measured[None], cols)
        J = J[0]
    return reduce_columns(J, names, rtol=rtol, data="data")


def reduce_columns(J: torch.Tensor, names: Sequence[str], *, rtol: float | None = None,
                   data: str = "position") -> Reduction:
    """The rule of :func:`identifiable_parameters` on a given Jacobian ``J (M, P)`` with columns ``names``."""
    names = list(names)
    dtype = J.dtype
    norms = J.norm(dim=0)
    rt = rtol if rtol is not None else max(DEFAULT_REDUCTION_RTOL, 1000 * torch.finfo(dtype).eps)
    Jn = J / norms.clamp_min(torch.finfo(dtype).tiny)
    kept, removed, groups = [], [], []
    M = Jn.shape[0]
    Q = torch.zeros(M, len(names), dtype=torch.float64, device=J.device)  # orthonormal basis of the kept columns
    zero = norms <= UNOBSERVED_RTOL * norms.max()
    dead = norms <= rt * norms.max()  # moves the measurement by less than rtol of the strongest column, per unit:
    for i, n in enumerate(names):       # zero (e.g. a rotation about an axis through the point, to rounding)
        if bool(dead[i]):
            removed.append(n)
            groups.append((n,))
            continue
        col = Jn[:, i].double()
        k = len(kept)
        # distance to the span of the kept columns: classical Gram-Schmidt twice (orthogonal to rounding,
        # unlike one pass of Gram-Schmidt on near-dependent columns), one column at a time
        Qk = Q[:, :k]
        c1 = Qk.T @ col
        resid = col - Qk @ c1
        c2 = Qk.T @ resid
        resid = resid - Qk @ c2
        dist = float(resid.norm()) if k else 1.0
        if dist > rt:
            Q[:, k] = resid / resid.norm()
            kept.append(i)
        else:
            removed.append(n)
            groups.append(i)  # its partners are named once the kept set is final (below)
    while True:  # the kept set's own rank, from its singular values
        U, s, Vh = torch.linalg.svd(Jn[:, kept].double(), full_matrices=False)
        if float(s[-1]) > rt * float(s[0]) or len(kept) <= 1:
            break
        w = Vh[-1].abs()
        k = int(torch.nonzero(w >= w.max() * (1 - _TIE))[-1])
        partners = [names[kept[j]] for j in range(len(kept)) if j != k and float(w[j]) > 1e-3]
        removed.append(names[kept[k]])
        groups.append(tuple([names[kept[k]]] + partners))
        del kept[k]
    for g, i in enumerate(groups):  # a dependent column's least-squares coefficients on the final kept columns
        if isinstance(i, int):      # before it name the parameters it duplicates (a well-conditioned fit:
            prev = [k for k in kept if k < i]  # the kept set's rank is its size)
            coef = torch.linalg.lstsq(Jn[:, prev].double(), Jn[:, i:i + 1].double()).solution
            groups[g] = tuple([names[i]] + [names[j] for j, c in zip(prev, coef[:, 0].tolist()) if abs(c) > 1e-3])
    return Reduction(kept=tuple(names[k] for k in kept), removed=tuple(removed), groups=tuple(groups),
                     rank=len(kept), cond=float(s[0] / s[-1]), data=data, rtol=rt,
                     unobserved=tuple(n for n, z in zip(names, zero.tolist()) if z),
                     negligible=tuple(n for n, d, z in zip(names, dead.tolist(), zero.tolist()) if d and not z))


# ----------------------------------------------------------------------------------------------
# The reduction of a model, once per process
# ----------------------------------------------------------------------------------------------
_REDUCTIONS: dict = {}  # reduction memo: key -> (chain, Reduction); see reduction_of
_REDUCTIONS_SIZE = 64


def _tensor_key(t: torch.Tensor | None):
    return None if t is None else (str(t.dtype), tuple(t.shape), t.detach().cpu().contiguous().numpy().tobytes())


def _plain_key(v):
    """A hashable copy of a term attribute made of numbers, strings, None and sequences of them;
    None (not memoisable) for anything else (tensors, modules, ...)."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (tuple, list)):
        items = tuple(_plain_key(x) for x in v)
        return None if any(x is None and y is not None for x, y in zip(items, v)) else ("seq", items)
    if isinstance(v, dict):
        items = tuple((k, _plain_key(x)) for k, x in sorted(v.items(), key=lambda kv: str(kv[0])))
        return None if any(x is None and y is not None for (_, x), y in zip(items, [v[k] for k, _ in items])) \
            else ("map", items)
    return None


def _term_key(term, chain):
    """What a physical term's regressors depend on: its class and its plain attributes (the chain
    must be the model's own). None for a term that holds anything else (a learned network)."""
    out = []
    for k, v in sorted(vars(term).items()):
        if k == "chain":
            if v is not chain:
                return None
            continue
        if k == "_memo":
            continue
        pk = _plain_key(v)
        if pk is None and v is not None:
            return None
        out.append((k, pk))
    return (type(term).__module__, type(term).__qualname__, tuple(out))


def _reduction_key(model: CalibrationModel, params: Sequence[str] | None):
    """Everything :func:`~torchcal.identifiability.identifiable_parameters` reads of ``model``
    (its chain by identity, the setup's frames by value, the terms' definitions); None when a term
    cannot be keyed."""
    s = model.setup
    terms = tuple(_term_key(t, model.chain) for t in model.terms)
    if any(t is None for t in terms):
        return None
    return (id(model.chain), model.chain.error_names, s.kind, _tensor_key(s.instrument), _tensor_key(s.tool),
            s.identify_instrument, s.identify_tool, float(s.rotation_weight), terms, model.names,
            None if params is None else tuple(params))


def reduction_of(model: CalibrationModel, params: Sequence[str] | None = None) -> Reduction:
    """:func:`~torchcal.identifiability.identifiable_parameters` of ``model`` (over ``params``), computed
    once per process for equal models: the reduction draws its own seeded poses, so it depends on the
    model only, and one calibration study builds the same model many times (every model name of a
    condition, the hybrid's candidates and its final fit). The same :class:`Reduction` object is returned."""
    key = _reduction_key(model, params)
    if key is None:
        return identifiable_parameters(model, params=params)
    hit = _REDUCTIONS.get(key)
    if hit is not None and hit[0] is model.chain:
        return hit[1]
    red = identifiable_parameters(model, params=params)
    _REDUCTIONS[key] = (model.chain, red)
    while len(_REDUCTIONS) > _REDUCTIONS_SIZE:
        del _REDUCTIONS[next(iter(_REDUCTIONS))]
    return red
