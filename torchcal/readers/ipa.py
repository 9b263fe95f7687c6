"""UR10 laser-tracker files of the IPA robot-accuracy data set (``data/real/ipa_ur10/README.md``).

The files are ``;``-separated with **decimal commas**, one sample a row:

* ``Timestamp`` (unusable: saved in scientific notation; row order is the measurement order),
* ``Goal x/y/z`` (m), ``Goal roll/pitch/yaw`` (rad): the commanded probe pose in the UR controller's base
  frame (extrinsic xyz angles), kept in ``meta["goal"]`` ``(N, 6)``,
* ``shoulder_pan_joint ... wrist_3_joint`` (rad),
* ``measurement_temperature`` (deg C),
* ``measurement_x/y/z`` (mm) and ``measurement_rx/ry/rz`` (deg, intrinsic XYZ:
  ``R = Rx(rx) Ry(ry) Rz(rz)``): the T-Mac probe pose in the tracker frame, each followed by its
  ``measurement_std_*``.

``Trafo_TM_F_init.txt`` next to a file holds the flange seen from the probe (mm); its inverse, with the
translation in m, is the nominal flange-to-probe transform (``tool_nominal``, about 109 mm along
flange z).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from ..errors import ShapeError
from ..measurements import Measurements
from .csv import (
    check_kind,
    finish,
    format_number,
    load_table,
    matrix_to_euler_xyz,
    numeric_columns,
    poses_from_xyz_euler,
    require_columns,
    std_columns,
    write_table,
)

__all__ = ["UR10_JOINTS", "TOOL_FILE", "read_ipa", "write_ipa", "read_tool_file", "write_tool_file"]

UR10_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint")
TOOL_FILE = "Trafo_TM_F_init.txt"
GOAL_COLUMNS = ("Goal x", "Goal y", "Goal z", "Goal roll", "Goal pitch", "Goal yaw")
_POS = ("measurement_x", "measurement_y", "measurement_z")
_ROT = ("measurement_rx", "measurement_ry", "measurement_rz")
_POS_STD = ("measurement_std_x", "measurement_std_y", "measurement_std_z")
_ROT_STD = ("measurement_std_rx", "measurement_std_ry", "measurement_std_rz")
_TEMPERATURE = "measurement_temperature"
HEADER = ("Timestamp",) + GOAL_COLUMNS + UR10_JOINTS + (_TEMPERATURE,) + tuple(
    c for pair in zip(_POS + _ROT, _POS_STD + _ROT_STD) for c in pair)
_MM = 1e-3
_DEG = torch.pi / 180.0


def read_tool_file(path: str | Path) -> torch.Tensor:
    """The nominal flange-to-probe transform ``(4, 4)`` (m) from a ``Trafo_TM_F_init.txt``.

    The file holds 16 whitespace-separated numbers: the flange seen from the probe, mm. Returns its
    inverse with the translation in m.
    """
    path = Path(path)
    try:
        values = [float(v) for v in path.read_text().split()]
    except ValueError as e:
        raise ValueError(f"{path}: expected 16 numbers (a 4x4 matrix, mm): {e}") from e
    if len(values) != 16:
        raise ValueError(f"{path}: expected 16 numbers (a 4x4 matrix, mm), found {len(values)}")
    tool = torch.linalg.inv(torch.tensor(values, dtype=torch.float64, device="cpu").reshape(4, 4))
    tool[:3, 3] *= _MM
    return tool


def write_tool_file(tool: torch.Tensor, path: str | Path) -> Path:
    """Write the flange-to-probe transform ``tool (4, 4)`` (m) in the ``Trafo_TM_F_init.txt`` convention."""
    if tool.shape != (4, 4):
        raise ShapeError(f"tool_nominal must have shape (4, 4), got {tuple(tool.shape)}")
    mm = tool.detach().to(torch.float64).clone()
    mm[:3, 3] /= _MM
    flange = torch.linalg.inv(mm)
    path = Path(path)
    path.write_text("\r\n".join(" ".join(format_number(v) for v in row) for row in flange.tolist()), newline="")
    return path


def read_ipa(path: str | Path) -> Measurements:
    """Read an IPA UR10 laser-tracker file (module docstring) into SI :class:`Measurements`.

    Returns:
        kind ``"pose"``: ``q (N, 6)`` rad (joints :data:`UR10_JOINTS`), ``poses (N, 4, 4)`` m,
        ``point_std (N, 1, 3)`` m and ``rotation_std (N, 3)`` rad (when the std columns exist),
        ``temperature (N,)`` deg C, ``tool_nominal (4, 4)`` m when ``Trafo_TM_F_init.txt`` sits next to the
        file; ``meta["goal"] (N, 6)``: commanded x, y, z (m), roll, pitch, yaw (rad).

    Noise figures (:func:`~torchcal.readers.csv.std_columns`): a std of 0 or below is refused naming
    the row and column; of a partial set of the three position (or rotation) std columns the present
    ones are kept and each missing axis takes the mean of the present ones, with a
    :class:`~torchcal.measurements.DataWarning` naming the missing columns (also for a partial set of
    Goal columns, which are then not kept). Samples repeated exactly are warned about.
    ``meta["warnings"]`` holds the messages.
    """
    path = Path(path)
    df = load_table(path, sep=";")
    require_columns(df, UR10_JOINTS + _POS + _ROT, path)
    messages: list[str] = []

    def num(cols):
        return numeric_columns(df, cols, path, decimal=",")

    def optional(cols):
        return num(cols) if all(c in df.columns for c in cols) else None

    q = num(UR10_JOINTS)
    poses = poses_from_xyz_euler(num(_POS) * _MM, num(_ROT) * _DEG)
    pos_std = std_columns(df, _POS_STD, path, ",", messages)
    rot_std = std_columns(df, _ROT_STD, path, ",", messages)
    temperature = optional((_TEMPERATURE,))
    goal = optional(GOAL_COLUMNS)
    partial_goal = [c for c in GOAL_COLUMNS if c not in df.columns]
    if goal is None and len(partial_goal) < len(GOAL_COLUMNS):
        messages.append(f"{path}: Goal column(s) {partial_goal} missing: the commanded poses are not kept")
    tool_path = path.parent / TOOL_FILE
    tool = read_tool_file(tool_path) if tool_path.is_file() else None
    meta = {"prismatic": (), "columns": list(df.columns), "tool_file": str(tool_path) if tool is not None else None}
    if goal is not None:
        meta["goal"] = goal
        meta["goal_columns"] = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
    return finish(Measurements(joint_names=UR10_JOINTS, q=q, kind="pose", poses=poses,
                               point_std=None if pos_std is None else pos_std[:, None, :] * _MM,
                               rotation_std=None if rot_std is None else rot_std * _DEG,
                               temperature=None if temperature is None else temperature[:, 0],
                               source=str(path), tool_nominal=tool, meta=meta), path, messages)


def _goal(meas: Measurements, N: int) -> torch.Tensor | None:
    """The commanded poses ``(N, 6)`` from ``meta["goal"]``; None when absent or not of this data's size."""
    goal = meas.meta.get("goal")
    if goal is None:
        return None
    goal = torch.as_tensor(goal, dtype=torch.float64, device="cpu")
    if goal.shape != (N, 6):
        warnings.warn(f"write_ipa: meta['goal'] has shape {tuple(goal.shape)}, not ({N}, 6) (a subset?); "
                      "leaving the Goal columns out", stacklevel=3)
        return None
    return goal


