"""torchcal's own CSV format, and the table helpers every reader shares.

One row per sample, ``,``-separated, decimal points, units in the column names:

* joints: ``<joint>_deg`` (revolute, degrees) or ``<joint>_mm`` (prismatic, mm); joint names are free
  (``q1_deg ... q6_deg``, ``arm_1_joint_deg``, ``torso_lift_joint_mm``);
* one point: ``x_mm, y_mm, z_mm``;
* a marker body of ``K`` points: ``x1_mm, y1_mm, z1_mm, x2_mm, ... zK_mm``;
* a 6D pose: ``x_mm, y_mm, z_mm, rx_deg, ry_deg, rz_deg`` (intrinsic XYZ Euler angles,
  ``R = Rx(rx) Ry(ry) Rz(rz)``, as the IPA laser-tracker files);
* fixed points (no instrument: the tool point sat at one of some fixed, unknown points -- a ball in a
  socket, a touch probe on a reference sphere): a ``point_id`` column, a text label a row naming the point
  (``socket_A``, ``front/hole_0``), and no ``x_mm``/marker/angle/std columns (a file with both is refused: it
  holds one kind of measurement). Points are numbered in the order their labels first appear. Known
  distances between the points go in a sidecar ``<stem>.distances.csv`` next to the file (``probe.csv`` ->
  ``probe.distances.csv``, :func:`distances_file`) with the columns ``point_a, point_b, distance_mm``: two
  labels of the ``point_id`` column and a distance > 0 mm, one pair a row, each pair once (anything else is
  refused naming the sidecar's row and column). A header-only sidecar, or none, means no known distance:
  the data then fix neither the points nor the robot's scale (every length can shrink together);
* optional: ``row`` (the sample's row in its source file), the noise ``x_std_mm, y_std_mm, z_std_mm``
  (``x1_std_mm ...`` for markers), ``rx_std_deg, ry_std_deg, rz_std_deg``, and ``temperature_degC``.

Other columns are ignored (their names are kept in ``meta["ignored_columns"]``). Inside, everything is
SI (m, rad). Noise figures must be > 0 (0 or below is refused naming row and column); of a partial set
of std columns the present ones are kept, each missing one takes the mean of the present ones of its
sample, and a :class:`~torchcal.measurements.DataWarning` names the missing ones; samples repeated
exactly (same joints and measurement) are warned about (messages also in ``meta["warnings"]``).
:func:`write_csv` writes every field a :class:`Measurements` carries (and the distances sidecar of fixed-point
data), so write -> read round-trips.

The helpers (:func:`load_table`, :func:`require_columns`, :func:`numeric_columns`, the Euler-angle
conversions) are shared with the instrument readers in this package.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ..errors import ShapeError
from ..measurement_setup import euler_xyz_of as matrix_to_euler_xyz  # the IPA files' intrinsic XYZ angles
from ..measurements import DataWarning, Measurements

__all__ = ["read_csv", "write_csv", "distances_file"]

_MM = 1e-3
_DEG = math.pi / 180.0
_AXES = ("x", "y", "z")
_MARKER_RE = re.compile(r"^([xyz])(\d+)(_std)?_mm$")
_POINT_COLS = [f"{a}_mm" for a in _AXES]
_ANGLE_COLS = [f"r{a}_deg" for a in _AXES]
_POINT_STD_COLS = [f"{a}_std_mm" for a in _AXES]
_ANGLE_STD_COLS = [f"r{a}_std_deg" for a in _AXES]
_TEMPERATURE_COL = "temperature_degC"
_ROW_COL = "row"
_POINT_ID_COL = "point_id"
_DISTANCE_COLS = ("point_a", "point_b", "distance_mm")
_DISTANCES_SUFFIX = ".distances.csv"


# ---------------------------------------------------------------------------------------------------
# table helpers shared by the readers
# ---------------------------------------------------------------------------------------------------

def load_table(path: str | Path, sep: str = ",", allow_empty: bool = False) -> pd.DataFrame:
    """The file's cells as stripped strings (no type guessing), header names stripped.

    Raises FileNotFoundError for a missing file and ValueError (naming the file) for an unreadable
    or empty table (a header without data rows is read as a table of no rows with ``allow_empty``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        df = pd.read_csv(path, sep=sep, dtype=str, keep_default_na=False)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path}: the file is empty; expected a header line of column names "
                         f"separated by {sep!r} and one row per sample") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the table: {e}") from e
    df.columns = [str(c).strip() for c in df.columns]
    if len(df.columns) == 1:
        other = [s for s in (",", ";", "\t") if s != sep and s in df.columns[0]]
        if other:
            raise ValueError(f"{path}: the header is one column ({df.columns[0][:60]!r}...) separated by "
                             f"{other[0]!r}; this format is separated by {sep!r}")
    if len(df) == 0 and not allow_empty:
        raise ValueError(f"{path}: the file holds a header but no data rows")
    return df.fillna("")


