"""What the instrument sees, and the two frames that tie it to the robot.

A :class:`MeasurementSetup` says

* the **kind** of measurement: one point on the tool (``"point"``), ``K`` points of one rigid marker
  body (``"markers"``), the 6D pose of a probe (``"pose"``), or no instrument at all: the tool point
  sat at fixed unknown points (``"fixed_point"``, :mod:`torchcal.fixed_points`; no instrument frame);
* the **instrument frame**: ``instrument`` is the nominal pose of the robot's base frame in the
  instrument frame, ``T_ib (4, 4)`` m, so that a point ``x`` of the base frame is measured at
  ``T_ib x``. None means the instrument reports in the base frame (the simulated case);
* the **tool**: the measured point(s) in the chain's tip frame, ``(K, 3)`` m, or the probe frame
  ``(4, 4)`` for pose data. None means the chain's own end point is what is measured (a chain built
  with its tool link, like the paper's PUMA of eqs. 20-26).

Both frames carry identifiable error parameters like any link (``instrument.x .y .z .rx .ry .rz``,
``tool.x .y .z [.rx .ry .rz]``, ``marker<k>.x .y .z``): translations along the nominal frame's
axes, then small rotations about its own axes after the nominal rotation -- no gimbal lock, and
a large nominal rotation (a tracker 3.5 m away, turned far from the base) is a fixed part of the
link, found by a closed-form registration, while the solver refines small increments.

:meth:`MeasurementSetup.wrap` turns ``chain`` into the chain the instrument sees:
``instrument link -> chain -> tool link``. For a marker body the tool link holds one placeholder
point (``marker.x .y .z``) whose value the model sets per marker.

Pose residuals: position in m and the small rotation between predicted and measured frames in rad,
multiplied by ``rotation_weight`` (m per rad) so both are lengths: with the default 0.1 m, 1 mrad
of orientation error counts as 0.1 mm (about the ratio of a laser tracker's position to angle
noise, 0.01 mm to 0.005 deg). Pass ``rotation_weight=0`` to fit positions only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from .errors import ShapeError, check_choice
from .kinematics import Chain, Elementary, Link
from .measurements import KINDS

__all__ = ["KINDS", "MeasurementSetup", "MARKER_PLACEHOLDER", "rpy_of", "euler_xyz_of"]

MARKER_PLACEHOLDER = ("marker.x", "marker.y", "marker.z")


def rpy_of(R: torch.Tensor) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` rad with ``R = Rz(yaw) Ry(pitch) Rx(roll)``; ``R (3, 3)``."""
    R = R.tolist()
    cp = math.hypot(R[0][0], R[1][0])
    pitch = math.atan2(-R[2][0], cp)
    if cp > 1e-12:
        return math.atan2(R[2][1], R[2][2]), pitch, math.atan2(R[1][0], R[0][0])
    return 0.0, pitch, math.atan2(-R[0][1], R[1][1])


def euler_xyz_of(R: torch.Tensor) -> torch.Tensor:
    """Intrinsic XYZ angles ``(..., 3)`` rad of rotations ``(..., 3, 3)``, ``R = Rx(a) Ry(b) Rz(c)`` (the order
    of a frame link's small rotations, and of the IPA files' angles); a, c in (-pi, pi], b in [-pi/2, pi/2]."""
    b = torch.atan2(R[..., 0, 2], torch.hypot(R[..., 0, 0], R[..., 0, 1]))
    a = torch.atan2(-R[..., 1, 2], R[..., 2, 2])
    c = torch.atan2(-R[..., 0, 1], R[..., 0, 0])
    return torch.stack([a, b, c], -1)


def _check_rigid(name: str, T: torch.Tensor, tol: float = 1e-6) -> None:
    """A rigid frame: finite, rotation orthonormal with det +1 (to ``tol``), last row ``0 0 0 1``."""
    T = T.detach().to(torch.float64)
    if not bool(torch.isfinite(T).all()):
        raise ValueError(f"{name} holds NaN/Inf")
    R = T[:3, :3]
    err = float((R.T @ R - torch.eye(3, dtype=torch.float64, device=T.device)).abs().max())
    if err > tol or float(torch.linalg.det(R)) < 0:
        raise ValueError(f"{name} is not a rigid frame: its rotation part is not orthonormal with det +1 "
                         f"(|R^T R - I| = {err:.2g}, det {float(torch.linalg.det(R)):.4g})")
    if not torch.allclose(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=T.device), rtol=0,
                          atol=tol):
        raise ValueError(f"{name} must have the last row 0 0 0 1, got {T[3].tolist()}")


def _frame_link(name: str, T: torch.Tensor, errors: bool, rotations: bool = True) -> Link:
    """``Tx Ty Tz`` (nominal translation, errors ``name.x .y .z``), the nominal rotation as
    ``Rz Ry Rx``, then small rotations ``name.rx .ry .rz`` about the frame's own axes."""
    E = Elementary
    T = T.detach().to(torch.float64)
    p = T[:3, 3].tolist()
    err = (lambda s: f"{name}.{s}") if errors else (lambda s: None)
    els = [E("tx", p[0], error=err("x")), E("ty", p[1], error=err("y")), E("tz", p[2], error=err("z"))]
    if rotations:
        roll, pitch, yaw = rpy_of(T[:3, :3])
        els += [E(k, v) for k, v in (("rz", yaw), ("ry", pitch), ("rx", roll)) if v != 0.0]
        els += [E("rx", 0.0, error=err("rx")), E("ry", 0.0, error=err("ry")), E("rz", 0.0, error=err("rz"))]
    return Link(name, tuple(e for e in els if e.error is not None or e.nominal != 0.0 or e.joint is not None) or
                (E("tx", 0.0),))


