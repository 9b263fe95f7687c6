"""Readers of the real data sets against rows checked by hand in the files, and write -> read round-trips.

Expected numbers are typed from the file text (decimal commas in the IPA files) and converted to SI here.
"""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcal.measurements import Measurements
from torchcal.readers import (
    FORMATS,
    read_csv,
    read_ipa,
    read_measurements,
    read_mocap,
    write_csv,
    write_ipa,
    write_mocap,
)

DATA = Path(__file__).resolve().parents[1] / "data" / "real"
SERIES_B = DATA / "ipa_ur10" / "Series_B" / "measurements_joint_configurations.csv"
SERIES_C = DATA / "ipa_ur10" / "Series_C" / "measurements_random_poses.csv"
TIAGO_TRAIN = DATA / "tiago_mocap" / "qualisys_2021-11-30_static_postures.csv"
TIAGO_VALID = DATA / "tiago_mocap" / "qualisys_2021-11-26_static_postures.csv"
UR10 = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
        "wrist_3_joint")
TIAGO = ("torso_lift_joint",) + tuple(f"arm_{i}_joint" for i in range(1, 8))


def t64(x):
    return torch.tensor(x, dtype=torch.float64)


def close(actual, expected, rtol=1e-12, atol=1e-15):
    torch.testing.assert_close(actual, t64(expected) if not isinstance(expected, torch.Tensor) else expected,
                               rtol=rtol, atol=atol)


def rot_xyz_deg(angles):
    """Intrinsic XYZ, R = Rx Ry Rz, built independently of torchcal."""
    return t64(Rotation.from_euler("XYZ", angles, degrees=True).as_matrix())


@pytest.fixture(scope="module")
def series_b():
    return read_ipa(SERIES_B)


@pytest.fixture(scope="module")
def series_c():
    return read_ipa(SERIES_C)


@pytest.fixture(scope="module")
def tiago_train():
    return read_mocap(TIAGO_TRAIN)


@pytest.fixture(scope="module")
def tiago_valid():
    return read_mocap(TIAGO_VALID)


# ------------------------------------------------------------------ counts and dispatch

@pytest.mark.parametrize("spec, n, kind", [
    (f"ipa:{SERIES_B}", 1495, "pose"),
    (f"ipa:{SERIES_C}", 2773, "pose"),
    (f"mocap:{TIAGO_TRAIN}", 37, "markers"),
    (f"mocap:{TIAGO_VALID}", 62, "markers"),
])
def test_counts_and_dispatch(spec, n, kind):
    m = read_measurements(spec)
    assert isinstance(m, Measurements)
    assert len(m) == n and m.kind == kind
    assert m.rows == tuple(range(1, n + 1))
    assert m.q.dtype == torch.float64
    assert m.source == spec.split(":", 1)[1]


def test_formats_and_bad_spec():
    assert set(FORMATS) == {"csv", "ipa", "mocap", "mukca"}
    with pytest.raises(ValueError, match=r"'xls'.*csv.*ipa.*mocap"):
        read_measurements(f"xls:{SERIES_C}")
    with pytest.raises(ValueError, match="FORMAT:PATH"):
        read_measurements(str(SERIES_C.name))


# ------------------------------------------------------------------ IPA, hand-checked rows

def check_ipa_row(m, i, q, xyz_mm, angles_deg):
    close(m.q[i], q)
    close(m.poses[i, :3, 3], [v * 1e-3 for v in xyz_mm])
    close(m.poses[i, :3, :3], rot_xyz_deg(angles_deg), rtol=0, atol=1e-13)
    close(m.poses[i, 3], [0.0, 0.0, 0.0, 1.0])


