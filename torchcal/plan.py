"""Measurement plans: points in layers on the surface of boxes, and joint configurations reaching them.

Layout (the standard scenario's ``plan.layout``): ``m`` points on the lateral surface of an
axis-aligned box, in ``layers`` equidistant horizontal layers (bottom and top included), counts
as even as possible with the extra points going to layers 0, 2, 1, 3 (then 4, 6, 5, 7, ...),
equally spaced along each layer's perimeter starting at ``(xmin, ymin)`` counter-clockwise,
odd layers shifted by half a spacing.

Pose policy (``plan.pose_policy``): per point the wrist angles are drawn -- ``q4 ~ U(-90, 90)``
deg, ``|q5| ~ U(20, 90)`` deg with a random sign, ``q6 ~ U(-180, 180)`` deg -- and ``q1..q3`` are
solved on the nominal model so the TCP reaches the point (damped Newton, batched, from
several elbow-up seeds), keeping the first solution that is elbow up (the elbow above the
shoulder-wrist line), faces the point (``q1`` turns the arm towards it) and lies inside the
joint limits. A point with no such solution raises :class:`UnreachableError` naming its index
and coordinates; it is never dropped or replaced.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .errors import UnreachableError
from .kinematics import Chain, _elementary_frames, _tcp

__all__ = ["Box", "box_surface_points", "draw_wrist_angles", "solve_position_ik", "Plan", "plan_poses"]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, m: ``lo = (xmin, ymin, zmin)``, ``hi = (xmax, ymax, zmax)``."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    name: str = ""

    def __post_init__(self):
        for k, a, b in zip("xyz", self.lo, self.hi):
            if not (math.isfinite(a) and math.isfinite(b)) or not a < b:
                raise ValueError(f"Box {self.name!r}: {k}min must be < {k}max, got {a} >= {b}" if math.isfinite(a)
                                 and math.isfinite(b) else f"Box {self.name!r}: {k} bounds must be finite")

    @classmethod
    def from_mm(cls, bounds: Sequence[float], name: str = "") -> Box:
        """From the scenario format ``[xmin, xmax, ymin, ymax, zmin, zmax]`` in mm."""
        if len(bounds) != 6:
            raise ValueError(f"box {name!r} needs [xmin, xmax, ymin, ymax, zmin, zmax], got {list(bounds)}")
        b = [v * 1e-3 for v in bounds]
        return cls((b[0], b[2], b[4]), (b[1], b[3], b[5]), name)

    @property
    def center(self) -> tuple[float, float, float]:
        return tuple((a + b) / 2 for a, b in zip(self.lo, self.hi))

    @property
    def size(self) -> tuple[float, float, float]:
        return tuple(b - a for a, b in zip(self.lo, self.hi))

    @property
    def volume(self) -> float:
        return math.prod(self.size)

    def scaled(self, factor: float, name: str | None = None) -> Box:
        """Same centre, every edge multiplied by ``factor``."""
        if not factor > 0:
            raise ValueError(f"box scale factor must be > 0, got {factor}")
        c, s = self.center, self.size
        return Box(tuple(ci - si * factor / 2 for ci, si in zip(c, s)),
                   tuple(ci + si * factor / 2 for ci, si in zip(c, s)), name if name is not None else self.name)


def _layer_counts(m: int, layers: int) -> list[int]:
    base, extra = divmod(m, layers)
    order = list(range(0, layers, 2)) + list(range(1, layers, 2))  # 0, 2, 1, 3 for 4 layers
    counts = [base] * layers
    for k in order[:extra]:
        counts[k] += 1
    return counts


def box_surface_points(box: Box, m: int, layers: int = 4, dtype=torch.float64) -> torch.Tensor:
    """``m`` points on the lateral surface of ``box`` (module docstring), m, ``(m, 3)``."""
    if m < 1 or layers < 1:
        raise ValueError(f"need m >= 1 points and layers >= 1, got m={m}, layers={layers}")
    (x0, y0, z0), (x1, y1, z1) = box.lo, box.hi
    w, d = x1 - x0, y1 - y0
    perim = 2 * (w + d)
    pts = []
    for layer, n in enumerate(_layer_counts(m, layers)):
        z = z0 + (z1 - z0) * (layer / (layers - 1) if layers > 1 else 0.5)
        if n == 0:
            continue
        spacing = perim / n
        for k in range(n):
            s = (k + (0.5 if layer % 2 else 0.0)) * spacing
            if s < w:
                pts.append((x0 + s, y0, z))
            elif s < w + d:
                pts.append((x1, y0 + s - w, z))
            elif s < 2 * w + d:
                pts.append((x1 - (s - w - d), y1, z))
            else:
                pts.append((x0, y1 - (s - 2 * w - d), z))
    return torch.tensor(pts, dtype=dtype)


def draw_wrist_angles(n: int, generator: torch.Generator | None = None, dtype=torch.float64) -> torch.Tensor:
    """Wrist angles ``(q4, q5, q6)`` of the pose policy, rad, ``(n, 3)``."""
    u = torch.rand(n, 4, generator=generator, dtype=dtype)
    q4 = -90 + 180 * u[:, 0]
    q5 = (20 + 70 * u[:, 1]) * torch.where(u[:, 2] < 0.5, -1.0, 1.0).to(dtype)
    q6 = -180 + 360 * u[:, 3]
    return torch.deg2rad(torch.stack([q4, q5, q6], -1))


def _joint_jacobian(chain: Chain, q: torch.Tensor, joints: Sequence[int]):
    """TCP position and its Jacobian w.r.t. the given joints, ``(n, 3)``, ``(n, 3, len(joints))``."""
    Rs, ps, (_, p) = _elementary_frames(chain, q, None)
    cols = []
    for j in joints:
        k = next(i for i, e in enumerate(chain.elementaries) if e.joint == j)
        e = chain.elementaries[k]
        axis = Rs[k][..., :, e.axis] * e.direction
        cols.append(torch.linalg.cross(axis, p - ps[k]) if e.is_rotation else axis)
    return p, torch.stack(cols, -1)


def solve_position_ik(chain: Chain, targets: torch.Tensor, q_init: torch.Tensor, joints: Sequence[int] = (0, 1, 2),
                      *, errors: torch.Tensor | None = None, iters: int = 50, tol: float = 1e-12, damping: float = 1e-9):
    """Damped Newton on ``joints`` so that the TCP reaches ``targets``; other joints stay at ``q_init``.

    Args:
        targets: m, ``(n, 3)``. q_init: rad, ``(n, n_joints)``.
        errors: solve on this robot instead of the nominal one, SI ``(n_params,)``.

    Returns:
        ``(q, residual)``: ``q (n, n_joints)`` and the remaining distance to the target, m, ``(n,)``.
    """
    q = q_init.clone()
    js = list(joints)
    for _ in range(iters):
        p, J = _joint_jacobian(chain, q, js)  # the nominal joint Jacobian steers well enough
        if errors is not None:
            p = _tcp(chain, q, errors)
        r = targets - p
        if float(r.norm(dim=-1).max()) < tol:
            break
        A = J.transpose(-1, -2) @ J + damping * torch.eye(len(js), dtype=q.dtype)
        dq = torch.linalg.solve(A, (J.transpose(-1, -2) @ r[..., None]))[..., 0]
        q[:, js] = q[:, js] + dq.clamp(-0.5, 0.5)
    p = _tcp(chain, q, errors)
    return q, (targets - p).norm(dim=-1)


def _arm_checks(chain: Chain, q: torch.Tensor, targets: torch.Tensor):
    """(elbow_up, facing) for the PUMA-like arm: link ends 1 (shoulder), 2 (elbow), 4 (wrist centre)."""
    Rs, ps, _ = _elementary_frames(chain, q, None)
    ends = []
    k = 0
    for link in chain.links:
        k += len(link.elementaries)
        ends.append(ps[k] if k < len(ps) else None)
    shoulder, elbow, wrist = ends[1], ends[2], ends[4]
    q1 = q[:, 0] + chain.elementaries[[e.joint for e in chain.elementaries].index(0)].nominal
    fwd = torch.stack([torch.cos(q1), torch.sin(q1), torch.zeros_like(q1)], -1)  # x1 direction: the arm's reach
    h = lambda v: (v * fwd).sum(-1)
    se = (h(elbow - shoulder), (elbow - shoulder)[:, 2])
    sw = (h(wrist - shoulder), (wrist - shoulder)[:, 2])
    elbow_up = se[0] * sw[1] - se[1] * sw[0] < 0
    facing = h(targets - shoulder) > 0
    return elbow_up, facing


@dataclass(frozen=True)
class Plan:
    """A measurement (or evaluation) plan: target points and the joint configurations reaching them.

    Attributes:
        points: target TCP positions, m, ``(n, 3)``. q: joint angles, rad, ``(n, n_joints)``.
        box: the box the points lie on. seed: the seed of the wrist draw.
    """

    points: torch.Tensor
    q: torch.Tensor
    box: Box
    seed: int

    @property
    def n(self) -> int:
        return self.points.shape[0]


_SEEDS_DEG = [(45, -90), (20, -60), (70, -120), (0, -45), (90, -150), (30, -20), (60, -180)]


def _solve_points(chain: Chain, pts: torch.Tensor, wrist: torch.Tensor):
    """Best valid configuration per point from the elbow-up seeds; NaN rows where none."""
    m = pts.shape[0]
    lim = chain.limits_tensor()
    d = 0.149  # lateral offset of the arm plane: a first guess for q1 only
    r_xy = pts[:, :2].norm(dim=-1).clamp_min(1e-9)
    q1 = torch.atan2(pts[:, 1], pts[:, 0]) - torch.acos((d / r_xy).clamp(-1, 1))
    best = torch.full((m, chain.n_joints), float("nan"), dtype=torch.float64)
    found = torch.zeros(m, dtype=torch.bool)
    for q2, q3 in _SEEDS_DEG:
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        n = len(todo)
        q0 = torch.cat([q1[todo, None], torch.deg2rad(torch.tensor([[q2, q3]], dtype=torch.float64)).expand(n, 2),
                        wrist[todo]], -1)
        q, res = solve_position_ik(chain, pts[todo], q0, iters=30)
        q[:, :3] = torch.atan2(torch.sin(q[:, :3]), torch.cos(q[:, :3]))
        for j in (1, 2):  # a 2 pi shift may bring q2, q3 inside their (wider than 2 pi) ranges
            for shift in (2 * math.pi, -2 * math.pi):
                moved = q[:, j] + shift
                outside = (q[:, j] < lim[j, 0]) | (q[:, j] > lim[j, 1])
                q[:, j] = torch.where(outside & (moved >= lim[j, 0]) & (moved <= lim[j, 1]), moved, q[:, j])
        up, facing = _arm_checks(chain, q, pts[todo])
        inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
        ok = (res < 1e-9) & up & facing & inside
        best[todo[ok]] = q[ok]
        found[todo[ok]] = True
    return best, found


def _unreached(points: torch.Tensor, missing: torch.Tensor):
    """Indices of the ``missing`` points and the first ten as ``#i (x, y, z) mm`` for an error message."""
    bad = missing.nonzero()[:, 0].tolist()
    return bad, ", ".join(f"#{i} ({', '.join(f'{v * 1e3:.1f}' for v in points[i].tolist())}) mm" for i in bad[:10])


