"""TIAGo Qualisys motion-capture files of the FIGAROH examples (``data/real/tiago_mocap/README.md``).

``,``-separated, one static posture a row:

* ``x1,y1,z1 ... x4,y4,z4`` (m): the four points BL, BR, TR, TL of one rigid body on the hand, in the
  Qualisys ``base_frame`` body (fixed to the robot base),
* ``torso_lift_joint`` (m, prismatic; readings below the URDF's lower limit are kept as they are),
  ``arm_1_joint ... arm_7_joint`` (rad),
* optional ``marker_std_mm``: the marker noise of the posture (one value for every marker and axis),
* any other columns (``shipped_row``, ``t_start_robot``, ``t_end_robot`` ...) are bookkeeping: kept as
  tensors in ``meta["extra"]`` when numeric, not written back.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import ShapeError
from ..measurements import Measurements
from .csv import check_kind, finish, load_table, numeric_columns, require_columns, std_columns, write_table

__all__ = ["TIAGO_JOINTS", "MARKER_NAMES", "read_mocap", "write_mocap"]

TIAGO_JOINTS = ("torso_lift_joint",) + tuple(f"arm_{i}_joint" for i in range(1, 8))
MARKER_NAMES = ("BL", "BR", "TR", "TL")
_POINT_COLS = tuple(f"{a}{k}" for k in range(1, 5) for a in "xyz")
_STD = "marker_std_mm"
_MM = 1e-3


def _extra_columns(df, path, used) -> dict[str, torch.Tensor]:
    """The numeric columns not in ``used`` as float64 tensors ``(N,)`` (non-numeric ones are skipped)."""
    extra = {}
    for c in df.columns:
        if c in used:
            continue
        try:
            extra[c] = numeric_columns(df, [c], path)[:, 0]
        except ValueError:
            continue
    return extra


def read_mocap(path: str | Path) -> Measurements:
    """Read a TIAGo Qualisys file (module docstring) into SI :class:`Measurements`.

    Returns:
        kind ``"markers"``: ``points (N, 4, 3)`` m in the order BL, BR, TR, TL; ``q (N, 8)`` for
        :data:`TIAGO_JOINTS` (m for the torso, rad for the arm); ``point_std (N, 4, 3)`` m (the posture's
        ``marker_std_mm`` on every marker and axis) when the column exists. A ``marker_std_mm`` of 0 or
        below is refused naming the row; samples repeated exactly are warned about
        (:class:`~torchcal.measurements.DataWarning`, also in ``meta["warnings"]``).
    """
    path = Path(path)
    df = load_table(path)
    require_columns(df, _POINT_COLS + TIAGO_JOINTS, path)
    points = numeric_columns(df, _POINT_COLS, path).reshape(-1, 4, 3)
    q = numeric_columns(df, TIAGO_JOINTS, path)
    point_std = None
    std = std_columns(df, [_STD], path)  # each > 0, or refused naming the row
    if std is not None:
        point_std = (std[:, 0] * _MM)[:, None, None].expand(-1, 4, 3).clone()
    used = set(_POINT_COLS) | set(TIAGO_JOINTS) | {_STD}
    meta = {"prismatic": ("torso_lift_joint",), "markers": MARKER_NAMES, "columns": list(df.columns),
            "extra": _extra_columns(df, path, used)}
    return finish(Measurements(joint_names=TIAGO_JOINTS, q=q, kind="markers", points=points, point_std=point_std,
                               source=str(path), meta=meta), path, [])


def _isotropic_std(meas: Measurements, path) -> torch.Tensor:
    """The one std per sample ``(N,)`` m of ``meas.point_std``; ValueError if it differs across markers/axes."""
    std = meas.point_std.to(torch.float64)
    first = std[:, :1, :1]
    if not torch.allclose(std, first.expand_as(std), rtol=1e-12, atol=0.0):
        raise ValueError(f"{path}: the mocap format carries one marker std per posture (marker_std_mm); "
                         "point_std differs across markers or axes")
    return first[:, 0, 0]


def write_mocap(meas: Measurements, path: str | Path) -> Path:
    """Write 4-marker measurements in the Qualisys format; returns the path.

    Needs the joints :data:`TIAGO_JOINTS` and ``points (N, 4, 3)`` (BL, BR, TR, TL). ``marker_std_mm``
    is written when ``meas.point_std`` is set (it must be isotropic per sample); ``meta["extra"]``
    bookkeeping columns are not written.
    """
    path = Path(path)
    check_kind(meas, "markers", path, "mocap")
    N = len(meas)
    if meas.points.shape != (N, 4, 3):
        raise ShapeError(f"write_mocap: points must have shape ({N}, 4, 3) (BL, BR, TR, TL), got "
                         f"{tuple(meas.points.shape)}")
    cols = list(_POINT_COLS + TIAGO_JOINTS)
    blocks = [meas.points.reshape(N, 12).to(torch.float64), meas.joints_for(TIAGO_JOINTS).to(torch.float64)]
    if meas.point_std is not None:
        if meas.point_std.shape != (N, 4, 3):
            raise ShapeError(f"write_mocap: point_std must have shape ({N}, 4, 3), got "
                             f"{tuple(meas.point_std.shape)}")
        cols.append(_STD)
        blocks.append(_isotropic_std(meas, path)[:, None] / _MM)
    return write_table(path, cols, torch.cat(blocks, dim=1))
