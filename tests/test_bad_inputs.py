"""Bad inputs at the command line and the Python API: each is refused (exit 2, the reason on stderr)
or warned about with a message that names the file, row, column, option or argument, what was
expected and what came.

Expected values are written here by hand (the PUMA's nominal geometry, the joint limits of the
paper), never taken from the code under test.
"""

import json
import math
import os

import pytest
import torch

import torchcal as tc
from torchcal.cli import main
from torchcal.plan import one_thread

HEADER = "q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The problems here are tiny: one thread avoids oversubscription on a shared machine."""
    with one_thread():
        yield


def _csv(tmp_path, text, name="poses.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _run(capsys, argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# ---------------------------------------------------------------------------------------------
# 1. units: radians in *_deg columns, joints past their limits, ERRORS.json in mm / deg / true,
#    identified length errors that are a large part of their link
# ---------------------------------------------------------------------------------------------

def test_radians_in_deg_columns_warn(tmp_path, capsys):
    poses = _csv(tmp_path, f"{HEADER}\n0.1,0.5,-1.2,0.3,1.0,2.0\n0.2,0.4,-1.0,0.1,0.5,-2\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 0 and len(out.splitlines()) == 3
    assert "values look like radians; the column names say degrees" in err
    assert str(poses) in err and "q1_deg" in err and "q6_deg" in err
    # real degree poses (and all-zero homes) are not flagged
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n10,20,-30,40,50,60\n")
    rc, _, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 0 and "radians" not in err
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    rc, _, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 0 and err == ""


def test_joint_past_limit_warns_naming_row_joint_value_limits(tmp_path, capsys):
    # PUMA joint 2 limits: [-45, 225] deg (the paper); 400 deg is past them
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n10,400,-30,40,50,60\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 0 and len(out.splitlines()) == 3  # a warning, not a refusal
    assert f"{poses}, row 2 (line 3)" in err
    assert "q2_deg = 400" in err and "[-45, 225] deg" in err
    g = torch.Generator().manual_seed(0)
    lim = torch.rad2deg(tc.puma560().limits_tensor())
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(16, 6, generator=g, dtype=torch.float64)
    q[11, 4] = -150.0  # joint 5 limits: [-100, 100] deg
    poses = _csv(tmp_path, HEADER + "\n" + "\n".join(",".join(f"{v:.6f}" for v in r) for r in q.tolist()))
    rc, out, err = _run(capsys, ["identifiability", "--poses", poses])
    assert rc == 0 and "condition number" in out
    assert f"{poses}, row 12 (line 13): q5_deg = -150 deg is outside the joint limits [-100, 100] deg" in err


@pytest.mark.parametrize("values, expected", [
    ({"dpxb": 1.0}, "dpxb = 1.0 m: errors are small deviations in m and rad; did you give mm?"),
    ({"dpxb": -25.4}, "dpxb = -25.4 m: errors are small deviations in m and rad; did you give mm?"),
    ({"da2": 0.5}, "da2 = 0.5 rad: errors are small deviations in m and rad; did you give degrees?"),
    ({"dpxb": True}, "dpxb = true: expected a number (m or rad)"),
])
def test_errors_json_out_of_scale_is_refused(tmp_path, capsys, values, expected):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    errors = _csv(tmp_path, json.dumps(values), "e.json")
    rc, out, err = _run(capsys, ["fk", "--poses", poses, "--errors", errors])
    assert rc == 2 and out == ""
    assert str(errors) in err and expected in err


def _flange_points_csv(tmp_path, errors, marker_m=(0.05, 0.0, 0.06), n=40, set_deg=None):
    """Noise-free marker positions (mm) of the PUMA with ``errors`` (SI) at ``n`` poses inside the limits
    (``set_deg``: ``{(row index, joint index): angle in deg}`` put there instead)."""
    chain = tc.puma560(tool="flange")
    g = torch.Generator().manual_seed(1)
    lim = chain.limits_tensor()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, 6, generator=g, dtype=torch.float64)
    for (i, j), v in (set_deg or {}).items():
        q[i, j] = math.radians(v)
    T = tc.forward_kinematics(chain, q, chain.errors_from_dict(errors))
    p = (T[:, :3, :3] @ torch.tensor(marker_m, dtype=torch.float64) + T[:, :3, 3]) * 1e3
    rows = [",".join(f"{v:.10f}" for v in a + b) for a, b in zip(torch.rad2deg(q).tolist(), p.tolist())]
    return _csv(tmp_path, f"{HEADER},x_mm,y_mm,z_mm\n" + "\n".join(rows) + "\n", "data.csv")


def test_calibrate_data_past_joint_limits_warns_in_result(tmp_path, capsys):
    data = _flange_points_csv(tmp_path, {}, n=12, set_deg={(4, 4): 120.0, (6, 4): -130.0})  # q5: [-100, 100]
    out = tmp_path / "result.json"
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", out])
    assert rc == 0
    msg = (f"{data}, row 5 (line 6): q5_deg = 120 deg is outside the joint limits [-100, 100] deg (1 more "
           "value(s) outside the limits); computing anyway")
    assert msg in json.loads(out.read_text())["warnings"] and msg in err


def test_calibrate_warns_on_length_errors_large_for_their_link(tmp_path, capsys):
    # dpx3: 8 mm on the 20.32 mm link a3 (39 %) -> warned; dpz3: 30 mm on the 149.09 mm offset d3 (20 %,
    # below 50 mm) -> not warned (the former rule, 20 mm, warned about dpz3 and not dpx3)
    data = _flange_points_csv(tmp_path, {"dpx3": 0.008, "dpz3": 0.030})
    out = tmp_path / "result.json"
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", out])
    assert rc == 0
    warnings = json.loads(out.read_text())["warnings"]
    big = [w for w in warnings if "length error" in w]
    assert len(big) == 1 and "dpx3 = 8.000 mm is 39% of its nominal length 20.320 mm" in big[0], warnings
    assert big[0] in err


def test_calibrate_warns_on_length_errors_above_50_mm(tmp_path, capsys):
    data = _flange_points_csv(tmp_path, {"dpx2": 0.060})  # 60 mm: 14 % of a2 = 431.8 mm, but above 50 mm
    out = tmp_path / "result.json"
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", out])
    assert rc == 0
    big = [w for w in json.loads(out.read_text())["warnings"] if "length error dpx2" in w]
    assert len(big) == 1 and "dpx2 = 60.000 mm is above 50 mm" in big[0] and big[0] in err


# ---------------------------------------------------------------------------------------------
# 2. identifiability --threshold
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["-5", "nan", "1", "inf"])
def test_threshold_must_be_a_finite_condition_number(tmp_path, capsys, value):
    missing = tmp_path / "not_there.csv"  # checked before any file is read or anything computed
    rc, out, err = _run(capsys, ["identifiability", "--poses", missing, "--threshold", value])
    assert rc == 2 and out == ""
    assert "threshold must be a finite condition number > 1" in err and value in err