def _is_number(text: str) -> bool:
    """True for a number, also with a decimal comma or pandas' ``.1`` suffix of a repeated header name."""
    for t in (text, re.sub(r"\.\d+$", "", text)):
        try:
            float(t.replace(",", "."))
            return True
        except ValueError:
            continue
    return False


def require_columns(df: pd.DataFrame, columns: Sequence[str], path: str | Path) -> None:
    """Raise ValueError naming the file and the columns of ``columns`` it lacks."""
    missing = [c for c in columns if c not in df.columns]
    if missing and len(df.columns) == 1:
        seps = [s for s in (",", ";", "\t") if s in str(df.columns[0])]
        if seps:
            raise ValueError(f"{path}: the header is one column ({str(df.columns[0])[:60]!r}...) that holds "
                             f"{seps[0]!r}: a wrong separator? expected the columns {list(columns)}")
    if missing and len(df.columns) and all(_is_number(str(c)) for c in df.columns):
        raise ValueError(f"{path}: line 1 holds numbers, not column names: the header is missing; expected a "
                         f"header with the columns {list(columns)}")
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; the file has columns {list(df.columns)}")


def numeric_columns(df: pd.DataFrame, columns: Sequence[str], path: str | Path,
                    decimal: str = ".") -> torch.Tensor:
    """The columns ``columns`` as float64, ``(N, len(columns))``.

    ``decimal=","`` reads decimal commas. Raises ValueError naming the file, row (1 = first data row,
    with its line number) and column of the first cell that is not a finite number.
    """
    require_columns(df, columns, path)
    out = np.empty((len(df), len(columns)), dtype=np.float64)
    for j, col in enumerate(columns):
        text = df[col].astype(str).str.strip()
        if decimal != ".":
            text = text.str.replace(decimal, ".", regex=False)
        values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{path}, row {i + 1} (line {i + 2}), column {col!r}: {df[col].iloc[i]!r} is not "
                             f"a finite number")
        out[:, j] = values
    return torch.from_numpy(out)


def std_columns(df: pd.DataFrame, group: Sequence[str], path: str | Path, decimal: str = ".",
                messages: list | None = None) -> torch.Tensor | None:
    """The noise figures ``group`` (one axis a column, in the file's unit) as float64 ``(N, len(group))``.

    None when no column of the group is present. Every value must be a standard deviation > 0: 0 or
    below is refused naming file, row and column (it would weight the sample infinitely, or be an
    "unknown" written as 0). A partial group keeps the present columns; each missing axis takes, per
    sample, the mean of the present ones of its group (one instrument's per-axis noise figures are of
    one magnitude), and a message naming the missing columns is appended to ``messages``.
    """
    present = [c for c in group if c in df.columns]
    if not present:
        return None
    values = numeric_columns(df, present, path, decimal=decimal)
    bad = ~(values > 0)
    if bool(bad.any()):
        i, j = (int(v) for v in bad.nonzero()[0])
        raise ValueError(f"{path}, row {i + 1} (line {i + 2}), column {present[j]!r}: {df[present[j]].iloc[i]!r} is "
                         "not a standard deviation > 0; fix the value, or remove the std columns to read the file "
                         "without noise figures")
    missing = [c for c in group if c not in present]
    if not missing:
        return values
    if messages is not None:
        messages.append(f"{path}: std column(s) {missing} missing; {present} present: the file's other noise "
                        "figures are kept and each missing axis takes, per sample, the mean of the present ones")
    out = values.mean(1, keepdim=True).expand(-1, len(group)).clone()
    out[:, [group.index(c) for c in present]] = values
    return out


