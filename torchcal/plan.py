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
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from . import disk_cache
from .errors import UnreachableError
from . import _kernels as kernels
from .kinematics import Chain
from .util import one_thread

__all__ = ["Box", "box_surface_points", "draw_wrist_angles", "solve_position_ik", "solve_pose_policy", "Plan", "plan_poses",
           "plan_many", "clear_plan_cache", "is_puma_like"]


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, m: ``lo = (xmin, ymin, zmin)``, ``hi = (xmax, ymax, zmax)``."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))  # lists work too (and hash)
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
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
    return torch.tensor(pts, dtype=dtype, device="cpu")


def draw_wrist_angles(n: int, generator: torch.Generator | None = None, dtype=torch.float64) -> torch.Tensor:
    """Wrist angles ``(q4, q5, q6)`` of the pose policy, rad, ``(n, 3)``."""
    u = torch.rand(n, 4, generator=generator, dtype=dtype, device=generator.device if generator is not None else "cpu")
    q4 = -90 + 180 * u[:, 0]
    q5 = (20 + 70 * u[:, 1]) * torch.where(u[:, 2] < 0.5, -1.0, 1.0).to(dtype)
    q6 = -180 + 360 * u[:, 3]
    return torch.deg2rad(torch.stack([q4, q5, q6], -1))


def solve_position_ik(chain: Chain, targets: torch.Tensor, q_init: torch.Tensor, joints: Sequence[int] = (0, 1, 2),
                      *, errors: torch.Tensor | None = None, iters: int = 50, tol: float = 1e-12, damping: float = 1e-9):
    """Damped Newton on ``joints`` so that the TCP reaches ``targets``; other joints stay at ``q_init``.

    All rows are solved as one batch; the iteration stops when every row is within ``tol`` (one
    host sync per iteration) or after ``iters`` steps.

    Args:
        targets: m, ``(n, 3)``. q_init: rad, ``(n, n_joints)``.
        errors: solve on this robot instead of the nominal one, SI ``(n_params,)``.

    Returns:
        ``(q, residual)``: ``q (n, n_joints)`` and the remaining distance to the target, m, ``(n,)``.
    """
    q, _, _ = _damped_newton(chain, targets, q_init, list(joints), errors=errors, iters=iters, tol=tol, damping=damping)
    p = kernels.tcp(chain, q, errors)
    return q, (targets - p).norm(dim=-1)


def _damped_newton(chain: Chain, targets: torch.Tensor, q_init: torch.Tensor, js: list, *, errors=None, iters: int,
                   tol: float, damping: float, keep: bool = False):
    """The one damped-Newton position IK loop of planning (:func:`solve_position_ik`, :func:`_newton_history`):
    steps on the joints ``js`` from ``q_init``, the nominal joint Jacobian steering (the TCP of ``errors``'
    robot when given), until every row is within ``tol`` or after ``iters`` steps. Returns ``(q, qs, rn)``:
    with ``keep`` the iterates ``qs`` (``qs[t]`` after ``t`` steps) and the residual norm ``rn`` each
    convergence check saw (check ``t`` precedes step ``t``); else two empty lists."""
    q = q_init.clone()
    eye = damping * torch.eye(len(js), dtype=q.dtype, device=q.device)
    qs, rn = ([q.clone()] if keep else []), []
    for _ in range(iters):
        p, J = kernels.nominal_position_jacobian(chain, q, js)
        if errors is not None:
            p = kernels.tcp(chain, q, errors)
        r = targets - p
        nr = r.norm(dim=-1)
        if keep:
            rn.append(nr)
        if float(nr.max()) < tol:
            break
        Jt = J.transpose(-1, -2)
        dq = torch.linalg.solve(Jt @ J + eye, (Jt @ r[..., None]))[..., 0]
        q[:, js] = q[:, js] + dq.clamp(-0.5, 0.5)
        if keep:
            qs.append(q.clone())
    return q, qs, rn