def test_threshold_not_a_number_names_the_option(tmp_path, capsys):
    with pytest.raises(SystemExit) as ex:  # argparse's own refusal
        main(["identifiability", "--poses", str(tmp_path / "p.csv"), "--threshold", "abc"])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "--threshold" in err and "'abc'" in err


# ---------------------------------------------------------------------------------------------
# 3. dtypes at the Python API
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fn", [tc.tcp_position, tc.forward_kinematics])
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_joints_are_refused(chain, fn, dtype):
    q = torch.zeros(2, 6, dtype=dtype)
    with pytest.raises(TypeError) as ex:
        fn(chain, q)
    msg = str(ex.value)
    assert msg.startswith("q ") and str(dtype) in msg
    digits = "float16 has ~3" if dtype == torch.float16 else "bfloat16 has ~2"
    assert f"{digits} significant digits; use float64 (or float32)" in msg and "q.to(torch.float64)" in msg


@pytest.mark.parametrize("fn", [tc.tcp_position, tc.forward_kinematics])
def test_integer_joints_are_refused(chain, fn):
    with pytest.raises(TypeError, match=r"q must be a floating-point tensor .*torch.int64.*q.to\(torch.float64\)"):
        fn(chain, torch.zeros(2, 6, dtype=torch.long))


def test_mixed_precision_q_and_errors_are_refused(chain):
    q = torch.zeros(2, 6, dtype=torch.float64)
    e = torch.zeros(chain.n_params, dtype=torch.float32)
    with pytest.raises(TypeError) as ex:
        tc.tcp_position(chain, q, e)
    msg = str(ex.value)
    assert "q is torch.float64" in msg and "errors is torch.float32" in msg
    assert "errors.to(torch.float64)" in msg


@pytest.mark.parametrize("dtype", [torch.float16, torch.int32])
def test_identify_refuses_half_and_integer_joints(chain, dtype):
    q = torch.zeros(10, 6, dtype=torch.float64)
    measured = tc.tcp_position(chain, q)
    with pytest.raises(TypeError) as ex:
        tc.identify(chain, q.to(dtype), measured.to(dtype))
    assert "q " in str(ex.value) and str(dtype) in str(ex.value) and "float64" in str(ex.value)


# ---------------------------------------------------------------------------------------------
# 4. messages that name the file, row, column, parameter or option
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("cell, shown", [("n/a", "'n/a'"), ("", "''"), ("12,5", None)])
def test_bad_cell_in_poses_names_file_row_column(tmp_path, capsys, cell, shown):
    if shown is None:  # a decimal comma splits the row: one cell too many
        poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n0,0,0,0,0,{cell}\n")
        rc, _, err = _run(capsys, ["fk", "--poses", poses])
        assert rc == 2 and str(poses) in err
        return
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n0,0,{cell},0,0,0\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 2 and out == ""
    assert f"{poses}, row 2 (line 3), column 'q3_deg': {shown} is not a finite number" in err
    rc, _, err = _run(capsys, ["identifiability", "--poses", poses])
    assert rc == 2 and f"{poses}, row 2 (line 3), column 'q3_deg'" in err