def _data_row(i: int) -> str:
    """Sample ``i`` (0-based) of a table with a header line: its data row and line."""
    return f"row {i + 1} (line {i + 2})"


def duplicate_message(meas: Measurements, path: str | Path, name=_data_row) -> str | None:
    """A warning naming the samples that repeat an earlier one exactly (same joint readings and
    measurement), or None. ``name(i)`` says where sample ``i`` (0-based) stands; by default the file's
    data row (1 = first, with its line number)."""
    pairs = meas.duplicates()
    if not pairs:
        return None
    shown = ", ".join(f"{name(i)} = {name(j)}" for i, j in pairs[:10])
    more = f" and {len(pairs) - 10} more" if len(pairs) > 10 else ""
    return (f"{path}: {len(pairs)} sample(s) repeat an earlier one exactly (same joint readings and measurement): "
            f"{shown}{more}; a copy counts as an independent measurement and makes the standard deviations too "
            "small (by sqrt(2) when every sample is there twice); remove the copies unless they are real repeats")


def finish(meas: Measurements, path: str | Path, messages: list, name=_data_row) -> Measurements:
    """``meas`` with the readers' checks done: the duplicate samples warned about (``name(i)``: where
    sample ``i`` stands, :func:`duplicate_message`), every message in ``messages`` issued as a
    :class:`~torchcal.measurements.DataWarning` and kept in ``meta["warnings"]``."""
    dup = duplicate_message(meas, path, name)
    messages = list(messages) + ([dup] if dup else [])
    for m in messages:
        warnings.warn(m, DataWarning, stacklevel=3)
    meas.meta["warnings"] = messages
    return meas


def integer_column(df: pd.DataFrame, column: str, path: str | Path) -> tuple[int, ...]:
    """The column ``column`` as integers; ValueError naming file, row and column otherwise."""
    values = numeric_columns(df, [column], path)[:, 0]
    frac = values != torch.round(values)
    if bool(frac.any()):
        i = int(frac.nonzero()[0])
        raise ValueError(f"{path}, row {i + 1} (line {i + 2}), column {column!r}: {df[column].iloc[i]!r} is not "
                         f"an integer")
    return tuple(int(v) for v in values.tolist())


def format_number(x: float, decimal: str = ".") -> str:
    """``x`` with the shortest digits that read back exactly (``repr``), in the given decimal mark."""
    text = repr(float(x))
    return text.replace(".", decimal) if decimal != "." else text


def write_table(path: str | Path, columns: Sequence[str], values: torch.Tensor, sep: str = ",",
                decimal: str = ".", line_end: str = "\n", integer: Sequence[str] = (),
                text: dict[str, Sequence[str]] | None = None) -> Path:
    """Write ``values`` under the header ``columns``; returns the path.

    Columns named in ``text`` (name -> one string a row, written as it is) take no column of ``values``,
    which holds the others in order, ``(N, len(columns) - len(text))``. Columns named in ``integer`` are
    written as integers, the other numbers with :func:`format_number`.
    """
    path = Path(path)
    text = dict(text or {})
    arr = values.detach().to(torch.float64).cpu().numpy()
    numeric = [c for c in columns if c not in text]
    if arr.ndim != 2 or arr.shape[1] != len(numeric) or any(len(t) != arr.shape[0] for t in text.values()):
        raise ShapeError(f"write_table: {len(numeric)} numeric column(s) {numeric} and text columns of one string "
                         f"a row; got values of shape {tuple(arr.shape)} and text of lengths "
                         f"{[len(t) for t in text.values()]}")
    fmt = {c: (lambda v: str(int(v))) if c in integer else (lambda v: format_number(v, decimal)) for c in numeric}
    at = {c: j for j, c in enumerate(numeric)}
    lines = [sep.join(columns)]
    lines += [sep.join(text[c][r] if c in text else fmt[c](row[at[c]]) for c in columns) for r, row in enumerate(arr)]
    path.write_text(line_end.join(lines) + line_end, newline="")
    return path


