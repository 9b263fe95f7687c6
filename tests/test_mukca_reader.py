"""The MUKCa reader on the copied files (counts from the data sheet, data/real/mukca/README.md), its errors,
the placement helpers, and fixed-point data in torchcal's own CSV (point_id column, distances sidecar)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcal.measurements import DataWarning, Measurements
from torchcal.readers import FORMATS, read_csv, read_measurements, write_csv, write_measurements
from torchcal.readers.csv import distances_file
from torchcal.readers.mukca import (
    by_placement,
    file_row,
    placements,
    read_mukca,
    select_placements,
    unit_folders,
)

MUKCA = Path(__file__).resolve().parents[1] / "data" / "real" / "mukca" / "data"

# the data sheet's table: placement -> rows of socket 0 / socket 1
SHEET = {
    "panda_2": {"back_left": (31, 31), "back_right": (30, 37), "front_center": (30, 30), "front_left": (30, 30),
                "front_right": (30, 30), "high": (31, 31), "mid-high": (31, 31), "mid_left": (31, 32),
                "mid_right": (33, 30)},
    "panda_3": {"backcenter": (33, 33), "backleft": (31, 32), "backright": (32, 34), "frontcenter": (34, 34),
                "frontleft": (32, 32), "frontright": (30, 30)},
    "kuka_14": {"front": (31, 31), "left_back": (31, 31), "raised_left": (28, 28)},
    "dinova_1": {"front": (20, 20), "left": (20, 20), "lower_left": (20, 17), "raised_back": (10, 10)},
}
ROWS = {"panda_2": 559, "panda_3": 387, "kuka_14": 180, "dinova_1": 137}
JOINTS = {"panda_2": 7, "panda_3": 7, "kuka_14": 7, "dinova_1": 6}


@pytest.fixture(scope="module")
def units():
    return {u: read_mukca(MUKCA / u) for u in SHEET}


def _row(values):
    return ",".join(f"{v:.18e}" for v in values) + "\n"


def _placement(folder: Path, holes: dict[int, list[list[float]]]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k, rows in holes.items():
        (folder / f"hole_{k}.csv").write_text("".join(_row(r) for r in rows))
    return folder


# ------------------------------------------------------------------ the copied files

@pytest.mark.parametrize("unit", list(SHEET))
def test_unit_counts_labels_distances(units, unit):
    m = units[unit]
    sheet = SHEET[unit]
    assert sum(a + b for a, b in sheet.values()) == ROWS[unit]  # the table adds up
    assert m.kind == "fixed_point" and len(m) == ROWS[unit] and m.points is None and m.poses is None
    assert m.q.dtype == torch.float64 and m.q.shape == (ROWS[unit], JOINTS[unit])
    assert m.joint_names == tuple(f"q{j}" for j in range(1, JOINTS[unit] + 1))
    names = sorted(sheet)
    assert m.point_labels == tuple(f"{p}/hole_{k}" for p in names for k in (0, 1))
    counts = torch.bincount(m.point_id, minlength=m.n_points).tolist()
    assert counts == [c for p in names for c in sheet[p]]
    assert m.distances == tuple((2 * i, 2 * i + 1, 0.05) for i in range(len(names)))
    assert m.meta["placements"] == tuple(names) and m.meta["unit"] == unit
    assert m.meta["placement"].tolist() == [i for i, p in enumerate(names) for _ in range(sum(sheet[p]))]
    assert m.rows == tuple(range(1, ROWS[unit] + 1))
    assert m.source == str(MUKCA / unit)
    assert m.meta["warnings"] == [] and m.meta["prismatic"] == ()
    assert len(m.meta["files"]) == 2 * len(names) and m.meta["file_rows"].shape == (ROWS[unit], 2)
    assert not any(f.endswith("_pose.csv") for f in m.meta["files"])
    assert all(Path(f).name in ("hole_0_pose.csv", "hole_1_pose.csv", "comments.txt")
               for f in m.meta["ignored_files"])
    assert bool(torch.isfinite(m.q).all())


def test_first_and_last_row_against_loadtxt(units):
    m = units["panda_2"]
    file = MUKCA / "panda_2" / "front_center" / "hole_0.csv"
    expected = np.loadtxt(file, delimiter=",")
    i = m.point_labels.index("front_center/hole_0")
    at = (m.point_id == i).nonzero()[:, 0]
    assert len(at) == 30 == expected.shape[0]
    torch.testing.assert_close(m.q[at[0]], torch.from_numpy(expected[0]), rtol=0, atol=0)
    torch.testing.assert_close(m.q[at], torch.from_numpy(expected), rtol=0, atol=0)
    assert file_row(m, int(at[0])) == (str(file), 1) and file_row(m, int(at[-1])) == (str(file), 30)
    # typed from the file's first line
    assert m.q[at[0], 0].item() == -2.626893308107347558e-01 and m.q[at[0], 6].item() == 6.097453934401415587e-01


def test_one_placement_folder():
    m = read_mukca(MUKCA / "dinova_1" / "lower_left")
    assert len(m) == 37 and m.q.shape == (37, 6)
    assert m.point_labels == ("lower_left/hole_0", "lower_left/hole_1") and m.distances == ((0, 1, 0.05),)
    assert m.point_id.tolist() == [0] * 20 + [1] * 17
    assert m.meta["placements"] == ("lower_left",) and m.meta["unit"] is None
    assert placements(m) == ("lower_left",)


def test_dispatch_and_read_only(tmp_path, units):
    assert "mukca" in FORMATS
    m = read_measurements(f"mukca:{MUKCA / 'kuka_14'}")
    assert len(m) == 180 and m.kind == "fixed_point"
    with pytest.raises(ValueError, match=r"mukca format is read only.*csv"):
        write_measurements(m, f"mukca:{tmp_path / 'x'}")


def test_options(tmp_path):
    names = tuple(f"panda_joint{j}" for j in range(1, 8))
    m = read_mukca(MUKCA / "panda_3" / "frontright", distance=None, joint_names=names)
    assert m.distances == () and m.joint_names == names
    m = read_mukca(MUKCA / "panda_3" / "frontright", distance=0.1)
    assert m.distances == ((0, 1, 0.1),)
    with pytest.raises(ValueError, match=r"distance must be a distance > 0"):
        read_mukca(MUKCA / "panda_3" / "frontright", distance=-0.05)
    with pytest.raises(ValueError, match=r"frontright/hole_0.csv, row 1: 7 column\(s\), expected 6"):
        read_mukca(MUKCA / "panda_3" / "frontright", joint_names=names[:6])


def test_unit_folders_and_folder_of_units():
    assert [p.name for p in unit_folders(MUKCA)] == ["dinova_1", "kuka_14", "panda_2", "panda_3"]
    with pytest.raises(ValueError, match=r"a folder of units \['dinova_1', 'kuka_14', 'panda_2', 'panda_3'\].*"
                                         r"unit_folders"):
        read_mukca(MUKCA)
    with pytest.raises(ValueError, match=r"no unit folders.*a unit folder"):
        unit_folders(MUKCA / "panda_2")


# ------------------------------------------------------------------ placements and subsets

def test_subset_keeps_placements_consistent(units):
    m = units["panda_2"]
    idx = list(range(len(m) - 1, 0, -5))  # reversed, every 5th
    sub = m.subset(idx)
    assert sub.meta["placement"].tolist() == [m.meta["placement"][i].item() for i in idx]
    assert sub.meta["placements"] == m.meta["placements"]  # the names of the whole read: placement indexes them
    assert sub.meta["file_rows"].tolist() == [m.meta["file_rows"][i].tolist() for i in idx]
    for j, i in enumerate(idx):  # label, placement and file row of each kept sample agree
        label = sub.point_labels[sub.point_id[j]]
        assert label == m.point_labels[m.point_id[i]]
        assert label.startswith(sub.meta["placements"][sub.meta["placement"][j]] + "/")
        assert file_row(sub, j) == file_row(m, i)
    assert sub.rows == tuple(i + 1 for i in idx)


def test_select_and_by_placement(units):
    m = units["panda_2"]
    parts = by_placement(m)
    assert list(parts) == sorted(SHEET["panda_2"])
    assert {p: len(d) for p, d in parts.items()} == {p: a + b for p, (a, b) in SHEET["panda_2"].items()}
    high = parts["high"]
    assert high.point_labels == ("high/hole_0", "high/hole_1") and high.distances == ((0, 1, 0.05),)
    rest = select_placements(m, "high", exclude=True)
    assert len(rest) == 559 - 62 and "high" not in placements(rest) and len(rest.distances) == 8
    assert placements(rest) == tuple(p for p in sorted(SHEET["panda_2"]) if p != "high")
    two = select_placements(m, ["mid_left", "back_right"])
    assert placements(two) == ("back_right", "mid_left") and len(two) == 67 + 63
    with pytest.raises(ValueError, match=r"no placement\(s\) \['nowhere'\]; the data hold \['back_left'"):
        select_placements(m, ["nowhere"])


# ------------------------------------------------------------------ bad inputs

def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nowhere: no such folder; expected a MUKCa placement folder"):
        read_mukca(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "hole_0_pose.csv").write_text("1,2,3\n")
    with pytest.raises(ValueError, match=r"empty: no hole_<k>.csv files in it or in its subfolders"):
        read_mukca(empty)
    f = _placement(tmp_path / "p", {0: [[0.0, 1.0]]}) / "hole_0.csv"
    with pytest.raises(ValueError, match=r"hole_0.csv: a file, not a folder.*read its folder"):
        read_mukca(f)


def test_ragged_row(tmp_path):
    unit = tmp_path / "unit"
    _placement(unit / "a", {0: [[0.1, 0.2, 0.3]] * 3, 1: [[0.1, 0.2, 0.4]] * 2})
    p = _placement(unit / "b", {0: [[0.5, 0.6, 0.7]], 1: [[0.5, 0.6, 0.7]]})
    (p / "hole_1.csv").write_text(_row([1, 2, 3]) + _row([1, 2, 3, 4]))
    with pytest.raises(ValueError, match=r"b/hole_1.csv, row 2: 4 column\(s\), expected 3 .*a/hole_0.csv"):
        read_mukca(unit)


@pytest.mark.parametrize("cell", ["abc", "nan", "", "1,5e-01x"])
def test_non_numeric_cell(tmp_path, cell):
    p = _placement(tmp_path / "front", {0: [[0.1, 0.2, 0.3]] * 3, 1: [[0.1, 0.2, 0.4]] * 3})
    lines = (p / "hole_1.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[2] = cell
    lines[1] = ",".join(cells)
    (p / "hole_1.csv").write_text("\n".join(lines) + "\n")
    if "," in cell:  # an extra column
        match = r"front/hole_1.csv, row 2: 4 column\(s\), expected 3"
    else:
        match = rf"front/hole_1.csv, row 2, column 3: '{cell}' is not a finite number"
    with pytest.raises(ValueError, match=match):
        read_mukca(p)


def test_header_line_and_empty_file(tmp_path):
    p = _placement(tmp_path / "front", {0: [[0.1, 0.2]], 1: [[0.1, 0.3]]})
    (p / "hole_0.csv").write_text("j1,j2\n" + _row([0.1, 0.2]))
    with pytest.raises(ValueError, match=r"hole_0.csv, row 1, column 1: 'j1' .*no header"):
        read_mukca(p)
    (p / "hole_0.csv").write_text("\n")
    with pytest.raises(ValueError, match=r"hole_0.csv: no rows"):
        read_mukca(p)


def test_more_sockets_and_skipped_folders(tmp_path):
    unit = tmp_path / "unit"
    _placement(unit / "a", {0: [[0.1, 0.2]], 1: [[0.1, 0.3]]})
    _placement(unit / "b", {0: [[0.2, 0.2]], 1: [[0.2, 0.3]], 2: [[0.2, 0.4]]})
    (unit / "notes").mkdir()
    with pytest.warns(DataWarning, match=r"b: sockets \[0, 1, 2\], not exactly 0 and 1"):
        m = read_mukca(unit)
    assert m.point_labels == ("a/hole_0", "a/hole_1", "b/hole_0", "b/hole_1", "b/hole_2")
    assert m.distances == ((0, 1, 0.05),)
    assert m.meta["skipped_folders"] == (str(unit / "notes"),)


def test_duplicate_rows_named_by_file_and_row(tmp_path):
    p = _placement(tmp_path / "front", {0: [[0.1, 0.2], [0.3, 0.4], [0.1, 0.2]], 1: [[0.1, 0.3]]})
    with pytest.warns(DataWarning, match=r"front/hole_0.csv, row 3 = .*front/hole_0.csv, row 1"):
        read_mukca(p)


# ------------------------------------------------------------------ fixed points in torchcal's CSV

def assert_same_fixed(a: Measurements, b: Measurements):
    assert a.kind == b.kind == "fixed_point" and a.joint_names == b.joint_names and a.rows == b.rows
    torch.testing.assert_close(a.q, b.q, rtol=1e-12, atol=1e-15)
    assert a.point_labels == b.point_labels and torch.equal(a.point_id, b.point_id)
    assert [(i, j) for i, j, _ in a.distances] == [(i, j) for i, j, _ in b.distances]
    for (_, _, x), (_, _, y) in zip(a.distances, b.distances):
        assert math.isclose(x, y, rel_tol=1e-14)


@pytest.mark.parametrize("unit", ["panda_2", "dinova_1"])
def test_csv_round_trip_of_a_unit(tmp_path, units, unit):
    m = units[unit]
    out = write_csv(m, tmp_path / "unit.csv")
    assert distances_file(out) == tmp_path / "unit.distances.csv" and distances_file(out).is_file()
    header = out.read_text().splitlines()[0].split(",")
    assert header[0] == "row" and header[-1] == "point_id" and "q1_deg" in header
    assert not any(c in header for c in ("x_mm", "y_mm", "z_mm"))
    back = read_csv(out)
    assert_same_fixed(m, back)
    assert back.meta["distances_file"] == str(tmp_path / "unit.distances.csv")
    # the placements come back from the labels
    assert {p: len(d) for p, d in by_placement(back).items()} == {p: len(d) for p, d in by_placement(m).items()}
    # samples reversed: the points come back renumbered in order of first appearance, the same otherwise
    sub = m.subset(range(len(m) - 1, -1, -3))
    back = read_csv(write_csv(sub, tmp_path / "sub.csv"))
    torch.testing.assert_close(back.q, sub.q, rtol=1e-12, atol=1e-15)
    assert back.point_labels == tuple(reversed(sub.point_labels))
    assert [back.point_labels[k] for k in back.point_id] == [sub.point_labels[k] for k in sub.point_id]
    assert ({(back.point_labels[i], back.point_labels[j]) for i, j, _ in back.distances}
            == {(sub.point_labels[i], sub.point_labels[j]) for i, j, _ in sub.distances})


def test_csv_hand_written_fixed_points(tmp_path):
    path = tmp_path / "probe.csv"
    path.write_text("row,q1_deg,q2_deg,slide_mm,point_id\n"
                    "3,90,-45,12.5,sphere_B\n"
                    "5,0,180,0, sphere_A \n"
                    "8,10,20,1,sphere_B\n")
    m = read_csv(path)  # no sidecar: no distances
    assert m.kind == "fixed_point" and m.joint_names == ("q1", "q2", "slide") and m.rows == (3, 5, 8)
    torch.testing.assert_close(m.q[0], torch.tensor([math.pi / 2, -math.pi / 4, 0.0125], dtype=torch.float64))
    assert m.point_labels == ("sphere_B", "sphere_A") and m.point_id.tolist() == [0, 1, 0]
    assert m.distances == () and m.meta["distances_file"] is None and m.meta["prismatic"] == ("slide",)
    side = tmp_path / "probe.distances.csv"
    side.write_text("point_a,point_b,distance_mm\nsphere_A,sphere_B,150.25\n")
    m = read_csv(path)
    assert len(m.distances) == 1 and m.distances[0][:2] == (1, 0)
    assert math.isclose(m.distances[0][2], 0.15025, rel_tol=1e-15)
    side.write_text("point_a,point_b,distance_mm\n")  # header only: no distances
    assert read_csv(path).distances == ()
    # written back: two files, read back the same
    m = read_csv(path)
    assert_same_fixed(m, read_csv(write_csv(m, tmp_path / "again.csv")))


@pytest.mark.parametrize("text, match", [
    ("point_a,point_b,distance_mm\nsphere_A,sphere_B,100\nsphere_A,sphere_C,50\n",
     r"probe.distances.csv, row 2 \(line 3\), column 'point_b': 'sphere_C' is no fixed point of .*probe.csv"),
    ("point_a,point_b,distance_mm\nsphere_A,sphere_A,100\n", r"row 1 \(line 2\): point_a and point_b are both"),
    ("point_a,point_b,distance_mm\nsphere_A,sphere_B,0\n", r"row 1 \(line 2\), column 'distance_mm': '0' is not a "
                                                          r"distance > 0"),
    ("point_a,point_b,distance_mm\nsphere_A,sphere_B,x\n", r"row 1 \(line 2\), column 'distance_mm': 'x'"),
    ("point_a,point_b,distance_mm\nsphere_A,sphere_B,1\nsphere_B,sphere_A,1\n", r"row 2 \(line 3\): .*given "
                                                                               r"already in row 1"),
    ("a,b,distance_mm\nsphere_A,sphere_B,1\n", r"probe.distances.csv: missing column\(s\) \['point_a', 'point_b'\]"),
])
def test_bad_sidecar(tmp_path, text, match):
    path = tmp_path / "probe.csv"
    path.write_text("q1_deg,point_id\n0,sphere_A\n1,sphere_B\n")
    (tmp_path / "probe.distances.csv").write_text(text)
    with pytest.raises(ValueError, match=match):
        read_csv(path)


def test_csv_fixed_point_refusals(tmp_path):
    mixed = tmp_path / "mixed.csv"
    mixed.write_text("q1_deg,point_id,x_mm,y_mm,z_mm\n0,a,1,2,3\n")
    with pytest.raises(ValueError, match=r"mixed.csv: a point_id column .*\['x_mm', 'y_mm', 'z_mm'\].*one kind"):
        read_csv(mixed)
    blank = tmp_path / "blank.csv"
    blank.write_text("q1_deg,point_id\n0,a\n1,\n")
    with pytest.raises(ValueError, match=r"blank.csv, row 2 \(line 3\), column 'point_id': empty"):
        read_csv(blank)
    m = Measurements(joint_names=("q1",), q=torch.zeros(2, 1, dtype=torch.float64), kind="fixed_point",
                     point_id=torch.tensor([0, 1]), point_labels=("a,b", "c"))
    with pytest.raises(ValueError, match=r"write_csv: the fixed point 'a,b' cannot be written"):
        write_csv(m, tmp_path / "bad.csv")