def is_puma_like(chain: Chain) -> bool:
    """Whether the scenario's PUMA pose policy applies (the paper's 6-joint PUMA chain)."""
    return chain.n_joints == 6 and chain.name.startswith("puma560")


def plan_poses(chain: Chain, box: Box, m: int, *, seed: int = 0, layers: int = 4, max_redraws: int = 20) -> Plan:
    """Points on ``box`` (see :func:`box_surface_points`) and joint configurations reaching them.

    The paper's PUMA uses the scenario's pose policy (module docstring); any other chain the generic
    IK (:func:`plan_poses_generic`: damped least squares on all joints from seeded random starts).

    A point whose drawn wrist angles admit no valid arm configuration gets new wrist angles, up
    to ``max_redraws`` times (the point itself never moves); all draws come from one generator
    seeded with ``seed``, so the plan is reproducible.

    Raises:
        UnreachableError: listing every point (index, mm) still without a valid configuration.
    """
    pts = box_surface_points(box, m, layers)
    if not is_puma_like(chain):
        return Plan(points=pts, q=plan_poses_generic(chain, pts, seed=seed), box=box, seed=seed)
    g = torch.Generator().manual_seed(seed)
    wrist = draw_wrist_angles(m, g)
    q, found = _solve_points(chain, pts, wrist)
    for _ in range(max_redraws):
        if bool(found.all()):
            break
        miss = (~found).nonzero()[:, 0]
        wrist[miss] = draw_wrist_angles(len(miss), g)
        q_new, f_new = _solve_points(chain, pts[miss], wrist[miss])
        q[miss], found[miss] = q_new, f_new
    if not bool(found.all()):
        bad, where = _unreached(pts, ~found)
        raise UnreachableError(f"{len(bad)} of {m} points on box {box.name!r} cannot be reached elbow up, facing, "
                               f"inside the joint limits (after {max_redraws} wrist redraws): {where}"
                               f"{' ...' if len(bad) > 10 else ''}; move or shrink the box")
    return Plan(points=pts, q=q, box=box, seed=seed)