def test_bad_cell_in_calibrate_data_names_file_row_column(tmp_path, capsys):
    data = _csv(tmp_path, f"{HEADER},x_mm,y_mm,z_mm\n" + "0,0,0,0,0,0,1,2,3\n" * 3 + "0,0,0,0,0,0,1,abc,3\n")
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--out", tmp_path / "r.json"])
    assert rc == 2 and f"{data}, row 4 (line 5), column 'y_mm': 'abc' is not a finite number" in err


@pytest.mark.parametrize("text", ["", "\n  \n"])
def test_empty_files_are_named(tmp_path, capsys, text):
    poses = _csv(tmp_path, text)
    rc, _, err = _run(capsys, ["fk", "--poses", poses])
    assert rc == 2 and f"{poses}: the file is empty" in err and "q1_deg" in err
    rc, _, err = _run(capsys, ["calibrate", "--data", poses, "--out", tmp_path / "r.json"])
    assert rc == 2 and f"{poses}: the file is empty" in err
    header_only = _csv(tmp_path, HEADER + "\n", "header.csv")
    rc, _, err = _run(capsys, ["fk", "--poses", header_only])
    assert rc == 2 and f"{header_only}: the file holds a header but no data rows" in err
    errors = _csv(tmp_path, text, "e.json")
    rc, _, err = _run(capsys, ["fk", "--poses", header_only, "--errors", errors])
    assert rc == 2 and f"{errors}: the file is empty" in err


@pytest.mark.parametrize("value, expected", [
    ({"a": 1}, "'dpxb': expected a number (m or rad), got an object {'a': 1}"),
    (None, "'dpxb': expected a number (m or rad), got null"),
    ("abc", "'dpxb': expected a number (m or rad), got a string 'abc'"),
    ([0.001], "'dpxb': expected a number (m or rad), got a list [0.001]"),
])
def test_errors_json_bad_values_are_named(tmp_path, capsys, value, expected):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    errors = _csv(tmp_path, json.dumps({"dpzt": 0.001, "dpxb": value}), "e.json")
    rc, _, err = _run(capsys, ["fk", "--poses", poses, "--errors", errors])
    assert rc == 2 and f"{errors}: parameter {expected}" in err


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_errors_json_non_finite_values_are_named(tmp_path, capsys, literal):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    errors = _csv(tmp_path, '{"dpzt": 0.001, "dq3": %s}' % literal, "e.json")
    rc, _, err = _run(capsys, ["fk", "--poses", poses, "--errors", errors])
    shown = {"NaN": "nan", "Infinity": "inf", "-Infinity": "-inf"}[literal]
    assert rc == 2 and f"{errors}: parameter 'dq3': {shown} is not a finite number" in err


def test_errors_json_syntax_error_names_file_line_column(tmp_path, capsys):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    errors = _csv(tmp_path, '{"dpxb": 0.001,\n "dpzt": }\n', "e.json")
    rc, _, err = _run(capsys, ["fk", "--poses", poses, "--errors", errors])
    assert rc == 2 and f"{errors}, line 2, column 10: not valid JSON" in err
    errors = _csv(tmp_path, "[0.001, 0.002]", "e.json")
    rc, _, err = _run(capsys, ["fk", "--poses", poses, "--errors", errors])
    assert rc == 2 and f"{errors}: expected a JSON object" in err and "got a list" in err


@pytest.mark.parametrize("value", ["a,b,c", "1,2", "1,2,3,4", "nan,0,0", ""])
def test_marker_mm_needs_three_numbers(tmp_path, capsys, value):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses, "--marker-mm", value])
    assert rc == 2 and out == ""
    assert f"--marker-mm needs X,Y,Z in mm, got {value!r}" in err


@pytest.mark.parametrize("value", ["abc", "0", "32,abc", "-4"])
def test_points_must_be_counts(capsys, value):
    rc, out, err = _run(capsys, ["campaign", "--trials", "1", "--points", value])
    assert rc == 2 and out == ""
    assert "--points" in err and repr(value) in err


def test_nonfinite_measurements_name_file_and_rows(tmp_path, capsys, monkeypatch):
    """A reader that lets NaN through (e.g. an occluded marker) is stopped right after reading, naming
    the file and the rows, not as 'problem(s) [0]' from deep inside the solver."""
    import torchcal.readers as readers

    data = _flange_points_csv(tmp_path, {}, n=12)
    real = readers.read_measurements

    def holey(spec):
        m = real(spec)
        pts = m.points.clone()
        pts[[2, 7], 0, 1] = float("nan")
        q = m.q.clone()
        q[9, 3] = float("inf")
        from dataclasses import replace

        return replace(m, points=pts, q=q)

    monkeypatch.setattr(readers, "read_measurements", holey)
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", tmp_path / "r.json"])
    assert rc == 2 and not (tmp_path / "r.json").exists()
    assert f"--data {data}: rows [3, 8, 10] of 12 hold non-finite values (NaN/Inf)" in err
    assert "problem(s)" not in err and "on_nonfinite" not in err