# ---------------------------------------------------------------------------------------------------
# rotations: intrinsic XYZ Euler angles, R = Rx(rx) Ry(ry) Rz(rz)
# ---------------------------------------------------------------------------------------------------

def euler_xyz_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of intrinsic XYZ angles ``(..., 3)`` rad: ``Rx(a) Ry(b) Rz(c)``."""
    a, b, c = angles.unbind(-1)
    ca, sa, cb, sb, cc, sc = a.cos(), a.sin(), b.cos(), b.sin(), c.cos(), c.sin()
    rows = [
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def poses_from_xyz_euler(xyz: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Homogeneous frames ``(N, 4, 4)`` from origins ``(N, 3)`` m and intrinsic XYZ angles ``(N, 3)`` rad."""
    T = torch.zeros(xyz.shape[0], 4, 4, dtype=torch.float64, device="cpu")
    T[:, :3, :3] = euler_xyz_to_matrix(angles)
    T[:, :3, 3] = xyz
    T[:, 3, 3] = 1.0
    return T


def check_kind(meas: Measurements, kind: str, path: str | Path, fmt: str) -> None:
    """Raise ValueError unless ``meas.kind == kind`` (the format ``fmt`` holds only that kind)."""
    if meas.kind != kind:
        raise ValueError(f"{path}: the {fmt} format holds {kind} measurements, got kind={meas.kind!r}")


# ---------------------------------------------------------------------------------------------------
# torchcal CSV
# ---------------------------------------------------------------------------------------------------

def _marker_columns(columns: Sequence[str], path) -> int:
    """Number of markers ``K`` of ``x1_mm ... zK_mm`` (0 when none); ValueError for an incomplete set."""
    ks = {int(m.group(2)) for c in columns if (m := _MARKER_RE.match(c)) and not m.group(3)}
    if not ks:
        return 0
    K = max(ks)
    need = [f"{a}{k}_mm" for k in range(1, K + 1) for a in _AXES]
    missing = [c for c in need if c not in columns]
    if missing:
        raise ValueError(f"{path}: marker columns x1_mm..z{K}_mm incomplete, missing {missing}")
    return K


def _measurement_layout(columns: Sequence[str], path) -> tuple[str, int, list[str]]:
    """``(kind, K, measurement and noise column names)`` the header holds."""
    if _POINT_ID_COL in columns:
        measured = [c for c in columns if c in _POINT_COLS + _ANGLE_COLS + _POINT_STD_COLS + _ANGLE_STD_COLS
                    or _MARKER_RE.match(c)]
        if measured:
            raise ValueError(f"{path}: a point_id column (fixed-point data: the tool point sat at fixed, unknown "
                             f"points) and measurement column(s) {measured}; a file holds one kind of measurement: "
                             "leave point_id out for measured points, or the measurement columns out for fixed points")
        return "fixed_point", 0, [_POINT_ID_COL]
    K = _marker_columns(columns, path)
    has_point = any(c in columns for c in _POINT_COLS)
    if K and has_point:
        raise ValueError(f"{path}: both point columns x_mm,y_mm,z_mm and marker columns x1_mm.. are present; "
                         "a file holds one kind of measurement")
    if K:
        cols = [f"{a}{k}{s}_mm" for k in range(1, K + 1) for a in _AXES for s in ("", "_std")]
        return "markers", K, cols
    if not has_point:
        raise ValueError(f"{path}: no measurement columns: expected x_mm,y_mm,z_mm (point), "
                         f"x_mm..rz_deg (pose), x1_mm,y1_mm,z1_mm,x2_mm.. (markers) or point_id (fixed points); "
                         f"the file has columns "
                         f"{list(columns)}")
    kind = "pose" if any(c in columns for c in _ANGLE_COLS) else "point"
    return kind, 1, _POINT_COLS + _ANGLE_COLS + _POINT_STD_COLS + _ANGLE_STD_COLS