def plan_poses_generic(chain: Chain, targets: torch.Tensor, *, seed: int = 0, restarts: int = 16,
                       iters: int = 60) -> torch.Tensor:
    """Joint configurations reaching ``targets (m, 3)`` for any chain: damped least squares on all
    joints from ``restarts`` random starts inside the joint limits (batched), keeping per point the
    first start that converges to 1e-9 m inside the limits.

    Raises:
        UnreachableError: naming every point (index, mm) no start reached.
    """
    m = targets.shape[0]
    lim = chain.limits_tensor()
    g = torch.Generator().manual_seed(seed)
    q0 = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(restarts, m, chain.n_joints, generator=g, dtype=torch.float64)
    q0 = 0.5 * (lim[:, 0] + lim[:, 1]) + 0.8 * (q0 - 0.5 * (lim[:, 0] + lim[:, 1]))  # start away from the limits
    flat = q0.reshape(-1, chain.n_joints)
    tgt = targets.expand(restarts, m, 3).reshape(-1, 3)
    q, res = solve_position_ik(chain, tgt, flat, joints=range(chain.n_joints), iters=iters, damping=1e-6)
    inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
    ok = ((res < 1e-9) & inside).reshape(restarts, m)
    first = torch.where(ok.any(0), ok.to(torch.int8).argmax(0), torch.zeros(m, dtype=torch.long))
    if not bool(ok.any(0).all()):
        bad, where = _unreached(targets, ~ok.any(0))
        raise UnreachableError(f"{len(bad)} of {m} points cannot be reached inside the joint limits from {restarts} "
                               f"starts: {where}")
    return q.reshape(restarts, m, -1)[first, torch.arange(m)]


__all__.append("plan_poses_generic")