# ---------------------------------------------------------------------------------------------
# 5. negative values in --marker-mm / --box-mm
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("form", [["--marker-mm", "-50,0,-60"], ["--marker-mm=-50,0,-60"]])
def test_marker_mm_accepts_negative_values(tmp_path, capsys, form):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses, *form])
    assert rc == 0, err
    # the same marker point given to the library directly
    chain = tc.puma560(tool=[-0.05, 0.0, -0.06])
    expected = (tc.tcp_position(chain, torch.zeros(6, dtype=torch.float64)) * 1e3).tolist()
    assert [float(v) for v in out.splitlines()[1].split(",")] == pytest.approx(expected, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# 6. output paths checked before computing; one failed output does not discard the others
# ---------------------------------------------------------------------------------------------

def test_campaign_out_into_missing_folder_is_refused_before_computing(tmp_path, capsys, monkeypatch):
    import torchcal.campaign as campaign

    def boom(*a, **k):
        raise AssertionError("computed before checking --out")

    monkeypatch.setattr(campaign, "run_campaign", boom)
    out = tmp_path / "missing" / "r.csv"
    rc, _, err = _run(capsys, ["campaign", "--trials", "1", "--out", out])
    assert rc == 2 and f"--out {out}: the folder {out.parent} does not exist" in err
    rc, _, err = _run(capsys, ["campaign", "--trials", "1", "--out", tmp_path])
    assert rc == 2 and "is a folder; give a file name" in err


def test_outputs_in_unwritable_folder_are_refused(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    # a read-only folder (simulated: root may write anywhere)
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(ro) else real_access(p, mode))
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    rc, out, err = _run(capsys, ["fk", "--poses", poses, "--out", ro / "tcp.csv"])
    assert rc == 2 and out == "" and f"--out {ro / 'tcp.csv'}: the folder {ro} is not writable" in err
    rc, _, err = _run(capsys, ["campaign", "--trials", "1", "--out", ro / "c.csv"])
    assert rc == 2 and f"--out {ro / 'c.csv'}: the folder {ro} is not writable" in err


def test_calibrate_outputs_checked_before_computing(tmp_path, capsys):
    data = _flange_points_csv(tmp_path, {}, n=12)
    for option in ("--out", "--urdf-out", "--predict-out"):
        argv = ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", tmp_path / "r.json"]
        bad = tmp_path / "missing" / "x"
        if option == "--out":
            argv[-1] = bad
        else:
            argv += [option, bad] + (["--predict", data] if option == "--predict-out" else [])
        rc, _, err = _run(capsys, argv)
        assert rc == 2 and f"{option} {bad}: the folder {bad.parent} does not exist" in err
        assert not (tmp_path / "r.json").exists()


def test_failed_urdf_output_keeps_result_json(tmp_path, capsys, monkeypatch):
    """The --urdf-out folder vanishes between the check and the write: RESULT.json is still written."""
    import shutil

    import torchcal.builders as builders
    import torchcal.calibrate as calibrate_mod

    data = _flange_points_csv(tmp_path, {"dpx3": 0.001}, n=12)
    gone = tmp_path / "gone"
    gone.mkdir()
    real = calibrate_mod.calibrate

    def calibrate_then_remove(*a, **k):
        cal = real(*a, **k)
        shutil.rmtree(gone)
        return cal

    monkeypatch.setattr(calibrate_mod, "calibrate", calibrate_then_remove)
    monkeypatch.setattr(builders, "export_urdf", lambda model, x: builders.CalibratedURDF(
        "<robot name='r'/>\n", ("tool",), None, "world"))
    out = tmp_path / "result.json"
    rc, _, err = _run(capsys, ["calibrate", "--data", data, "--marker-mm", "50,0,60", "--out", out,
                               "--urdf-out", gone / "cal.urdf"])
    assert rc == 2
    assert f"could not write --urdf-out {gone / 'cal.urdf'}" in err
    result = json.loads(out.read_text())
    assert result["urdf"]["path"] == str(gone / "cal.urdf") and result["n_points"] == 12


def test_reproduce_out_that_is_a_file(tmp_path, capsys):
    afile = _csv(tmp_path, "x\n", "results")
    rc, _, err = _run(capsys, ["reproduce", "--experiments", tmp_path / "no_such_folder", "--out", afile])
    assert rc == 2 and f"--out {afile}: is a file; give a folder for the results" in err


# ---------------------------------------------------------------------------------------------
# 7. fk streams its input in chunks, output identical to one pass
# ---------------------------------------------------------------------------------------------

def test_fk_in_chunks_matches_tcp_position(tmp_path, capsys):
    g = torch.Generator().manual_seed(3)
    chain = tc.puma560()
    lim = chain.limits_tensor()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(301, 6, generator=g, dtype=torch.float64)
    qd = torch.rad2deg(q)
    poses = _csv(tmp_path, HEADER + "\n" + "\n".join(",".join(repr(v) for v in r) for r in qd.tolist()) + "\n")
    expected = tc.tcp_position(chain, torch.deg2rad(qd)) * 1e3
    lines = ["x_mm,y_mm,z_mm"] + [",".join(f"{v:.6f}" for v in r) for r in expected.tolist()]
    rc, whole, _ = _run(capsys, ["fk", "--poses", poses])
    assert rc == 0 and whole.splitlines() == lines
    rc, chunked, _ = _run(capsys, ["fk", "--poses", poses, "--chunk-rows", "7"])
    assert rc == 0 and chunked == whole
    out = tmp_path / "tcp.csv"
    rc, stdout, _ = _run(capsys, ["fk", "--poses", poses, "--chunk-rows", "50", "--out", out])
    assert rc == 0 and stdout == "" and out.read_text() == whole


def test_fk_bad_cell_in_a_later_chunk_names_the_file_row(tmp_path, capsys):
    rows = ["0,0,0,0,0,0"] * 20
    rows[13] = "0,0,0,x,0,0"
    poses = _csv(tmp_path, HEADER + "\n" + "\n".join(rows) + "\n")
    out = tmp_path / "tcp.csv"
    rc, _, err = _run(capsys, ["fk", "--poses", poses, "--chunk-rows", "5", "--out", out])
    assert rc == 2 and f"{poses}, row 14 (line 15), column 'q4_deg': 'x' is not a finite number" in err
    assert not out.exists() and list(tmp_path.iterdir()) == [poses]  # no partial or temporary file left


# ---------------------------------------------------------------------------------------------
# 8. issue 20, item 6: output paths probed by creating a file; a write that fails after the work
#    is a clear error that keeps the result
# ---------------------------------------------------------------------------------------------

import contextlib


@contextlib.contextmanager
def _refusing_folder(folder, monkeypatch):
    """``folder`` refuses new files while ``os.access`` calls it writable: what the issue saw as root on
    a read-only mount (``os.access`` said yes, the write failed). ``os.access`` is patched to say
    "writable"; the refusal itself is real where ``chattr +i`` works (root on ext4 / xfs: the kernel
    refuses to create, rename or write there) and simulated otherwise (``os.open`` and ``open`` of a
    path in ``folder`` raise PermissionError, as the file system would). Yields "chattr" or "patched"."""
    import builtins
    import errno
    import shutil
    import subprocess

    monkeypatch.setattr(os, "access", lambda p, mode, **k: True)
    real = False
    if shutil.which("chattr"):
        real = subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
        if real:
            try:
                (folder / ".probe").touch()
                (folder / ".probe").unlink()
                real = False  # chattr did not stop a new file
            except OSError:
                pass
            if not real:
                subprocess.run(["chattr", "-i", str(folder)], capture_output=True)
    if not real:
        inside = str(folder) + os.sep
        real_open, real_os_open = builtins.open, os.open

        def refuse(path):
            raise PermissionError(errno.EPERM, "Operation not permitted", str(path))

        def fake_open(file, mode="r", *a, **k):
            if str(file).startswith(inside) and any(c in mode for c in "wax+"):
                refuse(file)
            return real_open(file, mode, *a, **k)

        def fake_os_open(path, flags, *a, **k):
            if str(path).startswith(inside) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                refuse(path)
            return real_os_open(path, flags, *a, **k)

        monkeypatch.setattr(builtins, "open", fake_open)
        monkeypatch.setattr(os, "open", fake_os_open)
    try:
        yield "chattr" if real else "patched"
    finally:
        if real:
            subprocess.run(["chattr", "-i", str(folder)], capture_output=True)


def _boom(*a, **k):
    raise AssertionError("computed before the output path was checked")


def test_output_folder_that_refuses_files_is_caught_before_the_work(tmp_path, capsys, monkeypatch):
    import torchcal.campaign as campaign
    import torchcal.design as design

    monkeypatch.setattr(campaign, "run_campaign", _boom)
    monkeypatch.setattr(design, "select_poses", _boom)
    ro = tmp_path / "ro"
    ro.mkdir()
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    with _refusing_folder(ro, monkeypatch):
        for argv in (["campaign", "--trials", "1", "--out", ro / "c.csv"],
                     ["design", "--candidates", "20", "--select", "3", "--out", ro / "d.csv"],
                     ["fk", "--poses", poses, "--out", ro / "tcp.csv"]):
            rc, out, err = _run(capsys, argv)
            assert rc == 2 and out == "", err
            assert f"--out {argv[-1]}: cannot create a file in the folder {ro}" in err
            assert "Traceback" not in err
    assert list(ro.iterdir()) == []


def test_probing_an_existing_output_keeps_it(tmp_path):
    """The probe writes a separate file and removes it: the existing output is not truncated or touched."""
    from torchcal.cli import check_output_path

    out = _csv(tmp_path, "precious\n", "r.csv")
    before = out.stat()
    check_output_path("--out", str(out))
    assert out.read_text() == "precious\n" and out.stat().st_mtime_ns == before.st_mtime_ns
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv"]


@pytest.mark.parametrize("command", ["campaign", "design"])
def test_output_write_failing_after_the_work_keeps_the_result(tmp_path, capsys, monkeypatch, command):
    """The folder starts refusing files after the up-front check (while the work runs): exit 2 with a
    message naming the option and path, the result saved elsewhere and named, no traceback."""
    import torchcal.campaign as campaign
    import torchcal.design as design

    ro = tmp_path / "later_ro"
    ro.mkdir()
    stack = contextlib.ExitStack()
    mod, name = (campaign, "run_campaign") if command == "campaign" else (design, "select_poses")
    real = getattr(mod, name)

    def work_then_refuse(*a, **k):
        res = real(*a, **k)
        stack.enter_context(_refusing_folder(ro, monkeypatch))
        return res

    monkeypatch.setattr(mod, name, work_then_refuse)
    argv = (["campaign", "--trials", "1"] if command == "campaign" else
            ["design", "--candidates", "30", "--select", "4"]) + ["--out", ro / "r.csv"]
    with stack:
        rc, out, err = _run(capsys, argv)
    assert rc == 2 and "Traceback" not in err
    assert f"could not write --out {ro / 'r.csv'}" in err
    saved = err.split("saved to ")[1].split()[0].rstrip(";)")
    try:
        text = open(saved).read()
        assert text.splitlines()[0].split(",")[0] in ("row", "trial", "scenario", "model") and len(text.splitlines()) > 1
    finally:
        os.unlink(saved)
    assert out  # the summary was still printed
    assert list(ro.iterdir()) == []


# ---------------------------------------------------------------------------------------------
# 9. design: the same joint checks as calibrate, --model physical, rows byte for byte
# ---------------------------------------------------------------------------------------------

def _points_csv_rows(q_deg):
    return "\n".join(",".join(f"{v:.6f}" for v in list(r) + [100.0 + i, 200.0, 300.0 - i])
                     for i, r in enumerate(q_deg)) + "\n"


def test_design_warns_on_radians_and_joint_limits_like_calibrate(tmp_path, capsys):
    g = torch.Generator().manual_seed(4)
    lim = torch.rad2deg(tc.puma560().limits_tensor())
    q = (lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(30, 6, generator=g, dtype=torch.float64)).tolist()
    q[7][4] = 150.0  # joint 5 limits: [-100, 100] deg (the paper)
    data = _csv(tmp_path, f"{HEADER},x_mm,y_mm,z_mm\n" + _points_csv_rows(q), "cand.csv")
    rc, _, err = _run(capsys, ["design", "--candidates", data, "--select", "5", "--out", tmp_path / "sel.csv"])
    assert rc == 0, err
    assert f"warning: {data}, row 8 (line 9): q5_deg = 150 deg is outside the joint limits [-100, 100] deg" in err
    rad = [[math.radians(v) / 20 for v in r] for r in q]  # radians written under _deg names
    data = _csv(tmp_path, f"{HEADER},x_mm,y_mm,z_mm\n" + _points_csv_rows(rad), "rad.csv")
    rc, _, err = _run(capsys, ["design", "--candidates", data, "--select", "5", "--out", tmp_path / "sel.csv"])
    assert rc == 0, err
    assert f"warning: {data}: columns" in err and "values look like radians; the column names say degrees" in err


def test_design_model_physical_designs_for_the_physical_model_with_drawn_candidates(tmp_path, capsys):
    res = {}
    for model in ("geometric", "physical"):
        rc, out, err = _run(capsys, ["design", "--candidates", "80", "--select", "12", "--model", model,
                                     "--out", tmp_path / f"{model}.csv", "--json"])
        assert rc == 0, err
        res[model] = json.loads(out)
    assert res["geometric"]["n_params"] == 27  # the PUMA's identifiable set (the paper)
    assert res["physical"]["n_params"] > 27 and res["physical"]["model"] == "physical"
    assert any(p.startswith("grav.") for p in res["physical"]["params"])


def _ipa_candidates(tmp_path, n=60):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "data" / "real" / "ipa_ur10" / "Series_C"
    folder = tmp_path / "cand"
    folder.mkdir()
    raw = (root / "measurements_random_poses.csv").read_bytes().split(b"\r\n")
    path = folder / "c.csv"
    path.write_bytes(b"\r\n".join(raw[: n + 1]) + b"\r\n")
    (folder / "Trafo_TM_F_init.txt").write_bytes((root / "Trafo_TM_F_init.txt").read_bytes())
    return path, raw[: n + 1]


UR10_DH_SPEC = "dh:" + os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                   "data", "real", "ipa_ur10", "ur10_cb3_dh.json")