def _joint_columns(columns: Sequence[str], taken: set[str], joint_names, path) -> list[tuple[str, str, bool]]:
    """``(joint name, column, prismatic)`` of the joints to read, in order."""
    if joint_names is None:
        found = []
        for c in columns:
            if c in taken:
                continue
            for suffix, prismatic in (("_deg", False), ("_mm", True)):
                if c.endswith(suffix) and len(c) > len(suffix):
                    found.append((c[: -len(suffix)], c, prismatic))
        names = [f[0] for f in found]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"{path}: joint(s) {dup} have both a _deg and a _mm column")
        if not found:
            raise ValueError(f"{path}: no joint columns (<joint>_deg or <joint>_mm); the file has columns "
                             f"{list(columns)}")
        return found
    joint_names = [joint_names] if isinstance(joint_names, str) else list(joint_names)
    out = []
    for name in joint_names:
        options = [(f"{name}_deg", False), (f"{name}_mm", True)]
        present = [o for o in options if o[0] in columns]
        if not present:
            raise ValueError(f"{path}: missing column {name + '_deg'!r} (or {name + '_mm'!r}) for joint {name!r}; "
                             f"the file has columns {list(columns)}")
        if len(present) > 1:
            raise ValueError(f"{path}: joint {name!r} has both a _deg and a _mm column")
        out.append((name, *present[0]))
    return out


def distances_file(path: str | Path) -> Path:
    """The known-distances sidecar of the fixed-point CSV ``path``: ``<stem>.distances.csv`` next to it."""
    path = Path(path)
    return path.with_name(path.stem + _DISTANCES_SUFFIX)


def _point_ids(df: pd.DataFrame, path) -> tuple[torch.Tensor, tuple[str, ...]]:
    """``(point_id (N,) long, labels)`` of the ``point_id`` column, labels in order of first appearance."""
    text = [str(v).strip() for v in df[_POINT_ID_COL]]
    for i, t in enumerate(text):
        if not t:
            raise ValueError(f"{path}, {_data_row(i)}, column {_POINT_ID_COL!r}: empty; every sample names the fixed "
                             "point its tool point sat at")
    labels = tuple(dict.fromkeys(text))
    index = {t: k for k, t in enumerate(labels)}
    return torch.tensor([index[t] for t in text], dtype=torch.long, device="cpu"), labels


def _read_distances(path, labels: Sequence[str]) -> tuple[tuple[tuple[int, int, float], ...], Path | None]:
    """The known distances ``((i, j, d_m), ...)`` of the sidecar of ``path`` and the sidecar (None: none)."""
    side = distances_file(path)
    if not side.is_file():
        return (), None
    df = load_table(side, allow_empty=True)
    require_columns(df, _DISTANCE_COLS, side)
    if len(df) == 0:
        return (), side
    d = numeric_columns(df, [_DISTANCE_COLS[2]], side)[:, 0]
    index = {t: k for k, t in enumerate(labels)}
    shown = list(labels[:10]) + (["..."] if len(labels) > 10 else [])
    out, seen = [], {}
    for i in range(len(df)):
        where = f"{side}, {_data_row(i)}"
        pair = [str(df[c].iloc[i]).strip() for c in _DISTANCE_COLS[:2]]
        for col, label in zip(_DISTANCE_COLS, pair):
            if label not in index:
                raise ValueError(f"{where}, column {col!r}: {label!r} is no fixed point of {path}: its point_id column "
                                 f"names {shown}")
        if pair[0] == pair[1]:
            raise ValueError(f"{where}: point_a and point_b are both {pair[0]!r}; a distance is between two points")
        if not float(d[i]) > 0:
            raise ValueError(f"{where}, column {_DISTANCE_COLS[2]!r}: {df[_DISTANCE_COLS[2]].iloc[i]!r} is not a "
                             "distance > 0 mm")
        key = frozenset(pair)
        if key in seen:
            raise ValueError(f"{where}: the distance between {pair[0]!r} and {pair[1]!r} is given already in row "
                             f"{seen[key] + 1}; give each pair once")
        seen[key] = i
        out.append((index[pair[0]], index[pair[1]], float(d[i]) * _MM))
    return tuple(out), side


def _check_label(label: str) -> str:
    """``label`` when it can be written as a CSV cell that reads back as itself; ValueError otherwise."""
    if not label or label != label.strip() or any(c in label for c in ',"\r\n'):
        raise ValueError(f"write_csv: the fixed point {label!r} cannot be written as a CSV cell that reads back as "
                         "itself (empty, blanks around it, or a ',', '\"' or line break in it); rename the point")
    return label