def write_ipa(meas: Measurements, path: str | Path) -> Path:
    """Write pose measurements in the IPA format (``;``, decimal commas, the file's column names and
    order); returns the path.

    Needs the joints :data:`UR10_JOINTS`. Timestamp is written as 0 (the files' own is unusable). What
    the data do not carry is left out, never written as 0 (the reader would take a 0 std as a noise
    figure): the Goal columns without ``meta["goal"]``, ``measurement_temperature`` without a
    temperature, the three position / rotation std columns without ``point_std`` / ``rotation_std``;
    :func:`read_ipa` reads such a file back with those fields None. When ``meas.tool_nominal`` is
    set, ``Trafo_TM_F_init.txt`` is (over)written next to the file in the file's own convention (the
    flange seen from the probe, mm).
    """
    path = Path(path)
    check_kind(meas, "pose", path, "ipa")
    N = len(meas)
    pos = meas.poses[:, :3, 3].to(torch.float64) / _MM
    rot = matrix_to_euler_xyz(meas.poses[:, :3, :3].to(torch.float64)) / _DEG
    if meas.point_std is not None and meas.point_std.shape != (N, 1, 3):
        raise ShapeError(f"write_ipa: point_std must have shape ({N}, 1, 3), got {tuple(meas.point_std.shape)}")
    pos_std = None if meas.point_std is None else meas.point_std[:, 0, :].to(torch.float64) / _MM
    rot_std = None if meas.rotation_std is None else meas.rotation_std.to(torch.float64) / _DEG
    goal = _goal(meas, N)
    cols, blocks = ["Timestamp"], [torch.zeros(N, 1, dtype=torch.float64, device="cpu")]
    if goal is not None:
        cols += list(GOAL_COLUMNS)
        blocks.append(goal)
    cols += list(UR10_JOINTS)
    blocks.append(meas.joints_for(UR10_JOINTS).to(torch.float64))
    if meas.temperature is not None:
        cols.append(_TEMPERATURE)
        blocks.append(meas.temperature.reshape(N, 1).to(torch.float64))
    for names, std_names, values, std in ((_POS, _POS_STD, pos, pos_std), (_ROT, _ROT_STD, rot, rot_std)):
        for k in range(3):
            cols.append(names[k])
            blocks.append(values[:, k:k + 1])
            if std is not None:
                cols.append(std_names[k])
                blocks.append(std[:, k:k + 1])
    write_table(path, cols, torch.cat(blocks, dim=1), sep=";", decimal=",", line_end="\r\n", integer=("Timestamp",))
    if meas.tool_nominal is not None:
        write_tool_file(meas.tool_nominal, path.parent / TOOL_FILE)
    return path