def test_design_out_is_the_candidate_lines_byte_for_byte(tmp_path, capsys):
    cand, lines = _ipa_candidates(tmp_path)
    sel = tmp_path / "sel"
    sel.mkdir()
    out = sel / "poses.csv"
    rc, stdout, err = _run(capsys, ["design", "--robot", UR10_DH_SPEC, "--candidates", f"ipa:{cand}", "--select", "8",
                                    "--out", out, "--json"])
    assert rc == 0, err
    rows = json.loads(stdout)["rows"]
    assert out.read_bytes() == b"\r\n".join([lines[0]] + [lines[r] for r in rows]) + b"\r\n"
    assert b"2,02011E+13;" in out.read_bytes()  # the Timestamp as the file has it, not 0
    assert (sel / "Trafo_TM_F_init.txt").read_bytes() == (cand.parent / "Trafo_TM_F_init.txt").read_bytes()
    # torchcal's CSV and the mocap format alike
    text = "q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg,x_mm,y_mm,z_mm\n" + "\n".join(
        f"{i},{-25.960025 + i},{3 * i}.50,{i % 7},{-i},{2 * i},{i}.1,{i * 1e-3},1e2" for i in range(40)) + "\n"
    data = _csv(tmp_path, text, "own.csv")
    rc, stdout, err = _run(capsys, ["design", "--candidates", data, "--select", "6", "--out", sel / "own.csv",
                                    "--json"])
    assert rc == 0, err
    rows = json.loads(stdout)["rows"]
    src = text.splitlines(keepends=True)
    assert (sel / "own.csv").read_text() == src[0] + "".join(src[r] for r in rows)