def test_ipa_series_c_rows(series_c):
    m = series_c
    assert m.joint_names == UR10 and m.kind == "pose" and m.points is None
    # row 1: 2,02011E+13;-0,000181978;-0,365141;1,4273;1,57005;1,56969;-0,000186977;-3,14159;-1,5708;0;-1,5708;0;0;
    #        21,68000031;383,97123;0,041565;-3240,7562;0,022023;201,72621;0,0055848;-90,179563;0,0024569;
    #        -20,112975;0,0065397;-90,157388;0,008348
    check_ipa_row(m, 0, [-3.14159, -1.5708, 0.0, -1.5708, 0.0, 0.0], [383.97123, -3240.7562, 201.72621],
                  [-90.179563, -20.112975, -90.157388])
    close(m.point_std[0], [[0.041565e-3, 0.022023e-3, 0.0055848e-3]])
    close(m.rotation_std[0], [math.radians(v) for v in (0.0024569, 0.0065397, 0.008348)])
    close(m.temperature[0], 21.68000031)
    close(m.meta["goal"][0], [-0.000181978, -0.365141, 1.4273, 1.57005, 1.56969, -0.000186977])
    # row 1000 (line 1001)
    check_ipa_row(m, 999, [-4.36365, -3.01317, 1.49784, -1.8658, 1.5268, 0.0915381],
                  [132.68124, -2856.8188, -381.63039], [-107.44887, -36.163546, -96.021743])
    close(m.temperature[999], 22.11750031)
    close(m.point_std[999], [[0.0024321e-3, 0.0027878e-3, 0.0032222e-3]])
    # last row 2773
    check_ipa_row(m, 2772, [-4.53168, -3.00905, 1.49701, -1.61063, 1.57496, -0.0068329],
                  [263.06373, -2831.6744, -327.93786], [-88.998312, -30.644696, -90.023213])
    close(m.rotation_std[2772], [math.radians(v) for v in (0.002608, 0.0019607, 0.010458)])
    close(m.meta["goal"][2772], [-0.0216848, -0.788696, 0.89897, 2.82986, 1.59081, 1.44463])
    assert m.meta["goal"].shape == (2773, 6)
    assert m.point_std.shape == (2773, 1, 3) and m.rotation_std.shape == (2773, 3)


def test_ipa_series_b_rows(series_b):
    m = series_b
    check_ipa_row(m, 0, [-3.14159, -1.5708, 0.0, -1.5708, 0.0, 0.0], [383.76294, -3240.8734, 201.93157],
                  [-90.179302, -20.118749, -90.169308])
    close(m.meta["goal"][0], [0.000121973, -0.365141, 1.4273, 1.56998, 1.57013, -2.78e-05])
    # row 700 (line 701)
    check_ipa_row(m, 699, [-2.8282, -0.27788, -1.39407, -1.98817, -0.358228, 0.48982],
                  [715.3987, -2976.042, -227.44458], [-79.515498, -19.73289, -86.671938])
    close(m.meta["goal"][699], [-0.4, -0.5, 1.0, 3.14159, 1.74533, 1.5708])
    close(m.temperature[699], 22.24250031)
    # last row 1495
    check_ipa_row(m, 1494, [-2.35085, -1.06009, 0.228137, -2.30974, -0.966111, -0.000885312],
                  [609.42389, -2695.7813, -23.878262], [-90.078324, -9.9970223, -90.210511])
    assert 21.6 <= float(m.temperature.min()) and float(m.temperature.max()) <= 22.25


def test_ipa_tool_nominal(series_b, series_c):
    # Trafo_TM_F_init.txt typed from the file: the flange seen from the T-Mac TCP, mm
    file_mm = t64([[-0.00079633, 0.99999968, -0.0, -0.0],
                   [-0.99999937, -0.00079633, -0.00079633, 0.08679961],
                   [-0.00079633, -0.00000063, 0.99999968, -108.99996544],
                   [0.0, 0.0, 0.0, 1.0]])
    expected = torch.linalg.inv(file_mm)
    expected[:3, 3] *= 1e-3
    for m in (series_b, series_c):
        close(m.tool_nominal, expected)
        close(m.tool_nominal[:3, 3], [0.0, 0.0, 0.109], rtol=0, atol=2e-7)   # ~109 mm along flange z
        assert abs(float(torch.linalg.det(m.tool_nominal[:3, :3])) - 1) < 1e-6


def test_ipa_without_tool_file(tmp_path):
    dst = tmp_path / "poses.csv"
    dst.write_bytes(SERIES_C.read_bytes())
    m = read_ipa(dst)
    assert m.tool_nominal is None and len(m) == 2773