def _arm_checks(chain: Chain, q: torch.Tensor, targets: torch.Tensor):
    """(elbow_up, facing) for the PUMA-like arm: link ends 1 (shoulder), 2 (elbow), 4 (wrist centre)."""
    k, ends = 0, []
    for link in chain.links:
        k += len(link.elementaries)
        ends.append(k)
    saved, _ = kernels.frames_before(chain, q, [ends[1], ends[2], ends[4]], end=False)
    shoulder, elbow, wrist = (saved[ends[i]][1] for i in (1, 2, 4))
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


def _newton_history(chain: Chain, targets: torch.Tensor, q_init: torch.Tensor, *, iters: int = 30,
                    tol: float = 1e-12, damping: float = 1e-9):
    """:func:`solve_position_ik` on joints 1-3 with every iterate kept.

    Returns ``(qs, rn)``: ``qs (L, n, n_joints)`` the iterates (``qs[t]`` after ``t`` steps) and
    ``rn (K, n)`` the residual norm each convergence check saw (check ``t`` precedes step ``t``).
    A row solved alone, or in any batch, stops at the first check where its whole batch is within
    ``tol`` -- so the iterate a batch of the original loop returns can be picked afterwards
    (:func:`_batch_stop`). Stops early once every row is within ``tol``.
    """
    _, qs, rn = _damped_newton(chain, targets, q_init, [0, 1, 2], iters=iters, tol=tol, damping=damping, keep=True)
    return torch.stack(qs), torch.stack(rn)


def _batch_stop(rn: torch.Tensor, tol: float = 1e-12) -> int:
    """Steps a batch with check residuals ``rn (K, rows)`` takes: the first all-converged check, else all."""
    conv = (rn < tol).all(-1)
    return int(conv.to(torch.int8).argmax()) if bool(conv.any()) else rn.shape[0]


def _wrap(chain: Chain, q: torch.Tensor) -> None:
    """Wrap ``q (n, n_joints)`` in place as the pose policy does: ``q1..q3`` into ``(-pi, pi]``, then
    ``q2``, ``q3`` shifted by 2 pi where that brings them inside their (wider than 2 pi) ranges.

    The one step whose bits depend on the batch layout: ``atan2`` takes its vectorised path on the
    body of a tensor and its scalar one on the tail (they can differ in the last bit), so callers
    wrap exactly the tensors the plain seed loop wraps (one seed's rows, or one batch's last
    iterates) and may batch everything else.
    """
    lim = chain.limits_tensor()
    q[:, :3] = torch.atan2(torch.sin(q[:, :3]), torch.cos(q[:, :3]))
    for j in (1, 2):
        for shift in (2 * math.pi, -2 * math.pi):
            moved = q[:, j] + shift
            outside = (q[:, j] < lim[j, 0]) | (q[:, j] > lim[j, 1])
            q[:, j] = torch.where(outside & (moved >= lim[j, 0]) & (moved <= lim[j, 1]), moved, q[:, j])