def test_design_ipa_tool_file_in_the_out_folder_is_not_overwritten(tmp_path, capsys, monkeypatch):
    import torchcal.design as design

    cand, _ = _ipa_candidates(tmp_path, 30)
    sel = tmp_path / "sel"
    sel.mkdir()
    other = sel / "Trafo_TM_F_init.txt"
    other.write_text("1 0 0 0\n0 1 0 0\n0 0 1 -120\n0 0 0 1\n")
    monkeypatch.setattr(design, "select_poses", _boom)
    rc, _, err = _run(capsys, ["design", "--robot", UR10_DH_SPEC, "--candidates", f"ipa:{cand}", "--select", "5",
                               "--out", sel / "p.csv"])
    assert rc == 2 and f"--out {sel / 'p.csv'}: {other} exists and differs from the candidates' " in err
    assert other.read_text().startswith("1 0 0 0")


def test_design_marker_mm_with_pose_candidates_is_refused(tmp_path, capsys):
    cand, _ = _ipa_candidates(tmp_path, 20)
    rc, _, err = _run(capsys, ["design", "--robot", UR10_DH_SPEC, "--candidates", f"ipa:{cand}", "--select", "3",
                               "--marker-mm", "0,0,100", "--out", tmp_path / "p.csv"])
    assert rc == 2 and "--marker-mm is the tool point of point data" in err and "pose measurements" in err