def _write_fixed_points(meas: Measurements, path: Path) -> list[str]:
    """The ``point_id`` cells of ``meas`` (one label a sample), and its distances written to the sidecar of
    ``path`` (header only when there are none; distances to points no sample sat at are left out)."""
    labels = [_check_label(t) for t in meas.point_labels]
    used = set(meas.point_id.tolist())
    pairs = [(labels[i], labels[j], d) for i, j, d in meas.distances if i in used and j in used]
    write_table(distances_file(path), _DISTANCE_COLS,
                torch.tensor([[d / _MM] for _, _, d in pairs], dtype=torch.float64, device="cpu").reshape(-1, 1),
                text={_DISTANCE_COLS[0]: [a for a, _, _ in pairs], _DISTANCE_COLS[1]: [b for _, b, _ in pairs]})
    return [labels[k] for k in meas.point_id.tolist()]


def read_csv(path: str | Path, joint_names: Sequence[str] | None = None) -> Measurements:
    """Read torchcal's own CSV (module docstring) into SI :class:`Measurements`.

    Args:
        path: the CSV file.
        joint_names: read only these joints, in this order (each needs a ``<name>_deg`` or ``<name>_mm``
            column); None reads every ``*_deg`` / ``*_mm`` column that is not a measurement column, in
            file order.

    Returns:
        Measurements of kind ``"point"`` (``points (N, 1, 3)``), ``"markers"`` (``(N, K, 3)``),
        ``"pose"`` (``poses (N, 4, 4)``), m and rad, or ``"fixed_point"`` (``point_id``, ``point_labels``
        and the ``distances`` of the sidecar in m; ``meta["distances_file"]``: the sidecar read, or None);
        ``meta["prismatic"]`` names the ``_mm`` joints.
    """
    df = load_table(path)
    cols = list(df.columns)
    kind, K, meas_cols = _measurement_layout(cols, path)
    taken = set(meas_cols) | {_TEMPERATURE_COL, _ROW_COL}
    joints = _joint_columns(cols, taken, joint_names, path)
    q = numeric_columns(df, [c for _, c, _ in joints], path)
    scale = torch.tensor([_MM if p else _DEG for _, _, p in joints], dtype=torch.float64, device="cpu")
    q = q * scale

    messages: list[str] = []

    def block(names):
        return std_columns(df, names, path, messages=messages)

    points = poses = point_std = rotation_std = None
    fixed = {}
    if kind == "fixed_point":
        point_id, labels = _point_ids(df, path)
        distances, side = _read_distances(path, labels)
        fixed = dict(point_id=point_id, point_labels=labels, distances=distances)
    elif kind == "markers":
        points = numeric_columns(df, [f"{a}{k}_mm" for k in range(1, K + 1) for a in _AXES], path)
        points = points.reshape(-1, K, 3) * _MM
        std = block([f"{a}{k}_std_mm" for k in range(1, K + 1) for a in _AXES])
        point_std = None if std is None else std.reshape(-1, K, 3) * _MM
    else:
        xyz = numeric_columns(df, _POINT_COLS, path) * _MM
        std = block(_POINT_STD_COLS)
        point_std = None if std is None else std[:, None, :] * _MM
        if kind == "pose":
            poses = poses_from_xyz_euler(xyz, numeric_columns(df, _ANGLE_COLS, path) * _DEG)
            rstd = block(_ANGLE_STD_COLS)
            rotation_std = None if rstd is None else rstd * _DEG
        else:
            points = xyz[:, None, :]
    temperature = numeric_columns(df, [_TEMPERATURE_COL], path)[:, 0] if _TEMPERATURE_COL in cols else None
    rows = integer_column(df, _ROW_COL, path) if _ROW_COL in cols else ()
    used = taken | {c for _, c, _ in joints}
    meta = {"prismatic": tuple(n for n, _, p in joints if p), "columns": cols,
            "ignored_columns": [c for c in cols if c not in used]}
    if kind == "fixed_point":
        meta["distances_file"] = None if side is None else str(side)
    return finish(Measurements(joint_names=tuple(n for n, _, _ in joints), q=q, kind=kind, points=points,
                               poses=poses, point_std=point_std, rotation_std=rotation_std, temperature=temperature,
                               rows=rows, source=str(path), meta=meta, **fixed), path, messages)


