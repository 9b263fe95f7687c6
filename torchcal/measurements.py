"""The measurement type every reader produces and every calibration step consumes.

A :class:`Measurements` is one data set: per sample the joint readings (by joint name, SI: rad for
revolute, m for prismatic joints) and what the instrument saw, in the instrument's own frame:

* ``kind="point"``: one point on the tool, ``points (N, 1, 3)`` m;
* ``kind="markers"``: ``K`` points of one rigid marker body, ``points (N, K, 3)`` m;
* ``kind="pose"``: the 6D pose of a probe, ``poses (N, 4, 4)`` (rotation and m);
* ``kind="fixed_point"``: no instrument -- the tool point sat at one of ``K`` fixed but unknown points
  (a ball in a socket, a touch probe on a reference sphere): ``point_id (N,)`` says which, ``point_labels``
  names the points, and ``distances`` lists the known distances between pairs of them
  (:mod:`torchcal.fixed_points`).

Per-sample noise is kept where the file has it (``point_std (N, K, 3)`` m, ``rotation_std (N, 3)``
rad); ``rows`` are the samples' row numbers in the source file (for messages that name a row), and
``source`` says where the data came from. Nothing downstream knows which instrument or file format
produced the numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch

from .errors import ShapeError, check_choice

__all__ = ["KINDS", "Measurements", "DataWarning", "joint_readings"]

KINDS = ("point", "markers", "pose", "fixed_point")


class DataWarning(UserWarning):
    """Something in a measurement file that is read anyway but the user should know about (a partial
    set of noise-figure columns, samples repeated exactly); the readers also keep the messages in
    ``Measurements.meta["warnings"]``, and the command line prints them."""


@dataclass(frozen=True)
class Measurements:
    """Joint readings and instrument measurements of ``N`` samples (module docstring).

    Attributes:
        joint_names: names of the joint columns of ``q``.
        q: joint readings, rad (m for prismatic joints), ``(N, n_joints)``.
        kind: ``"point" | "markers" | "pose" | "fixed_point"``.
        points: measured points in the instrument frame, m, ``(N, K, 3)`` (None for pose data).
        poses: measured probe frames in the instrument frame, ``(N, 4, 4)``, m (None otherwise).
        point_std: per-sample, per-axis standard deviation of ``points`` (or of the pose's
            position), m, ``(N, K, 3)``; None when the file does not carry it.
        rotation_std: per-sample standard deviation of the pose's rotation, rad, ``(N, 3)``.
        temperature: a measured scalar per sample (deg C), ``(N,)``, or None.
        rows: row number of each sample in the source file (1 = first data row).
        source: where the data came from (a path, or ``"simulated"``).
        tool_nominal: a nominal tip-to-tool (probe) transform the data set provides, ``(4, 4)``
            m, or None.
        point_id: for ``fixed_point`` data, the fixed point each sample's tool point sat at, ``(N,)``
            long, indices into ``point_labels``.
        point_labels: names of the fixed points (e.g. ``"front/hole_0"``: socket 0 of placement front).
        distances: known distances between fixed points, ``((i, j, d_m), ...)``: point indices and m.
        meta: anything else the reader wants to keep (column names, units found, ...).
    """

    joint_names: tuple[str, ...]
    q: torch.Tensor
    kind: str
    points: torch.Tensor | None = None
    poses: torch.Tensor | None = None
    point_std: torch.Tensor | None = None
    rotation_std: torch.Tensor | None = None
    temperature: torch.Tensor | None = None
    rows: tuple[int, ...] = ()
    source: str = ""
    tool_nominal: torch.Tensor | None = None
    point_id: torch.Tensor | None = None
    point_labels: tuple[str, ...] = ()
    distances: tuple[tuple[int, int, float], ...] = ()
    meta: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        check_choice("Measurements.kind", self.kind, KINDS)
        if self.q.ndim != 2 or self.q.shape[1] != len(self.joint_names):
            raise ShapeError(f"Measurements.q must have shape (N, {len(self.joint_names)}) for joints "
                             f"{list(self.joint_names)}, got {tuple(self.q.shape)}")
        N = self.q.shape[0]
        if self.kind == "fixed_point":
            self._check_fixed_points(N)
        elif self.kind == "pose":
            if self.poses is None or self.poses.shape != (N, 4, 4):
                raise ShapeError(f"pose Measurements need poses of shape ({N}, 4, 4), got "
                                 f"{None if self.poses is None else tuple(self.poses.shape)}")
        else:
            if self.points is None or self.points.ndim != 3 or self.points.shape[0] != N or self.points.shape[2] != 3:
                raise ShapeError(f"{self.kind} Measurements need points of shape ({N}, K, 3), got "
                                 f"{None if self.points is None else tuple(self.points.shape)}")
            if self.kind == "point" and self.points.shape[1] != 1:
                raise ShapeError(f"point Measurements hold one point per sample, got {self.points.shape[1]}; "
                                 "use kind='markers' for a marker body")
        if not self.rows:
            object.__setattr__(self, "rows", tuple(range(1, N + 1)))
        if len(self.rows) != N:
            raise ShapeError(f"Measurements.rows has {len(self.rows)} entries for {N} samples")

    def _check_fixed_points(self, N: int) -> None:
        pid = self.point_id
        if pid is None or pid.ndim != 1 or pid.shape[0] != N or pid.dtype != torch.long:
            raise ShapeError(f"fixed_point Measurements need point_id, a long tensor of shape ({N},), got "
                             f"{None if pid is None else (tuple(pid.shape), pid.dtype)}")
        K = len(self.point_labels)
        if N and (int(pid.min()) < 0 or int(pid.max()) >= K):
            raise ValueError(f"fixed_point Measurements: point_id must lie in 0..{K - 1} (one per label of "
                             f"point_labels), got {int(pid.min())}..{int(pid.max())}")
        for t in self.distances:
            if len(t) != 3 or not (0 <= t[0] < K and 0 <= t[1] < K) or t[0] == t[1] or not float(t[2]) > 0:
                raise ValueError(f"fixed_point Measurements: a distance is (i, j, d) with two different point "
                                 f"indices in 0..{K - 1} and d > 0 m, got {t}")

    @property
    def n_points(self) -> int:
        """Fixed points of ``fixed_point`` data (0 for the other kinds)."""
        return len(self.point_labels)

    def __len__(self) -> int:
        return self.q.shape[0]

    @property
    def n_markers(self) -> int:
        """Points per sample (1 for a point, K for a marker body, 1 -- the probe origin -- for poses and
        the tool point of fixed-point data)."""
        return 1 if self.points is None else self.points.shape[1]

    @property
    def positions(self) -> torch.Tensor:
        """Measured positions, m, ``(N, K, 3)``: the points, or the probe origins of pose data."""
        return self.points if self.points is not None else self.poses[:, None, :3, 3]

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Measurements:
        """The same measurements with every tensor on ``device`` and every floating-point one (readings, points,
        poses, noise figures, temperature, the nominal tool and the per-sample tensors of ``meta``) in ``dtype``
        (None: as they are; ``point_id`` stays long); e.g. ``data.to(torch.float32)`` for a float32 calibration."""
        def conv(t):
            if not isinstance(t, torch.Tensor):
                return t
            return t.to(device=device, dtype=dtype if t.is_floating_point() and dtype is not None else t.dtype)

        return replace(self, q=conv(self.q), point_id=conv(self.point_id), points=conv(self.points),
                       poses=conv(self.poses), point_std=conv(self.point_std), rotation_std=conv(self.rotation_std),
                       temperature=conv(self.temperature), tool_nominal=conv(self.tool_nominal),
                       meta={k: conv(v) for k, v in self.meta.items()})

    def check_same_kind(self, reference: Measurements, what: str, use: str) -> None:
        """ValueError unless these data hold the kind of measurement ``reference`` holds (the kind and the
        points a sample): ``what`` names these data, ``use`` says what they were to do with ``reference``."""
        if self.kind != reference.kind or self.n_markers != reference.n_markers:
            raise ValueError(f"{what}: {self.kind} data ({self.n_markers} point(s) a sample) cannot {use} "
                             f"({reference.n_markers} point(s) a sample)")

    def subset(self, index: Sequence[int] | torch.Tensor) -> Measurements:
        """The samples ``index`` (positions 0..N-1, in the given order), rows and source kept; tensors of
        ``meta`` with one row per sample (the IPA file's commanded poses, ``meta["goal"]``) are subset too."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.q.device)
        if idx.ndim != 1 or (idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= len(self))):
            raise IndexError(f"subset: indices must lie in 0..{len(self) - 1}, got {idx.tolist()[:10]}")

        def pick(t):
            return None if t is None else t[idx]

        N = len(self)
        meta = {k: v[idx] if isinstance(v, torch.Tensor) and v.ndim >= 1 and v.shape[0] == N else v
                for k, v in self.meta.items()}
        fixed = {}
        if self.kind == "fixed_point":  # keep the points some kept sample sat at, and the distances between them
            pid = self.point_id[idx]
            used = sorted(set(pid.tolist()))
            new = {k: i for i, k in enumerate(used)}
            fixed = dict(point_id=torch.tensor([new[k] for k in pid.tolist()], dtype=torch.long, device=pid.device),
                         point_labels=tuple(self.point_labels[k] for k in used),
                         distances=tuple((new[i], new[j], d) for i, j, d in self.distances if i in new and j in new))
        return replace(self, q=self.q[idx], points=pick(self.points), poses=pick(self.poses),
                       point_std=pick(self.point_std), rotation_std=pick(self.rotation_std),
                       temperature=pick(self.temperature), rows=tuple(self.rows[i] for i in idx.tolist()),
                       meta=meta, **fixed)

    def duplicates(self) -> list[tuple[int, int]]:
        """``(i, j)`` for every sample ``i`` whose joint readings and measurement equal those of an earlier
        sample ``j`` exactly (positions 0..N-1; ``j`` the first occurrence). Independent measurements are
        never bit-identical: such samples are copies."""
        meas = {"pose": self.poses, "fixed_point": self.point_id}.get(self.kind, self.points)
        meas = meas.to(self.q.dtype)
        key = torch.cat([self.q.reshape(len(self), -1), meas.reshape(len(self), -1)], 1).to(torch.float64)
        key = torch.where(key == 0, torch.zeros_like(key), key)  # -0.0 == 0.0
        first: dict[bytes, int] = {}
        out = []
        for i, row in enumerate(key.detach().cpu().contiguous().numpy()):
            b = row.tobytes()
            if b in first:
                out.append((i, first[b]))
            else:
                first[b] = i
        return out

    def joints_for(self, names: Sequence[str]) -> torch.Tensor:
        """Joint readings in the order of ``names`` (a robot's joint names), ``(N, len(names))``.

        Raises ValueError naming the joints the data lack.
        """
        missing = [n for n in names if n not in self.joint_names]
        if missing:
            raise ValueError(f"{self.source or 'measurements'}: no readings for joint(s) {missing}; the data hold "
                             f"{list(self.joint_names)}")
        return self.q[:, [self.joint_names.index(n) for n in names]]


def joint_readings(chain, data: Measurements) -> torch.Tensor:
    """The data's joint readings in the order of ``chain``'s joints (a :class:`~torchcal.kinematics.Chain`),
    ``(N, n_joints)``.

    Matched by name when the chain knows its joint names and the data hold all of them;
    otherwise by position when the counts agree; otherwise a ValueError naming both lists.
    """
    names = chain.meta.get("joints")
    if names and all(n in data.joint_names for n in names):
        return data.joints_for(names)
    if data.q.shape[1] == chain.n_joints:
        return data.q
    raise ValueError(f"{data.source or 'data'}: joints {list(data.joint_names)} do not match the robot's "
                     f"{list(names) if names else chain.n_joints} joints")