def test_design_test_poses_need_the_test_criterion(tmp_path, capsys):
    poses = _csv(tmp_path, f"{HEADER}\n0,0,0,0,0,0\n")
    rc, _, err = _run(capsys, ["design", "--candidates", "20", "--select", "3", "--test-poses", poses,
                               "--out", tmp_path / "o.csv"])
    assert rc == 2 and "--test-poses is used by --criterion test only" in err and "--criterion d" in err


# ---------------------------------------------------------------------------------------------
# 10. scenario and campaign numbers that cannot be
# ---------------------------------------------------------------------------------------------

def test_negative_true_error_std_is_refused_naming_the_field(tmp_path, capsys):
    from torchcal.scenario import CampaignConfig

    with pytest.raises(ValueError, match=r"CampaignConfig.true_error_std\['length'\] must be a number >= 0 \(m\), "
                                         r"got -0.001"):
        CampaignConfig(true_errors="random", true_error_std={"length": -1e-3, "angle": 1e-4})
    with pytest.raises(ValueError, match=r"CampaignConfig.true_error_std needs the keys \['angle', 'length'\]"):
        CampaignConfig(true_errors="random", true_error_std={"length": 1e-3})
    from pathlib import Path

    sc = json.loads((Path(tc.__file__).parent / "data" / "ur10_marker.json").read_text())
    for value, shown in ((-0.5, "-0.5"), ("0.5", "'0.5'"), (None, "None")):
        sc["true_robot"]["error_std"]["length_mm"] = value
        path = _csv(tmp_path, json.dumps(sc), "s.json")
        rc, _, err = _run(capsys, ["campaign", "--scenario", path, "--meas", "front", "--volume", "", "--eval",
                                   "front", "--trials", "1"])
        assert rc == 2 and f"scenario {path}: true_robot.error_std.length_mm must be a number >= 0 (mm), got " \
                           f"{shown}" in err, err