def test_ipa_rotation_convention_against_goal(series_c):
    """Relative rotations between consecutive samples are frame-free: measured (intrinsic XYZ, deg) and
    commanded (extrinsic xyz, rad) must agree; the other conventions disagree by degrees."""
    df = pd.read_csv(SERIES_C, sep=";", decimal=",")
    goal = Rotation.from_euler("xyz", df[["Goal roll", "Goal pitch", "Goal yaw"]].to_numpy())
    a = (goal[:-1].inv() * goal[1:]).magnitude()
    meas = Rotation.from_matrix(series_c.poses[:, :3, :3].numpy())
    b = (meas[:-1].inv() * meas[1:]).magnitude()
    assert np.degrees(np.abs(a - b)).mean() < 0.1
    wrong = Rotation.from_euler("xyz", df[["measurement_rx", "measurement_ry", "measurement_rz"]].to_numpy(),
                                degrees=True)
    c = (wrong[:-1].inv() * wrong[1:]).magnitude()
    assert np.degrees(np.abs(a - c)).mean() > 1.0


# ------------------------------------------------------------------ mocap, hand-checked rows

def test_mocap_training_rows(tiago_train):
    m = tiago_train
    assert m.joint_names == TIAGO and m.kind == "markers" and m.points.shape == (37, 4, 3)
    # row 1
    close(m.points[0], [[0.3802958920597143, 0.48077710851371874, 0.33592731453656705],
                        [0.2270950212535034, 0.44798168393896204, 0.3137126630822371],
                        [0.22715548638645738, 0.5437896881306183, 0.33162612908010963],
                        [0.3288659908238804, 0.572184717568516, 0.350647035712057]])
    close(m.q[0], [0.2370829857405383, 1.2206228533457346, -0.44332389343913847, -0.6671801473027091,
                   2.0368743122367112, -0.472366718513357, 0.6192191455660789, -0.5070107559808421])
    close(m.point_std[0], torch.full((4, 3), 0.28303506218348284e-3, dtype=torch.float64))
    # row 19 (line 20)
    close(m.points[18, 3], [0.7302790627230575, 0.012733084345515872, 0.00313650449252385])
    close(m.q[18, :2], [0.24712643678160728, 0.8244166823595462])
    # row 35: torso below the URDF's lower limit 0.02 m, kept as read
    close(m.q[34, 0], 0.014923560822178427)
    # last row 37
    close(m.points[36, 1], [0.8729709641221681, 0.09998232787600894, 0.2772558822264534])
    close(m.q[36, 7], 0.06949226617513694)
    close(m.point_std[36, 2], [0.5243748121486321e-3] * 3)
    assert m.meta["extra"]["shipped_row"][36].item() == -1.0
    assert m.meta["prismatic"] == ("torso_lift_joint",)


def test_mocap_validation_rows(tiago_valid):
    m = tiago_valid
    assert "shipped_row" not in m.meta["extra"] and "t_start_robot" in m.meta["extra"]
    close(m.points[0, 0], [0.7524115924540428, 0.23626637064512895, 0.7645798159636333])
    close(m.q[0, 0], 0.29591836734693666)
    # row 30 (line 31)
    close(m.points[29, 2], [0.5531164539264747, 0.5990937552789282, 0.38882568713764465])
    close(m.q[29], [0.1807816589146568, 1.2589335428232629, 0.08972998382436981, -1.0519249460030138,
                    1.6899526063005574, -0.48401832610910966, 0.7178126324595097, -0.4987770053684065])
    # last row 62
    close(m.points[61, 3], [0.9734385785650285, 0.5179931917623102, 0.41212502056646466])
    close(m.point_std[61], torch.full((4, 3), 0.06685474532535869e-3, dtype=torch.float64))


def test_mocap_without_std(tmp_path):
    df = pd.read_csv(TIAGO_TRAIN).drop(columns=["marker_std_mm", "shipped_row"])
    path = tmp_path / "nostd.csv"
    df.to_csv(path, index=False)
    m = read_mocap(path)
    assert m.point_std is None and len(m) == 37


# ------------------------------------------------------------------ round trips

