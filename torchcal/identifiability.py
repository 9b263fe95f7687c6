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
from .jacobian import tcp_and_jacobian
from .kinematics import Chain
from .solve import condition_number, numerical_rank, rank_rtol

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
]

SCALINGS = ("extreme", "jac", "none")
_TIE = 1e-3


def random_joint_configurations(chain: Chain, n: int, generator: torch.Generator | None = None,
                                dtype=torch.float64) -> torch.Tensor:
    """``n`` configurations uniform inside the joint limits, rad, ``(n, n_joints)``."""
    lim = chain.limits_tensor(dtype)
    u = torch.rand(n, chain.n_joints, generator=generator, dtype=dtype)
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * u


def extreme_scaling(chain: Chain, params: Sequence[str], *, q: torch.Tensor | None = None, n_poses: int = 20000,
                    seed: int = 0, errors: torch.Tensor | None = None, deviation: float = 1e-3,
                    data: str = "position") -> torch.Tensor:
    """Model-based extreme-value scaling (eqs. 31-33), ``(P,)`` in SI per unit scaled parameter.

    Args:
        chain, params: the model and the parameter columns.
        q: the pose set, rad, ``(n, n_joints)``; default ``n_poses`` configurations uniform inside
            the joint limits drawn with ``seed``.
        errors: where to linearise (default the nominal model).
        deviation: the TCP deviation of one scaled unit, m (the paper's 1 mm).
        data: ``"position"`` (TCP position) or ``"pose"`` (position and orientation, 1 mrad
            counting as 1 mm: the tool orientation parameters move only the orientation).
    """
    if q is None:
        q = random_joint_configurations(chain, n_poses, torch.Generator().manual_seed(seed))
    J = tcp_and_jacobian(chain, q, errors, params, pose=data == "pose")[1]  # (n, 3 or 6, P)
    worst = J.norm(dim=-2).amax(0)
    dead = [p for p, w in zip(params, worst.tolist()) if w == 0.0]
    if dead:
        raise IdentifiabilityError(f"parameter(s) {dead} do not move the TCP at any of the {q.shape[0]} poses; "
                                   "remove them from the identification model")
    return deviation / worst


def jacobian_scaling(J: torch.Tensor) -> torch.Tensor:
    """SciPy's ``x_scale="jac"``: inverse column norms of ``J (..., M, P)`` -> ``(..., P)``."""
    n = J.norm(dim=-2)
    return torch.where(n > 0, 1.0 / n.clamp_min(torch.finfo(J.dtype).tiny), torch.ones_like(n))


def scaled_jacobian(chain: Chain, q: torch.Tensor, params: Sequence[str], *, errors=None, scaling="extreme",
                    scale: torch.Tensor | None = None, data: str = "position", scaling_seed: int = 0):
    """Stacked identification Jacobian of a pose set and its column scale.

    Args:
        q: poses, rad, ``(..., N, n_joints)``; ``errors`` broadcast as ``(..., 1, n_params)``.
        scaling: one of :data:`SCALINGS`; ignored when ``scale`` is given.
        data: ``"position"`` (3 rows a pose) or ``"pose"`` (6 rows: position m, rotation rad).

    Returns:
        ``(J, Js, scale)``: unscaled ``(..., f N, P)`` (SI), scaled ``J diag(scale)``, and
        ``scale (..., P)``.
    """
    check_choice("data", data, ("position", "pose"))
    e = None if errors is None else errors.unsqueeze(-2)
    J = tcp_and_jacobian(chain, q, e, params, pose=data == "pose")[1]
    J = J.reshape(J.shape[:-3] + (-1, J.shape[-1]))
    if scale is None:
        check_choice("scaling", scaling, SCALINGS)
        if scaling == "extreme":
            scale = extreme_scaling(chain, params, seed=scaling_seed, data=data).to(J.dtype)
        elif scaling == "jac":
            scale = jacobian_scaling(J)
        else:
            scale = torch.ones(J.shape[-1], dtype=J.dtype)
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
            "cond_scaled": self.cond_scaled,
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