def write_csv(meas: Measurements, path: str | Path, prismatic: Sequence[str] | None = None) -> Path:
    """Write ``meas`` in torchcal's CSV format (module docstring); returns the path.

    Args:
        meas: any kind of measurements.
        path: the file to write (overwritten).
        prismatic: names of the prismatic joints (written as ``<joint>_mm``); None takes
            ``meas.meta["prismatic"]`` (set by every reader of this package), else none.

    Every field is written (rows, noise, temperature when present), so :func:`read_csv` gives the data
    back; ``tool_nominal`` and ``meta`` are not part of the format. Fixed-point data get a ``point_id``
    column (each sample's point label) and their distances go to the sidecar :func:`distances_file`
    (overwritten; header only when there are none). The reader numbers the points in the order their
    labels first appear, so labels, ids and distances come back as they are when that is the order of
    ``point_labels`` (as of the MUKCa reader and of this one), otherwise renumbered (each sample's label and
    the distances between labels the same); points no sample sat at, and distances to them, are not
    written (they carry no information). A label must read back as itself: no ``,``, ``"``
    or line break, no blanks around it.
    """
    prismatic = tuple(meas.meta.get("prismatic", ())) if prismatic is None else tuple(prismatic)
    unknown = [p for p in prismatic if p not in meas.joint_names]
    if unknown:
        raise ValueError(f"write_csv: prismatic joint(s) {unknown} are not among the joints {list(meas.joint_names)}")
    meas = meas.to(device="cpu")  # a file is written from the CPU
    N = len(meas)
    cols = [_ROW_COL]
    blocks = [torch.tensor(meas.rows, dtype=torch.float64, device="cpu")[:, None]]
    cols += [f"{n}_mm" if n in prismatic else f"{n}_deg" for n in meas.joint_names]
    scale = torch.tensor([1 / _MM if n in prismatic else 1 / _DEG for n in meas.joint_names], dtype=torch.float64,
                         device="cpu")
    blocks.append(meas.q.to(torch.float64) * scale)
    if meas.kind == "markers":
        K = meas.points.shape[1]
        cols += [f"{a}{k}_mm" for k in range(1, K + 1) for a in _AXES]
        blocks.append(meas.points.reshape(N, 3 * K) / _MM)
        if meas.point_std is not None:
            cols += [f"{a}{k}_std_mm" for k in range(1, K + 1) for a in _AXES]
            blocks.append(meas.point_std.reshape(N, 3 * K) / _MM)
    elif meas.kind != "fixed_point":  # whose point_id column and distances sidecar are written below
        cols += _POINT_COLS
        blocks.append(meas.positions[:, 0, :] / _MM)
        if meas.kind == "pose":
            cols += _ANGLE_COLS
            blocks.append(matrix_to_euler_xyz(meas.poses[:, :3, :3]) / _DEG)
        if meas.point_std is not None:
            if meas.point_std.shape != (N, 1, 3):
                raise ShapeError(f"write_csv: point_std must have shape ({N}, 1, 3), got {tuple(meas.point_std.shape)}")
            cols += _POINT_STD_COLS
            blocks.append(meas.point_std[:, 0, :] / _MM)
        if meas.kind == "pose" and meas.rotation_std is not None:
            cols += _ANGLE_STD_COLS
            blocks.append(meas.rotation_std / _DEG)
    if meas.temperature is not None:
        cols.append(_TEMPERATURE_COL)
        blocks.append(meas.temperature.reshape(N, 1))
    values = torch.cat([b.detach().to(torch.float64).reshape(N, -1) for b in blocks], dim=1)
    text = {}
    if meas.kind == "fixed_point":
        text[_POINT_ID_COL] = _write_fixed_points(meas, Path(path))
        cols.append(_POINT_ID_COL)
    return write_table(path, cols, values, integer=(_ROW_COL,), text=text)