def assert_same(a: Measurements, b: Measurements, rtol=1e-9, atol=1e-12):
    assert a.kind == b.kind and a.joint_names == b.joint_names and a.rows == b.rows
    for name in ("q", "points", "poses", "point_std", "rotation_std", "temperature", "tool_nominal"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            torch.testing.assert_close(x, y, rtol=rtol, atol=atol, msg=lambda m, n=name: f"{n}: {m}")


def test_ipa_round_trip(tmp_path, series_c):
    out = write_ipa(series_c, tmp_path / "c.csv")
    back = read_ipa(out)
    assert_same(series_c, back)
    torch.testing.assert_close(back.meta["goal"], series_c.meta["goal"], rtol=1e-12, atol=0)
    original_header = SERIES_C.read_text().splitlines()[0]
    text = out.read_text()
    assert text.splitlines()[0] == original_header
    assert ";" in text and "." not in text.splitlines()[1]        # decimal commas
    assert (tmp_path / "Trafo_TM_F_init.txt").is_file()
    df = pd.read_csv(out, sep=";", decimal=",")                 # a plain pandas read agrees
    np.testing.assert_allclose(df["measurement_x"].to_numpy(), series_c.poses[:, 0, 3].numpy() * 1e3, rtol=1e-12)


def test_ipa_round_trip_without_extras(tmp_path, series_b):
    sub = series_b.subset([0, 5, 700, 1494])
    plain = Measurements(joint_names=sub.joint_names, q=sub.q, kind="pose", poses=sub.poses)
    back = read_ipa(write_ipa(plain, tmp_path / "plain.csv"))
    torch.testing.assert_close(back.poses, plain.poses, rtol=1e-9, atol=1e-12)
    assert back.tool_nominal is None
    assert back.point_std is None and back.rotation_std is None  # unknown stds are left out, not written as 0


@pytest.mark.parametrize("path", [TIAGO_TRAIN, TIAGO_VALID])
def test_mocap_round_trip(tmp_path, path):
    m = read_mocap(path)
    assert_same(m, read_mocap(write_mocap(m, tmp_path / "m.csv")))


@pytest.mark.parametrize("source", ["ipa", "mocap", "point"])
def test_csv_round_trip(tmp_path, source, series_c, tiago_train):
    if source == "ipa":
        m = series_c.subset(range(0, 2773, 7))
    elif source == "mocap":
        m = tiago_train
    else:
        sub = tiago_train.subset([3, 1, 4, 1, 5])
        m = Measurements(joint_names=sub.joint_names, q=sub.q, kind="point", points=sub.points[:, :1],
                         point_std=sub.point_std[:, :1], rows=sub.rows, meta=sub.meta)
    path = write_csv(m, tmp_path / "own.csv")
    if source == "point":  # the subset repeats sample 1: the reader says so
        with pytest.warns(UserWarning, match=r"row 4 \(line 5\) = row 2 \(line 3\)"):
            back = read_csv(path)
    else:
        back = read_csv(path)
    m_no_tool = Measurements(**{**{f: getattr(m, f) for f in m.__dataclass_fields__}, "tool_nominal": None})
    assert_same(m_no_tool, back)
    if source == "mocap":
        header = path.read_text().splitlines()[0].split(",")
        assert "torso_lift_joint_mm" in header and "arm_1_joint_deg" in header and "x4_mm" in header
        assert back.meta["prismatic"] == ("torso_lift_joint",)


def test_csv_hand_written(tmp_path):
    path = tmp_path / "q.csv"
    path.write_text("row,q1_deg,q2_deg,slide_mm,x_mm,y_mm,z_mm,note\n"
                    "4,90,-45,12.5,100,200,300,a\n"
                    "9,0,180,0,-1.5,0,2.25,b\n")
    m = read_csv(path)
    assert m.kind == "point" and m.joint_names == ("q1", "q2", "slide") and m.rows == (4, 9)
    close(m.q, [[math.pi / 2, -math.pi / 4, 0.0125], [0.0, math.pi, 0.0]])
    close(m.points, [[[0.1, 0.2, 0.3]], [[-0.0015, 0.0, 0.00225]]])
    assert m.meta["ignored_columns"] == ["note"]
    sub = read_csv(path, joint_names=["slide", "q1"])
    assert sub.joint_names == ("slide", "q1")
    close(sub.q[:, 0], [0.0125, 0.0])
    with pytest.raises(ValueError, match=r"q.csv.*'q7_deg'"):
        read_csv(path, joint_names=["q1", "q7"])


def test_csv_pose_and_markers_layout(tmp_path):
    pose = tmp_path / "pose.csv"
    pose.write_text("arm_1_joint_deg,x_mm,y_mm,z_mm,rx_deg,ry_deg,rz_deg\n10,1,2,3,30,-20,100\n")
    m = read_csv(pose)
    assert m.kind == "pose"
    close(m.poses[0, :3, :3], rot_xyz_deg([30, -20, 100]), rtol=0, atol=1e-14)
    close(m.poses[0, :3, 3], [0.001, 0.002, 0.003])
    markers = tmp_path / "markers.csv"
    markers.write_text("j_deg,x1_mm,y1_mm,z1_mm,x2_mm,y2_mm,z2_mm\n0,1,2,3,4,5,6\n")
    m = read_csv(markers)
    assert m.kind == "markers" and m.points.shape == (1, 2, 3)
    close(m.points[0, 1], [0.004, 0.005, 0.006])
    broken = tmp_path / "broken.csv"
    broken.write_text("j_deg,x1_mm,y1_mm,z1_mm,x2_mm,z2_mm\n0,1,2,3,4,6\n")
    with pytest.raises(ValueError, match=r"broken.csv.*'y2_mm'"):
        read_csv(broken)


# ------------------------------------------------------------------ errors

def _edit_line(src: Path, dst: Path, line: int, column: str, value: str, sep: str):
    lines = src.read_text().splitlines()
    header = lines[0].split(sep)
    cells = lines[line].split(sep)
    cells[header.index(column)] = value
    lines[line] = sep.join(cells)
    dst.write_text("\n".join(lines) + "\n")


def _drop_column(src: Path, dst: Path, column: str, sep: str):
    rows = [line.split(sep) for line in src.read_text().splitlines()]
    j = rows[0].index(column)
    dst.write_text("\n".join(sep.join(r[:j] + r[j + 1:]) for r in rows) + "\n")


@pytest.mark.parametrize("reader, src, sep, column", [
    (read_ipa, SERIES_C, ";", "measurement_ry"),
    (read_ipa, SERIES_B, ";", "elbow_joint"),
    (read_mocap, TIAGO_TRAIN, ",", "y3"),
    (read_mocap, TIAGO_VALID, ",", "torso_lift_joint"),
])
def test_missing_column(tmp_path, reader, src, sep, column):
    dst = tmp_path / f"missing_{column}.csv"
    _drop_column(src, dst, column, sep)
    with pytest.raises(ValueError, match=rf"missing_{column}\.csv.*missing column.*'{column}'"):
        reader(dst)


@pytest.mark.parametrize("reader, src, sep, column", [
    (read_ipa, SERIES_C, ";", "measurement_y"),
    (read_ipa, SERIES_B, ";", "wrist_2_joint"),
    (read_mocap, TIAGO_TRAIN, ",", "arm_4_joint"),
    (read_mocap, TIAGO_VALID, ",", "z2"),
])
def test_non_numeric_cell(tmp_path, reader, src, sep, column):
    dst = tmp_path / "bad_cell.csv"
    _edit_line(src, dst, 3, column, "n/a", sep)
    with pytest.raises(ValueError, match=rf"bad_cell\.csv, row 3 \(line 4\), column '{column}': 'n/a'"):
        reader(dst)


def test_non_numeric_csv_cell_and_empty_cell(tmp_path):
    path = tmp_path / "own.csv"
    path.write_text("q1_deg,x_mm,y_mm,z_mm\n1,2,3,4\n5,,7,8\n")
    with pytest.raises(ValueError, match=r"own\.csv, row 2 \(line 3\), column 'x_mm'"):
        read_csv(path)


def test_missing_file_and_wrong_kind(tmp_path, tiago_train):
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        read_ipa(tmp_path / "nowhere.csv")
    with pytest.raises(ValueError, match="ipa format holds pose"):
        write_ipa(tiago_train, tmp_path / "x.csv")
    with pytest.raises(ValueError, match="no measurement columns"):
        (tmp_path / "q_only.csv").write_text("q1_deg,q2_deg\n1,2\n")
        read_csv(tmp_path / "q_only.csv")


# ------------------------------------------------------------------ noise figures, duplicates, malformed headers
# (issue 20, item 6: silent cases in the readers)

def _ipa_lines(n=40):
    return SERIES_C.read_text().splitlines()[: n + 1]


def _write_ipa_lines(path: Path, lines):
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    return path


def _set_ipa_cells(lines, column, fn):
    header = lines[0].split(";")
    j = header.index(column)
    out = [lines[0]]
    for i, line in enumerate(lines[1:]):
        cells = line.split(";")
        cells[j] = fn(i, cells[j])
        out.append(";".join(cells))
    return out


def _ipa_float(cell):
    return float(cell.replace(",", "."))


def test_ipa_partial_std_columns_keep_the_rest_and_warn(tmp_path):
    """One position std column missing: the other two and the three rotation stds are kept (the missing
    axis takes the mean of the present ones of its sample), with a warning naming the missing column."""
    lines = _ipa_lines()
    header = lines[0].split(";")
    j = header.index("measurement_std_x")
    path = _write_ipa_lines(tmp_path / "no_std_x.csv", [";".join(c for k, c in enumerate(line.split(";")) if k != j)
                                                        for line in lines])
    with pytest.warns(UserWarning, match=r"no_std_x\.csv: std column\(s\) \['measurement_std_x'\] missing") as rec:
        m = read_ipa(path)
    msg = str(rec[0].message)
    assert "measurement_std_y" in msg and "measurement_std_z" in msg and "mean" in msg
    assert m.meta["warnings"] == [msg]
    # expected values typed from the file's row 1: std_y 0,022023, std_z 0,0055848 (mm); rotation stds
    close(m.point_std[0], [[(0.022023 + 0.0055848) / 2 * 1e-3, 0.022023e-3, 0.0055848e-3]])
    close(m.rotation_std[0], [math.radians(v) for v in (0.0024569, 0.0065397, 0.008348)])
    # a whole group missing is not a partial set: no warning, that group None
    lines = _ipa_lines()
    keep = [k for k, c in enumerate(lines[0].split(";")) if c not in ("measurement_std_rx", "measurement_std_ry",
                                                                     "measurement_std_rz")]
    path = _write_ipa_lines(tmp_path / "no_rot_std.csv", [";".join(line.split(";")[k] for k in keep) for line in lines])
    import warnings as w

    with w.catch_warnings():
        w.simplefilter("error")
        m = read_ipa(path)
    assert m.rotation_std is None and m.point_std is not None


@pytest.mark.parametrize("column, value", [("measurement_std_y", "0"), ("measurement_std_rz", "-0,002"),
                                           ("measurement_std_x", "0,0")])
def test_ipa_zero_or_negative_std_is_refused(tmp_path, column, value):
    lines = _set_ipa_cells(_ipa_lines(), column, lambda i, c: value if i == 6 else c)
    path = _write_ipa_lines(tmp_path / "std.csv", lines)
    with pytest.raises(ValueError, match=rf"std\.csv, row 7 \(line 8\), column '{column}': {value!r} is not a "
                                         r"standard deviation > 0"):
        read_ipa(path)


def test_ipa_all_position_stds_zero_is_refused(tmp_path):
    lines = _ipa_lines()
    for c in ("measurement_std_x", "measurement_std_y", "measurement_std_z"):
        lines = _set_ipa_cells(lines, c, lambda i, cell: "0")
    with pytest.raises(ValueError, match=r"zeros\.csv, row 1 \(line 2\), column 'measurement_std_x': '0' is not"):
        read_ipa(_write_ipa_lines(tmp_path / "zeros.csv", lines))


def test_mocap_and_csv_zero_std_is_refused(tmp_path):
    df = pd.read_csv(TIAGO_TRAIN, dtype=str)
    df.loc[4, "marker_std_mm"] = "0"
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(ValueError, match=r"m\.csv, row 5 \(line 6\), column 'marker_std_mm': '0' is not a standard"):
        read_mocap(tmp_path / "m.csv")
    path = tmp_path / "own.csv"
    path.write_text("q1_deg,x_mm,y_mm,z_mm,x_std_mm,y_std_mm,z_std_mm\n1,2,3,4,0.1,0.1,0.1\n5,6,7,8,0.1,-0.1,0.1\n")
    with pytest.raises(ValueError, match=r"own\.csv, row 2 \(line 3\), column 'y_std_mm': '-0.1' is not a standard"):
        read_csv(path)


def test_csv_partial_std_columns_keep_the_rest_and_warn(tmp_path):
    path = tmp_path / "own.csv"
    path.write_text("q1_deg,x_mm,y_mm,z_mm,x_std_mm,z_std_mm\n1,2,3,4,0.1,0.3\n5,6,7,8,0.2,0.2\n")
    with pytest.warns(UserWarning, match=r"own\.csv: std column\(s\) \['y_std_mm'\] missing"):
        m = read_csv(path)
    close(m.point_std[:, 0], [[1e-4, 2e-4, 3e-4], [2e-4, 2e-4, 2e-4]])


def test_write_ipa_leaves_unknown_stds_out_and_reads_them_back_as_missing(tmp_path, series_b):
    """Round trip without noise figures, temperature or commanded poses: nothing becomes 0."""
    sub = series_b.subset([0, 5, 700, 1494])
    plain = Measurements(joint_names=sub.joint_names, q=sub.q, kind="pose", poses=sub.poses)
    out = write_ipa(plain, tmp_path / "plain.csv")
    header = out.read_text().splitlines()[0].split(";")
    assert not [c for c in header if "std" in c or c.startswith("Goal") or "temperature" in c]
    back = read_ipa(out)
    assert back.point_std is None and back.rotation_std is None and back.temperature is None
    assert "goal" not in back.meta
    # only the position stds known: those are written, the rotation stds are not
    half = Measurements(joint_names=sub.joint_names, q=sub.q, kind="pose", poses=sub.poses, point_std=sub.point_std)
    back = read_ipa(write_ipa(half, tmp_path / "half.csv"))
    torch.testing.assert_close(back.point_std, sub.point_std, rtol=1e-12, atol=0)
    assert back.rotation_std is None


def test_duplicate_samples_are_warned_naming_the_rows(tmp_path):
    """Every sample twice halves the variance estimate (SDs sqrt(2) too small): warned, rows named."""
    lines = _ipa_lines(20)
    path = _write_ipa_lines(tmp_path / "twice.csv", lines + lines[1:])
    with pytest.warns(UserWarning, match=r"twice\.csv: 20 sample\(s\) repeat an earlier one exactly") as rec:
        m = read_ipa(path)
    msg = str(rec[0].message)
    assert "row 21 (line 22) = row 1 (line 2)" in msg and "row 30 (line 31) = row 10 (line 11) and 10 more" in msg
    assert len(m) == 40 and m.meta["warnings"] == [msg]
    text = TIAGO_TRAIN.read_text().splitlines()
    (tmp_path / "m.csv").write_text("\n".join(text + [text[5]]) + "\n")
    with pytest.warns(UserWarning, match=r"m\.csv: 1 sample\(s\) repeat .*row 38 \(line 39\) = row 5 \(line 6\)"):
        read_mocap(tmp_path / "m.csv")
    (tmp_path / "own.csv").write_text("q1_deg,x_mm,y_mm,z_mm\n1,2,3,4\n1,2,3,5\n1,2,3,4\n")
    with pytest.warns(UserWarning, match=r"own\.csv: 1 sample\(s\) repeat .*row 3 \(line 4\) = row 1 \(line 2\)"):
        read_csv(tmp_path / "own.csv")
    # the real files hold no duplicates
    import warnings as w

    with w.catch_warnings():
        w.simplefilter("error")
        for reader, p in ((read_ipa, SERIES_B), (read_mocap, TIAGO_VALID)):
            assert not reader(p).meta.get("warnings")


@pytest.mark.parametrize("reader, src, wrong, right", [
    (read_ipa, SERIES_C, ",", ";"),
    (read_mocap, TIAGO_TRAIN, ";", ","),
])
def test_wrong_separator_is_named(tmp_path, reader, src, wrong, right):
    text = src.read_text().splitlines()[:6]
    swapped = [line.replace(",", ".").replace(";", ",") if wrong == "," else line.replace(",", ";") for line in text]
    path = tmp_path / "sep.csv"
    path.write_text("\n".join(swapped) + "\n")
    with pytest.raises(ValueError, match=rf"sep\.csv: the header is one column .* separated by {wrong!r}; this "
                                         rf"format is separated by {right!r}"):
        reader(path)


@pytest.mark.parametrize("reader, src", [(read_ipa, SERIES_C), (read_mocap, TIAGO_TRAIN)])
def test_missing_header_is_named(tmp_path, reader, src):
    path = tmp_path / "nohead.csv"
    path.write_text("\n".join(src.read_text().splitlines()[1:6]) + "\n")
    with pytest.raises(ValueError, match=r"nohead\.csv: line 1 holds numbers, not column names: the header is "
                                         r"missing; expected a header with the columns \["):
        reader(path)
