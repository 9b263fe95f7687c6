import json

import pytest

from torchcal.cli import main


def test_fk_prints_hand_derived_tcp(tmp_path, capsys):
    poses = tmp_path / "poses.csv"
    poses.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,0,0,0,0,0\n0,0,-90,0,0,0\n")
    assert main(["fk", "--poses", str(poses)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "x_mm,y_mm,z_mm"
    assert [float(v) for v in out[1].split(",")] == pytest.approx([149.09, 502.12, 1261.15], abs=1e-6)
    assert [float(v) for v in out[2].split(",")] == pytest.approx([149.09, 1021.12, 601.51], abs=1e-6)
    errors = tmp_path / "e.json"
    errors.write_text(json.dumps({"dpxb": 0.001, "dpzt": 0.002}))
    assert main(["fk", "--poses", str(poses), "--errors", str(errors)]) == 0
    row = capsys.readouterr().out.splitlines()[1]
    assert [float(v) for v in row.split(",")] == pytest.approx([150.09, 502.12, 1263.15], abs=1e-6)


def test_fk_bad_input_is_a_clear_error(tmp_path, capsys):
    poses = tmp_path / "poses.csv"
    poses.write_text("q1_deg,q2_deg\n0,0\n")
    assert main(["fk", "--poses", str(poses)]) == 2
    assert "missing column" in capsys.readouterr().err
    poses.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,0,0,0,0,0\n")
    errors = tmp_path / "e.json"
    errors.write_text(json.dumps({"dq1": 0.001}))
    assert main(["fk", "--poses", str(poses), "--errors", str(errors)]) == 2
    assert "unknown parameter name(s) ['dq1']" in capsys.readouterr().err


def test_help_and_module_entry(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--help"])
    assert ex.value.code == 0
    assert "fk" in capsys.readouterr().out