# ---------------------------------------------------------------------------------------------
# 11. messages that named no option or file (issue 20 item 6, the VAGUE cases)
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, expected", [
    (["design", "--candidates", "-5", "--select", "2"], "--candidates needs a number N >= 1 of configurations to "
                                                        "draw or FORMAT:PATH of a data file, got '-5'"),
    (["design", "--candidates", "0", "--select", "2"], "--candidates needs a number N >= 1"),
    (["design", "--candidates", "no_such_file.csv", "--select", "2"],
     "--candidates no_such_file.csv: no such file; expected FORMAT:PATH of a data file (FORMAT csv, ipa or mocap; "
     "a bare path is torchcal's CSV) or a number N of configurations to draw"),
    (["design", "--candidates", "xls:cand.xls", "--select", "2"],
     "--candidates xls:cand.xls: unknown format 'xls'; expected one of csv, ipa, mocap"),
    (["design", "--robot", "dh:no_such_robot.json", "--candidates", "5", "--select", "2"],
     "--robot dh:no_such_robot.json: no such file"),
    (["campaign", "--trials", "0"], "--trials needs a number >= 1, got 0"),
    (["campaign", "--repeats", "0", "--trials", "1"], "--repeats needs a number >= 1, got 0"),
    (["campaign", "--R-mm", "-1", "--trials", "1"], "--R-mm needs a repeatability >= 0 in mm, got -1"),
    (["campaign", "--R-mm", "nan", "--trials", "1"], "--R-mm needs a repeatability >= 0 in mm, got nan"),
    (["campaign", "--meas", "XX", "--trials", "1"], "--meas 'XX': unknown measurement region; the scenario "
                                                    "has ['S1', 'S2', 'S3', 'random']"),
    (["campaign", "--volume", "V9", "--trials", "1"], "--volume 'V9': unknown measurement volume"),
    (["campaign", "--eval", "E9", "--trials", "1"], "--eval 'E9': unknown evaluation region"),
    (["campaign", "--eval", ",", "--trials", "1"], "--eval needs at least one region name, got ','"),
    (["campaign", "--models", "xyz", "--trials", "1"], "--models: model spec 'xyz'"),
    (["campaign", "--scenario", "no_such.json", "--trials", "1"], "--scenario no_such.json: no such file"),
    (["campaign", "--robot", UR10_DH_SPEC, "--marker-mm", "0,0,100", "--trials", "1", "--box-mm", "a,b,c,d,e,f"],
     "--box-mm needs xmin,xmax,ymin,ymax,zmin,zmax in mm, got 'a,b,c,d,e,f'"),
    (["campaign", "--robot", UR10_DH_SPEC, "--marker-mm", "0,0,100", "--trials", "1", "--box-mm", "1,2,3"],
     "--box-mm needs xmin,xmax,ymin,ymax,zmin,zmax in mm, got '1,2,3'"),
    (["campaign", "--robot", UR10_DH_SPEC, "--marker-mm", "0,0,100", "--trials", "1", "--box-mm",
      "300,-300,-900,-500,200,700"], "--box-mm 300,-300,-900,-500,200,700: xmin must be < xmax, got 300 >= -300"),
    (["campaign", "--robot", UR10_DH_SPEC, "--marker-mm", "0,0,100", "--trials", "1", "--R-mm", "-2"],
     "--R-mm needs a repeatability >= 0 in mm, got -2"),
    (["campaign", "--scenario", "no_such_name", "--trials", "1"],
     "--scenario no_such_name: no shipped scenario 'no_such_name'; shipped scenarios are ["),
    # options the other kind of campaign used to ignore without a word
    (["campaign", "--marker-mm", "0,0,100", "--trials", "1"], "--marker-mm: not used by a campaign on a scenario"),
    (["campaign", "--robot", UR10_DH_SPEC, "--marker-mm", "0,0,100", "--models", "pruned", "--meas", "S1",
      "--trials", "1"], "--meas, --models: not used by a campaign on --robot"),
    (["design", "--candidates", "20", "--select", "3", "--criterion", "test", "--test-poses", "nope.csv"],
     "--test-poses nope.csv: no such file"),
])
def test_messages_name_the_option(tmp_path, capsys, monkeypatch, argv, expected):
    import torchcal.campaign as campaign

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(campaign, "run_campaign", _boom)  # every one is refused before the work
    argv = argv + (["--out", tmp_path / "o.csv"] if argv[0] == "design" else [])
    rc, out, err = _run(capsys, argv)
    assert rc == 2 and out == "" and "Traceback" not in err
    assert expected in err, err


@pytest.mark.parametrize("text, expected", [
    ("q1_deg;q2_deg;q3_deg;q4_deg;q5_deg;q6_deg\n0;0;0;0;0;0\n",
     "the header is one column ('q1_deg;q2_deg;q3_deg;q4_deg;q5_deg;q6_deg'...)"),
    ("0,0,0,0,0,0\n10,20,30,40,50,60\n", "line 1 holds numbers, not column names: the header is missing; expected a "
                                         "header with the columns ['q1_deg'"),
])
def test_poses_header_problems_are_named(tmp_path, capsys, text, expected):
    poses = _csv(tmp_path, text)
    for command in ("fk", "identifiability"):
        rc, _, err = _run(capsys, [command, "--poses", poses])
        assert rc == 2 and f"{poses}: {expected}" in err, err
        assert "';'" in err or "line 1 holds numbers" in err


def test_design_reader_warnings_are_printed(tmp_path, capsys):
    cand, lines = _ipa_candidates(tmp_path, 30)
    cand.write_bytes(b"\r\n".join(lines + lines[1:11]) + b"\r\n")
    rc, _, err = _run(capsys, ["design", "--robot", UR10_DH_SPEC, "--candidates", f"ipa:{cand}", "--select", "5",
                               "--out", tmp_path / "p.csv"])
    assert rc == 0, err
    assert f"warning: {cand}: 10 sample(s) repeat an earlier one exactly" in err
    assert "UserWarning" not in err and "DataWarning" not in err