def prune(Js: torch.Tensor, params: Sequence[str], *, threshold: float = 100.0, rtol: float | None = None,
          min_params: int = 1) -> tuple[list[PruneStep], tuple[str, ...]]:
    """The paper's model optimisation on a scaled Jacobian ``(M, P)``.

    Returns the steps and the kept parameter names (module docstring for the rule).
    """
    names = list(params)
    cols = list(range(len(names)))
    steps = []
    while len(cols) > min_params:
        s, V, rank, _ = _svd(Js[:, cols], rtol)
        cond = float(s[0] / s[rank - 1])
        if rank == len(cols) and cond < threshold:
            break
        k = _pick(torch.diagonal(_null_projector(V, rank)) if rank < len(cols) else V[:, -1])
        removed = names[cols[k]]
        del cols[k]
        s2, _, rank2, _ = _svd(Js[:, cols], rtol)
        steps.append(PruneStep(removed, float(s2[0] / s2[rank2 - 1]), rank2))
    return steps, tuple(names[c] for c in cols)


def analyze(Js: torch.Tensor, params: Sequence[str], *, n_poses: int, J_unscaled: torch.Tensor | None = None,
            rtol: float | None = None, threshold: float = 100.0, scale: torch.Tensor | None = None) -> Identifiability:
    """SVD analysis of a scaled Jacobian ``Js (M, P)`` (module docstring)."""
    if Js.ndim != 2 or Js.shape[1] != len(params):
        raise ValueError(f"Js must have shape (M, {len(params)}), got {tuple(Js.shape)}")
    if Js.shape[0] < Js.shape[1]:
        raise IdentifiabilityError(f"{Js.shape[0]} equations for {Js.shape[1]} parameters: at least as many "
                                   "equations as parameters are needed; add poses")
    if not bool(torch.isfinite(Js).all()):
        raise IdentifiabilityError("the Jacobian holds NaN/Inf; check the poses and errors")
    s, V, rank, rt = _svd(Js, rtol)
    cond = float(s[0] / s[rank - 1])
    order = sorted(range(len(params)), key=lambda i: (-round(abs(float(V[i, -1])), 12), i))
    weakest = tuple((params[i], abs(float(V[i, -1]))) for i in order)
    deps = _groups(_null_projector(V, rank), params) if rank < len(params) else []
    cond_u = None
    if J_unscaled is not None:
        su = torch.linalg.svdvals(J_unscaled)
        ru = int((su > su[0] * rt).sum())
        cond_u = float(su[0] / su[ru - 1])
    steps, kept = prune(Js, params, threshold=threshold, rtol=rtol)
    return Identifiability(
        params=tuple(params), n_equations=Js.shape[0], n_poses=n_poses, singular_values=tuple(s.tolist()),
        rank=rank, rtol=rt, cond_scaled=cond, cond_unscaled=cond_u, weakest=weakest,
        dependencies=tuple(deps), indices=_indices(s, n_poses), pruning=tuple(steps), kept=kept,
        threshold=threshold, scale=tuple(scale.tolist()) if scale is not None else (),
    )


def identifiability(chain: Chain, q: torch.Tensor, params: Sequence[str] | None = None, *,
                    errors: torch.Tensor | None = None, scaling: str = "extreme", scale: torch.Tensor | None = None,
                    data: str = "position", threshold: float = 100.0, rtol: float | None = None,
                    scaling_seed: int = 0) -> Identifiability:
    """Is this pose set good? SVD analysis of its identification Jacobian.

    Args:
        chain: the model. q: the pose set, rad, ``(N, n_joints)``.
        params: columns (default all of the chain's error parameters).
        errors: linearise at this robot, SI ``(n_params,)`` (default nominal).
        scaling, scale, data: as in :func:`scaled_jacobian`.
        threshold: condition number the pruning aims below. rtol: rank tolerance.

    Returns:
        :class:`Identifiability`.
    """
    params = tuple(check_names("params", params, chain.error_names)) if params is not None else chain.error_names
    if q.ndim != 2:
        raise ValueError(f"q must be one pose set of shape (N, {chain.n_joints}), got {tuple(q.shape)}")
    J, Js, sc = scaled_jacobian(chain, q, params, errors=errors, scaling=scaling, scale=scale, data=data,
                                scaling_seed=scaling_seed)
    return analyze(Js, params, n_poses=q.shape[0], J_unscaled=J, rtol=rtol, threshold=threshold, scale=sc)