@dataclass(frozen=True)
class MeasurementSetup:
    """The measurement setup (module docstring).

    Attributes:
        kind: ``"point" | "markers" | "pose" | "fixed_point"``.
        instrument: nominal base-in-instrument frame ``T_ib (4, 4)``, m; None: base frame.
        tool: nominal measured point(s) in the tip frame ``(K, 3)`` m (point, markers) or probe
            frame ``(4, 4)`` (pose); None: the chain's end point (point and pose kinds).
        identify_instrument, identify_tool: whether those frames carry error parameters.
        rotation_weight: m per rad for pose residuals (module docstring).
    """

    kind: str = "point"
    instrument: torch.Tensor | None = None
    tool: torch.Tensor | None = None
    identify_instrument: bool = True
    identify_tool: bool = True
    rotation_weight: float = 0.1

    def __post_init__(self):
        check_choice("MeasurementSetup.kind", self.kind, KINDS)
        if self.instrument is not None and tuple(self.instrument.shape) != (4, 4):
            raise ShapeError(f"MeasurementSetup.instrument must be a (4, 4) frame, got {tuple(self.instrument.shape)}")
        if self.instrument is not None:
            _check_rigid("MeasurementSetup.instrument", self.instrument)
        if self.kind == "fixed_point" and self.instrument is not None:
            raise ValueError("MeasurementSetup: fixed-point data have no instrument (instrument must be None); the "
                             "points are unknown and carry the base frame's gauge")
        if self.kind == "pose" and self.tool is not None and tuple(self.tool.shape) == (4, 4):
            _check_rigid("MeasurementSetup.tool", self.tool)
        if self.tool is not None and not bool(torch.isfinite(self.tool).all()):
            raise ValueError("MeasurementSetup.tool holds NaN/Inf")
        if self.tool is not None:
            want = (4, 4) if self.kind == "pose" else None
            shape = tuple(self.tool.shape)
            if want is not None and shape != want:
                raise ShapeError(f"MeasurementSetup.tool for pose data must be a (4, 4) frame, got {shape}")
            if want is None and (len(shape) != 2 or shape[1] != 3 or (self.kind in ("point", "fixed_point") and shape[0] != 1)):
                raise ShapeError(f"MeasurementSetup.tool for {self.kind} data must be (K, 3) points in the tip "
                                 f"frame (K = 1 for a point), got {shape}")
        if self.kind == "markers" and self.tool is None:
            raise ValueError("MeasurementSetup: a marker body needs tool=(K, 3) nominal marker points in the tip frame")
        if not (self.rotation_weight >= 0 and math.isfinite(self.rotation_weight)):
            raise ValueError(f"MeasurementSetup.rotation_weight must be >= 0 (m per rad), got {self.rotation_weight}")

    @property
    def n_markers(self) -> int:
        """Measured points per sample: K for a marker body, else 1."""
        return self.tool.shape[0] if self.kind == "markers" else 1

    @property
    def rows_per_sample(self) -> int:
        """Residual rows per sample: 3 K (points) or 6 (pose)."""
        return 6 if self.kind == "pose" else 3 * self.n_markers

    def marker_names(self) -> tuple[str, ...]:
        if self.kind != "markers" or not self.identify_tool:
            return ()
        return tuple(f"marker{k + 1}.{a}" for k in range(self.n_markers) for a in "xyz")

    def wrap(self, chain: Chain) -> Chain:
        """``instrument -> chain -> tool`` as one chain (module docstring)."""
        links = list(chain.links)
        if self.instrument is not None:
            links.insert(0, _frame_link("instrument", self.instrument, self.identify_instrument))
        if self.kind == "markers":
            E = Elementary
            links.append(Link("marker", tuple(E(k, 0.0, error=n) for k, n in zip(("tx", "ty", "tz"), MARKER_PLACEHOLDER))))
        elif self.tool is not None:
            if self.kind == "pose":
                T = self.tool
            else:
                T = torch.eye(4, dtype=torch.float64, device=self.tool.device)
                T[:3, 3] = self.tool[0].to(torch.float64)
            links.append(_frame_link("tool", T, self.identify_tool, rotations=self.kind == "pose"))
        if len(links) == len(chain.links):
            return chain
        return Chain(tuple(links), chain.joint_limits, name=chain.name, meta=chain.meta)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> MeasurementSetup:
        """The same setup with its frames (``instrument``, ``tool``) in ``dtype`` on ``device`` (None: as they are)."""
        def conv(t):
            return None if t is None else t.to(device=device, dtype=dtype or t.dtype)

        return replace(self, instrument=conv(self.instrument), tool=conv(self.tool))

    def marker_nominal(self, dtype=torch.float64) -> torch.Tensor:
        """Nominal marker points in the tip frame, m, ``(K, 3)``."""
        return self.tool.to(dtype)