def _valid(chain: Chain, q: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Which rows of wrapped ``q (n, n_joints)`` are valid for the targets ``pts (n, 3)``: at the point
    (1e-9 m), elbow up, facing, inside the limits, ``(n,)`` (row by row: any batch gives the same)."""
    lim = chain.limits_tensor()
    res = (pts - kernels.tcp(chain, q, None)).norm(dim=-1)
    up, facing = _arm_checks(chain, q, pts)
    inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
    return (res < 1e-9) & up & facing & inside


def _validate(chain: Chain, q: torch.Tensor, pts: torch.Tensor):
    """Wrap ``q`` (in place, :func:`_wrap`) and say which rows are valid (:func:`_valid`)."""
    _wrap(chain, q)
    return _valid(chain, q, pts)


@dataclass
class _SeedRuns:
    """Newton runs of every elbow-up seed for a set of (point, wrist) rows: iterates ``qs (L, S, n, nj)``,
    check residuals ``rn (K, S, n)``, and the wrapped last iterate ``q_end (S, n, nj)`` with its
    validity ``ok_end (S, n)``; ``pts (n, 3)``, ``wrist (n, 3)``."""

    qs: torch.Tensor
    rn: torch.Tensor
    q_end: torch.Tensor
    ok_end: torch.Tensor
    pts: torch.Tensor
    wrist: torch.Tensor

    def take(self, cols) -> "_SeedRuns":
        return _SeedRuns(self.qs[:, :, cols], self.rn[:, :, cols], self.q_end[:, cols], self.ok_end[:, cols],
                         self.pts[cols], self.wrist[cols])


def _seed_starts(pts: torch.Tensor, wrist: torch.Tensor):
    """The ``S = len(_SEEDS_DEG)`` Newton starts of every point, seed-major: ``(S n, n_joints)`` rad,
    and their targets ``(S n, 3)`` m (``q1`` aimed at the point, ``q2, q3`` the seed, the wrist drawn)."""
    m = pts.shape[0]
    S = len(_SEEDS_DEG)
    d = 0.149  # lateral offset of the arm plane: a first guess for q1 only
    r_xy = pts[:, :2].norm(dim=-1).clamp_min(1e-9)
    q1 = torch.atan2(pts[:, 1], pts[:, 0]) - torch.acos((d / r_xy).clamp(-1, 1))
    arm = torch.deg2rad(torch.tensor(_SEEDS_DEG, dtype=torch.float64, device=pts.device))  # (S, 2)
    q0 = torch.cat([q1.expand(S, m)[..., None], arm[:, None, :].expand(S, m, 2), wrist.expand(S, m, 3)], -1)
    return q0.reshape(S * m, -1), pts.expand(S, m, 3).reshape(-1, 3)


def _seed_runs_many(chain: Chain, requests: list) -> list:
    """The Newton runs of every seed of every ``(pts (n_i, 3), wrist (n_i, 3))`` request as one batch:
    one :class:`_SeedRuns` per request, each the same to the bit as the request solved alone (a
    row's iterates do not depend on the batch; the starts and the last iterates are computed and
    wrapped per request, in the layout of a lone batch)."""
    S = len(_SEEDS_DEG)
    starts = [_seed_starts(pts, wrist) for pts, wrist in requests]
    qs, rn = _newton_history(chain, torch.cat([t for _, t in starts]), torch.cat([q0 for q0, _ in starts]))
    L, K = qs.shape[0], rn.shape[0]
    out, start = [], 0
    for (pts, wrist), (_, tgt) in zip(requests, starts):
        m, rows = pts.shape[0], slice(start, start + tgt.shape[0])
        start += tgt.shape[0]
        q_end = qs[-1, rows].clone()
        ok_end = _validate(chain, q_end, tgt)
        out.append(_SeedRuns(qs[:, rows].reshape(L, S, m, -1), rn[:, rows].reshape(K, S, m), q_end.reshape(S, m, -1),
                             ok_end.reshape(S, m), pts, wrist))
    return out


def _seed_runs(chain: Chain, pts: torch.Tensor, wrist: torch.Tensor) -> _SeedRuns:
    """All ``len(_SEEDS_DEG) x n`` Newton starts of the pose policy as one batch."""
    return _seed_runs_many(chain, [(pts, wrist)])[0]


def _seed_schedule(runs: _SeedRuns, ok: torch.Tensor) -> list:
    """The loop of :func:`_pick` with validity ``ok (S, n)`` assumed: per seed ``(rows still unsolved,
    the step their batch stops at)``, until every row is solved or the seeds run out."""
    S, m = ok.shape
    found = torch.zeros(m, dtype=torch.bool, device=ok.device)
    out = []
    for s in range(S):
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        out.append((todo, _batch_stop(runs.rn[:, s, todo])))
        found[todo[ok[s, todo]]] = True
    return out


def _validate_schedule(chain: Chain, runs: _SeedRuns, schedule: list) -> list:
    """Per seed of ``schedule`` the wrapped iterate its batch returns and its validity, ``(q (n_s, nj),
    ok (n_s,))``: the last iterates from the runs; the others each wrapped alone (:func:`_wrap`)
    and checked together in one batch (:func:`_valid` works row by row)."""
    last = runs.qs.shape[0] - 1
    out = [(runs.q_end[s, todo], runs.ok_end[s, todo]) for s, (todo, _) in enumerate(schedule)]
    early = [s for s, (_, t) in enumerate(schedule) if t != last]
    if not early:
        return out
    qs = []
    for s in early:
        todo, t = schedule[s]
        q = runs.qs[t, s, todo].clone()
        _wrap(chain, q)
        qs.append(q)
    ok = _valid(chain, torch.cat(qs), torch.cat([runs.pts[schedule[s][0]] for s in early]))
    for s, q, oks in zip(early, qs, ok.split([q.shape[0] for q in qs])):
        out[s] = (q, oks)
    return out


def _pick(chain: Chain, runs: _SeedRuns):
    """Per row the first valid seed, exactly as a loop over the seeds makes it: seed ``s`` runs as
    one Newton batch on the rows no earlier seed solved, so it stops where that batch stops.

    The rows each seed sees depend on the validity found for the earlier ones; they are scheduled
    with the validity of the last iterates (:func:`_seed_schedule`), all scheduled iterates are
    validated in one batch, and the loop then takes them wherever its rows are the scheduled ones
    (the same iterate, so the same validity), validating one seed at a time only past a seed
    where the schedule guessed wrong.
    """
    S, m = runs.ok_end.shape
    dev = runs.ok_end.device
    best = torch.full((m, chain.n_joints), float("nan"), dtype=torch.float64, device=dev)
    found = torch.zeros(m, dtype=torch.bool, device=dev)
    which = torch.full((m,), -1, dtype=torch.long, device=dev)
    last = runs.qs.shape[0] - 1
    schedule = _seed_schedule(runs, runs.ok_end)
    checked = _validate_schedule(chain, runs, schedule)
    for s in range(S):
        todo = (~found).nonzero()[:, 0]
        if len(todo) == 0:
            break
        if s < len(schedule) and torch.equal(todo, schedule[s][0]):
            q, ok = checked[s]
        else:
            t = _batch_stop(runs.rn[:, s, todo])
            if t == last:
                q, ok = runs.q_end[s, todo], runs.ok_end[s, todo]
            else:  # this batch stopped before the joint run did
                q = runs.qs[t, s, todo].clone()
                ok = _validate(chain, q, runs.pts[todo])
        best[todo[ok]] = q[ok]
        found[todo[ok]] = True
        which[todo[ok]] = s
    return best, found, which


def _solve_points_seeded(chain: Chain, pts: torch.Tensor, wrist: torch.Tensor):
    """:func:`solve_pose_policy` plus, per point, the index of the accepted seed (-1 where none)."""
    return _pick(chain, _seed_runs(chain, pts, wrist))


@one_thread()
def solve_pose_policy(chain: Chain, pts: torch.Tensor, wrist: torch.Tensor):
    """Best valid configuration per point from the elbow-up seeds; NaN rows where none.

    Per point the first seed of ``_SEEDS_DEG`` whose solution is valid (the result of a loop over
    the seeds on the points still unsolved), with all seeds of all points solved as one batch.
    """
    best, found, _ = _solve_points_seeded(chain, pts, wrist)
    return best, found


_LOOKAHEAD_ROWS = 1536  # Newton rows (seeds x candidate draws) worth solving ahead in one batch


def _lookahead_rows(pts: torch.Tensor, miss: list, pos: int, rounds: int, g: torch.Generator):
    """The (point, wrist) rows the next redraw rounds may give the missing points, to solve in one batch.

    Redraw round ``t`` gives the point of rank ``k`` among the ``n_t`` points still missing the
    wrist row ``off_t + k`` of the generator's stream (``off_t``: rows drawn before it), so a point
    missing now (rank ``k`` of ``n``) meets, within ``T`` rounds, either row ``pos + k`` (this
    round) or a row in ``[pos + n, pos + n (T - 1) + k]``. ``T`` is as large as the batch budget
    allows. The rows come from a copy of the generator; the caller checks them against the real
    draws. Returns the points ``(rows, 3)`` m, the wrists ``(rows, 3)`` rad and
    ``{(point, stream row): row}``.
    """
    n = len(miss)
    S = len(_SEEDS_DEG)
    T = 1
    while T < rounds and S * (n + n * n * T) <= _LOOKAHEAD_ROWS:
        T += 1
    gs = torch.Generator()
    gs.set_state(g.get_state())
    spec = draw_wrist_angles(n * T, gs)
    pi, rj = [], []
    for k, i in enumerate(miss):
        pi.append(i)
        rj.append(k)
        for j in range(n, n * (T - 1) + k + 1):
            pi.append(i)
            rj.append(j)
    return pts[pi], spec[rj], {(i, pos + j): c for c, (i, j) in enumerate(zip(pi, rj))}


def _policy_rounds(chain: Chain, pts: torch.Tensor, seed: int, max_redraws: int):
    """The pose policy with wrist redraws (see :func:`plan_poses`) as a coroutine.

    It yields the ``(points (n, 3) m, wrists (n, 3) rad)`` rows it needs solved and is sent their
    :class:`_SeedRuns` (from any batch: a row's Newton run does not depend on the other rows),
    so :func:`_run_policies` can solve the rows of several plans in one batch. Returns ``(q, found,
    seed_index, redraws)``: per point the configuration (NaN where none), whether one was found,
    the index of the accepted elbow-up seed and the redraw round it came from (0: the first
    draw). The wrist draws come from one generator in the order of a loop over the rounds (the
    first ``m`` rows, then one row per missing point and round, in point order); the Newton
    solves of the rounds ahead are requested speculatively (:func:`_lookahead_rows`) and every
    round picks its result as the loop would (:func:`_pick`).
    """
    m = pts.shape[0]
    g = torch.Generator().manual_seed(seed)
    wrist = draw_wrist_angles(m, g)
    q, found, which = _pick(chain, (yield pts, wrist))
    redraws = torch.zeros(m, dtype=torch.long, device=pts.device)
    runs, index = None, {}
    pos = 0  # rows of the stream drawn by the redraws so far
    for r in range(max_redraws):
        if bool(found.all()):
            break
        miss = (~found).nonzero()[:, 0]
        ml = miss.tolist()
        n = len(ml)
        keys = [(i, pos + k) for k, i in enumerate(ml)]
        if not all(key in index for key in keys):
            rows_pts, rows_wrist, index = _lookahead_rows(pts, ml, pos, max_redraws - r, g)
            runs = yield rows_pts, rows_wrist
        new = draw_wrist_angles(n, g)  # the real draw, exactly as a plain loop makes it
        sub = runs.take([index[key] for key in keys])
        if not torch.equal(sub.wrist, new):  # the copy of the stream disagrees: solve the real draw
            runs, index = None, {}
            sub = yield pts[miss], new
        q[miss], found[miss], which[miss] = _pick(chain, sub)
        redraws[miss] = r + 1
        pos += n
    return q, found, which, redraws


def _run_policies(chain: Chain, policies: list) -> list:
    """Drive :func:`_policy_rounds` coroutines in lockstep: every step solves the rows all waiting
    ones asked for as one Newton batch (:func:`_seed_runs_many`) and sends each its runs; returns
    their results in order."""
    requests = [next(c) for c in policies]
    results = [None] * len(policies)
    active = list(range(len(policies)))
    while active:
        waiting = []
        for i, runs in zip(active, _seed_runs_many(chain, [requests[i] for i in active])):
            try:
                requests[i] = policies[i].send(runs)
                waiting.append(i)
            except StopIteration as done:
                results[i] = done.value
        active = waiting
    return results


@one_thread()
def _plan_puma(chain: Chain, pts: torch.Tensor, seed: int, max_redraws: int):
    """The pose policy with wrist redraws on one set of points (:func:`_policy_rounds`): ``(q, found,
    seed_index, redraws)``."""
    return _run_policies(chain, [_policy_rounds(chain, pts, seed, max_redraws)])[0]


def _unreached(points: torch.Tensor, missing: torch.Tensor):
    """Indices of the ``missing`` points and the first ten as ``#i (x, y, z) mm`` for an error message."""
    bad = missing.nonzero()[:, 0].tolist()
    return bad, ", ".join(f"#{i} ({', '.join(f'{v * 1e3:.1f}' for v in points[i].tolist())}) mm" for i in bad[:10])


def is_puma_like(chain: Chain) -> bool:
    """Whether the scenario's PUMA pose policy applies (the paper's 6-joint PUMA chain)."""
    return chain.n_joints == 6 and chain.name.startswith("puma560")


def _raise_unreached(pts: torch.Tensor, found: torch.Tensor, box: Box, max_redraws: int) -> None:
    """UnreachableError listing (up to ten) points of ``box`` the pose policy found no configuration for."""
    if bool(found.all()):
        return
    bad, where = _unreached(pts, ~found)
    raise UnreachableError(f"{len(bad)} of {pts.shape[0]} points on box {box.name!r} cannot be reached elbow up, facing, "
                           f"inside the joint limits (after {max_redraws} wrist redraws): {where}"
                           f"{' ...' if len(bad) > 10 else ''}; move or shrink the box")


_PLAN_CACHE_SIZE = 256  # plans kept per process (each a few kB: m points and configurations)
_plan_cache: OrderedDict = OrderedDict()


def _plan_key(chain: Chain, box: Box, m: int, seed: int, layers: int, max_redraws: int) -> tuple:
    """Everything a plan depends on: the chain by value (links, limits, name; frozen, hashable), the box
    (bounds and name), the point count, the seed, the layers and the redraw budget."""
    return chain, box, int(m), int(seed), int(layers), int(max_redraws)


_PLAN_CODE = ("torchcal.plan", "torchcal.kinematics", "torchcal._kernels")  # what a plan is computed by


def _cached(key: tuple) -> Plan | None:
    """A copy of the remembered plan of ``key`` (its tensors cloned: a caller may modify them): from
    this process, else from the disk cache (:mod:`torchcal.disk_cache`, written by an earlier process
    running the same code); None if neither has it."""
    plan = _plan_cache.get(key)
    if plan is None:
        plan = _from_disk(key)
        if plan is None:
            return None
        _plan_cache[key] = plan
    _plan_cache.move_to_end(key)
    return Plan(points=plan.points.clone(), q=plan.q.clone(), box=plan.box, seed=plan.seed)


def _from_disk(key: tuple) -> Plan | None:
    chain, box, m, seed = key[:4]
    entry = disk_cache.load("plans", repr(key), _PLAN_CODE)
    if entry is None:
        return None
    points, q = entry.get("points"), entry.get("q")
    if not (isinstance(points, torch.Tensor) and isinstance(q, torch.Tensor) and points.dtype == q.dtype == torch.float64
            and points.shape == (m, 3) and q.shape == (m, chain.n_joints) and bool(torch.isfinite(q).all())):
        return None
    return Plan(points=points, q=q, box=box, seed=seed)


def _remember(key: tuple, plan: Plan) -> Plan:
    """Store a copy of ``plan`` under ``key`` (least recently used plans dropped; and on disk) and
    return ``plan``."""
    _plan_cache[key] = Plan(points=plan.points.clone(), q=plan.q.clone(), box=plan.box, seed=plan.seed)
    while len(_plan_cache) > _PLAN_CACHE_SIZE:
        _plan_cache.popitem(last=False)
    disk_cache.save("plans", repr(key), _PLAN_CODE, {"points": plan.points, "q": plan.q})
    return plan


def clear_plan_cache() -> None:
    """Forget every plan :func:`plan_poses` and :func:`plan_many` remembered in this process (the disk
    cache stays: switch it off with ``TORCHCAL_CACHE=off``, see :mod:`torchcal.disk_cache`)."""
    _plan_cache.clear()


def plan_poses(chain: Chain, box: Box, m: int, *, seed: int = 0, layers: int = 4, max_redraws: int = 20) -> Plan:
    """Points on ``box`` (see :func:`box_surface_points`) and joint configurations reaching them.

    The paper's PUMA uses the scenario's pose policy (module docstring); any other chain the generic
    IK (:func:`plan_poses_generic`: damped least squares on all joints from seeded random starts).

    A point whose drawn wrist angles admit no valid arm configuration gets new wrist angles, up
    to ``max_redraws`` times (the point itself never moves); all draws come from one generator
    seeded with ``seed``, so the plan is reproducible. Plans are remembered, keyed by all of the
    above, per process (:func:`clear_plan_cache`) and on disk for later processes running the same
    code (:mod:`torchcal.disk_cache`); a repeated call returns a copy of the same plan.

    Raises:
        UnreachableError: listing every point (index, mm) still without a valid configuration.
    """
    return plan_many(chain, [(box, m, seed)], layers=layers, max_redraws=max_redraws)[0]


def plan_many(chain: Chain, requests: Sequence[tuple[Box, int, int]], *, layers: int = 4,
              max_redraws: int = 20) -> list[Plan]:
    """:func:`plan_poses` for several ``(box, m, seed)`` at once: the same plans, to the bit.

    For the PUMA the pose-policy rounds of all plans not yet remembered run in lockstep, the
    Newton solves of every round of every plan in one batch (:func:`_run_policies`); other chains
    are planned one by one. Raises the UnreachableError of the first request (in order) with
    unreached points.
    """
    keys = [_plan_key(chain, box, m, seed, layers, max_redraws) for box, m, seed in requests]
    plans = [_cached(k) for k in keys]
    todo = [i for i, p in enumerate(plans) if p is None]
    if not is_puma_like(chain):
        for i in todo:
            box, m, seed = requests[i]
            pts = box_surface_points(box, m, layers)
            plans[i] = _remember(keys[i], Plan(points=pts, q=plan_poses_generic(chain, pts, seed=seed), box=box, seed=seed))
        return plans
    if not todo:
        return plans
    points = {i: box_surface_points(requests[i][0], requests[i][1], layers) for i in todo}
    with one_thread():
        solved = _run_policies(chain, [_policy_rounds(chain, points[i], requests[i][2], max_redraws) for i in todo])
    for i, (q, found, _, _) in zip(todo, solved):
        box, _, seed = requests[i]
        _raise_unreached(points[i], found, box, max_redraws)
        plans[i] = _remember(keys[i], Plan(points=points[i], q=q, box=box, seed=seed))
    return plans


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
    q0 = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(restarts, m, chain.n_joints, generator=g, dtype=torch.float64,
                                                          device=g.device)
    q0 = 0.5 * (lim[:, 0] + lim[:, 1]) + 0.8 * (q0 - 0.5 * (lim[:, 0] + lim[:, 1]))  # start away from the limits
    flat = q0.reshape(-1, chain.n_joints)
    tgt = targets.expand(restarts, m, 3).reshape(-1, 3)
    with one_thread():
        q, res = solve_position_ik(chain, tgt, flat, joints=range(chain.n_joints), iters=iters, damping=1e-6)
    inside = ((q >= lim[:, 0]) & (q <= lim[:, 1])).all(-1)
    ok = ((res < 1e-9) & inside).reshape(restarts, m)
    first = torch.where(ok.any(0), ok.to(torch.int8).argmax(0), torch.zeros(m, dtype=torch.long, device=ok.device))
    if not bool(ok.any(0).all()):
        bad, where = _unreached(targets, ~ok.any(0))
        raise UnreachableError(f"{len(bad)} of {m} points cannot be reached inside the joint limits from {restarts} "
                               f"starts: {where}")
    return q.reshape(restarts, m, -1)[first, torch.arange(m, device=q.device)]


__all__.append("plan_poses_generic")
