"""MUKCa ball-in-socket recordings (``data/real/mukca/README.md``): joint readings only, no instrument.

A ball on the flange was put, in many arm configurations, into the sockets of a tool standing somewhere
in front of the robot; each tool position is one **placement**. The folders:

* a **placement folder** holds ``hole_0.csv``, ``hole_1.csv``, ... (``hole_<k>.csv``: socket ``k``):
  ``,``-separated, no header, one configuration a row, the arm's joint positions in rad in chain order;
  every file of one read has the same number of columns;
* a **unit folder** (one robot, one session) holds placement folders; the MUKCa ``data/`` folder holds
  unit folders (:func:`unit_folders`), which are read one at a time.

Other files (the controller's nominal FK ``hole_<k>_pose.csv`` -- not a measurement --, ``comments.txt``)
are not read; their paths are kept in ``meta["ignored_files"]``.

:func:`read_mukca` gives ``kind="fixed_point"`` data: one fixed point a socket, labelled
``"<placement>/hole_<k>"``, and one known distance a placement between its ``hole_0`` and ``hole_1``
(50 mm for the MUKCa tool). :func:`placements`, :func:`select_placements` and :func:`by_placement` split
such data by placement (leave-one-placement-out); :func:`file_row` names a sample's file and row.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import torch

from ..measurements import Measurements
from .csv import finish

__all__ = ["DISTANCE", "read_mukca", "unit_folders", "placements", "select_placements", "by_placement",
           "file_row"]

DISTANCE = 0.05
"""m: the distance between the two socket centres of the MUKCa tool (``offset_distance``)."""

_HOLE_RE = re.compile(r"hole_(\d+)\.csv")
_EXPECTED = ("a MUKCa placement folder (holding hole_0.csv, hole_1.csv, ...: one row a configuration, joint "
             "positions in rad, ',' between them, no header) or a unit folder of placement folders")


def _hole_files(folder: Path) -> list[tuple[int, Path]]:
    """``(k, path)`` of the ``hole_<k>.csv`` files in ``folder``, by ``k``; ValueError when two name one socket."""
    found: dict[int, Path] = {}
    for p in sorted(folder.iterdir()):
        m = _HOLE_RE.fullmatch(p.name)
        if m is None or not p.is_file():
            continue
        k = int(m.group(1))
        if k in found:
            raise ValueError(f"{folder}: {found[k].name} and {p.name} are both socket {k}; keep one")
        found[k] = p
    return sorted(found.items())


def _subfolders(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_dir()), key=lambda p: p.name)


def _placement_folders(folder: Path) -> list[Path]:
    """The subfolders of ``folder`` that hold hole files, by name."""
    return [p for p in _subfolders(folder) if _hole_files(p)]


def _existing_folder(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder; expected {_EXPECTED}")
    if not path.is_dir():
        hint = f"; read its folder {path.parent}" if _HOLE_RE.fullmatch(path.name) else ""
        raise ValueError(f"{path}: a file, not a folder; expected {_EXPECTED}{hint}")


def unit_folders(path: str | Path) -> list[Path]:
    """The unit folders in ``path`` (the MUKCa ``data/`` folder: one folder a robot session, each holding
    placement folders), sorted by name, to read one by one with :func:`read_mukca`.

    Raises FileNotFoundError for a missing folder and ValueError when no subfolder holds placement folders.
    """
    path = Path(path)
    _existing_folder(path)
    units = [p for p in _subfolders(path) if _placement_folders(p)]
    if not units:
        what = "a placement folder itself" if _hole_files(path) else (
            "a unit folder" if _placement_folders(path) else "no MUKCa data")
        raise ValueError(f"{path}: no unit folders in it (subfolders holding placement folders of hole_<k>.csv "
                         f"files); it is {what}")
    return units


def _read_hole_file(path: Path, n: int | None, expected_from: str) -> list[tuple[int, list[float]]]:
    """``[(row, joint positions), ...]`` of one hole file (rows 1-based = line numbers; blank lines skipped).

    ``n``: the columns every row must have (None: those of the first row). ValueError naming the file,
    row and column of a ragged row or of a cell that is not a finite number.
    """
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a text file ({e}); expected {_EXPECTED}") from None
    out = []
    for r, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if n is None:
            n, expected_from = len(cells), f"row {r} of {path}"
        if len(cells) != n:
            raise ValueError(f"{path}, row {r}: {len(cells)} column(s), expected {n} (one joint position a column, "
                             f"as {expected_from})")
        values = []
        for c, cell in enumerate(cells, start=1):
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                header = " (the MUKCa files have no header line)" if r == 1 and not out else ""
                raise ValueError(f"{path}, row {r}, column {c}: {cell!r} is not a finite number (a joint position, "
                                 f"rad){header}")
            values.append(v)
        out.append((r, values))
    if not out:
        raise ValueError(f"{path}: no rows; expected one row a configuration, joint positions in rad")
    return out


def read_mukca(path: str | Path, *, distance: float | None = DISTANCE,
               joint_names: Sequence[str] | None = None) -> Measurements:
    """Read a MUKCa placement folder, or a unit folder of placement folders (module docstring).

    Args:
        path: the placement folder (``hole_0.csv``, ``hole_1.csv``, ...) or the unit folder; in a unit
            folder the placements are the subfolders that hold hole files, by name (others are skipped,
            listed in ``meta["skipped_folders"]``). A folder of unit folders is refused (read each unit:
            :func:`unit_folders`).
        distance: the known distance between the centres of socket 0 and socket 1, m (the MUKCa tool:
            0.05); None gives no distances (then nothing fixes the scale). Only a placement with exactly
            the sockets 0 and 1 gets it: for a tool of more sockets the reader does not know which pairs
            lie ``distance`` apart, and warns that the placement has none (write such data as torchcal CSV
            with a distances sidecar, :mod:`torchcal.readers.csv`).
        joint_names: names of the columns, in order; None: ``q1 .. qn`` (the files have no header).

    Returns:
        Measurements of kind ``"fixed_point"``, samples ordered by placement, socket and file row:
        ``q (N, n)`` rad; ``point_labels`` ``"<placement>/hole_<k>"`` (placement: the folder's name),
        ``point_id (N,)``, ``distances`` ``((hole_0, hole_1, distance), ...)`` one a placement; ``rows``
        ``1 .. N`` (the sample's place in this read); ``source`` the path as given. ``meta``:
        ``"placements"`` the placement names, ``"placement"`` ``(N,)`` long index into them;
        ``"files"`` the hole files read, ``"file_rows"`` ``(N, 2)`` long: (index into ``files``, row =
        line of that file) -- tensors, so :meth:`Measurements.subset` keeps them per sample, while the
        name lists stay those of the whole read; ``"unit"`` the unit folder's name (None for one
        placement), ``"distance"``, ``"prismatic"`` (none), ``"ignored_files"``, ``"skipped_folders"``,
        ``"warnings"``.

    Raises FileNotFoundError for a missing folder; ValueError naming the path for a folder that is
    neither (or both) kind(s), and naming file, row and column for a ragged row (every file of the read
    has the columns of the first) or a cell that is not a finite number.
    """
    root = Path(path)
    _existing_folder(root)
    if distance is not None and not (isinstance(distance, (int, float)) and math.isfinite(distance) and distance > 0):
        raise ValueError(f"read_mukca: distance must be a distance > 0 in m (the MUKCa tool: {DISTANCE}) or None, "
                         f"got {distance!r}")
    holes, subs = _hole_files(root), _placement_folders(root)
    if holes and subs:
        raise ValueError(f"{root}: holds both hole files ({holes[0][1].name} ...) and placement folders "
                         f"({subs[0].name} ...); expected {_EXPECTED}")
    if not holes and not subs:
        units = [p.name for p in _subfolders(root) if _placement_folders(p)]
        if units:
            raise ValueError(f"{root}: a folder of units {units}, each a folder of placement folders; read each unit "
                             "on its own (read_mukca(unit) for unit in unit_folders(path))")
        raise ValueError(f"{root}: no hole_<k>.csv files in it or in its subfolders; expected {_EXPECTED}")
    unit = None if holes else root.resolve().name
    folders = [root] if holes else subs
    n = None if joint_names is None else len(joint_names)
    expected_from = "the joint_names given"
    labels, files, q, pid, place, file_rows, distances, messages, ignored = [], [], [], [], [], [], [], [], []
    for p_index, folder in enumerate(folders):
        name = folder.resolve().name
        found = _hole_files(folder)
        first = len(labels)
        for k, file in found:
            rows = _read_hole_file(file, n, expected_from)
            if n is None:
                n, expected_from = len(rows[0][1]), f"row {rows[0][0]} of {file}"
            labels.append(f"{name}/hole_{k}")
            for r, values in rows:
                q.append(values)
                pid.append(len(labels) - 1)
                place.append(p_index)
                file_rows.append((len(files), r))
            files.append(str(file))
        ignored += [str(f) for f in sorted(folder.iterdir()) if f.is_file() and not _HOLE_RE.fullmatch(f.name)]
        sockets = [k for k, _ in found]
        if distance is not None and sockets == [0, 1]:
            distances.append((first, first + 1, float(distance)))
        elif distance is not None:
            messages.append(f"{folder}: sockets {sockets}, not exactly 0 and 1: the distance {distance} m (between "
                            "the two sockets of the MUKCa tool) is not applied, this placement has no known distance")
    skipped = [str(p) for p in _subfolders(root) if p not in folders] if unit else []
    names = tuple(joint_names) if joint_names is not None else tuple(f"q{j}" for j in range(1, n + 1))
    meta = {"prismatic": (), "unit": unit, "placements": tuple(f.resolve().name for f in folders),
            "placement": torch.tensor(place, dtype=torch.long, device="cpu"), "files": tuple(files),
            "file_rows": torch.tensor(file_rows, dtype=torch.long, device="cpu").reshape(-1, 2), "distance": distance,
            "ignored_files": tuple(ignored), "skipped_folders": tuple(skipped)}
    meas = Measurements(joint_names=names, q=torch.tensor(q, dtype=torch.float64, device="cpu"), kind="fixed_point",
                        point_id=torch.tensor(pid, dtype=torch.long, device="cpu"), point_labels=tuple(labels),
                        distances=tuple(distances), source=str(path), meta=meta)
    return finish(meas, root, messages, name=lambda i: "{}, row {}".format(*file_row(meas, i)))


def file_row(data: Measurements, i: int) -> tuple[str, int]:
    """``(file, row)`` sample ``i`` (0-based) of :func:`read_mukca` data (or of a subset) was read from."""
    f, r = (int(v) for v in data.meta["file_rows"][i])
    return data.meta["files"][f], r


def _placement_index(data: Measurements) -> tuple[tuple[str, ...], torch.Tensor]:
    """``(names, index (N,))``: the placements and each sample's. From ``meta`` of :func:`read_mukca`;
    otherwise (e.g. the data written to and read from torchcal CSV) from the labels ``"<placement>/<point>"``."""
    names, index = data.meta.get("placements"), data.meta.get("placement")
    if names is not None and isinstance(index, torch.Tensor) and index.shape == (len(data),):
        return tuple(names), index
    if data.kind != "fixed_point":
        raise ValueError(f"{data.source or 'measurements'}: {data.kind} data have no placements; expected fixed-point "
                         "data of read_mukca")
    bad = [t for t in data.point_labels if "/" not in t]
    if bad:
        raise ValueError(f"{data.source or 'measurements'}: no placement in the point label(s) {bad[:5]}; expected "
                         "read_mukca data, or labels '<placement>/<point>'")
    of_point = [t.rpartition("/")[0] for t in data.point_labels]
    names = tuple(dict.fromkeys(of_point))
    lookup = torch.tensor([names.index(p) for p in of_point], dtype=torch.long, device="cpu")
    return names, lookup[data.point_id]


def placements(data: Measurements) -> tuple[str, ...]:
    """The placements some sample of ``data`` was recorded at, in the order of the read."""
    names, index = _placement_index(data)
    present = set(index.tolist())
    return tuple(p for k, p in enumerate(names) if k in present)


def select_placements(data: Measurements, names: Sequence[str] | str, *, exclude: bool = False) -> Measurements:
    """The samples of the placements ``names`` (``exclude``: of all the others), in their order in ``data``
    (:meth:`Measurements.subset`: the points and distances of the kept samples only).

    ``select_placements(data, "high", exclude=True)`` leaves a placement out. ValueError for a name that is
    not a placement of ``data``.
    """
    names = [names] if isinstance(names, str) else list(names)
    known, index = _placement_index(data)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"{data.source or 'measurements'}: no placement(s) {unknown}; the data hold {list(known)}")
    chosen = torch.tensor([known.index(n) for n in names], dtype=torch.long, device="cpu")
    keep = torch.isin(index, chosen) != exclude
    return data.subset(keep.nonzero()[:, 0])


def by_placement(data: Measurements) -> dict[str, Measurements]:
    """``{placement: its samples}`` (:func:`select_placements`) of every placement with samples, in order."""
    return {p: select_placements(data, [p]) for p in placements(data)}
