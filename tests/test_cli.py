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


def _s2_poses(tmp_path, n=32):
    from torchcal.plan import plan_poses
    from torchcal.scenario import load_scenario

    sc = load_scenario()
    plan = plan_poses(sc.chain(), sc.measurement_box("S2"), n, seed=0)
    path = tmp_path / "s2.csv"
    import torch

    rows = torch.rad2deg(plan.q).tolist()
    path.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n" + "\n".join(",".join(f"{v:.12f}" for v in r) for r in rows))
    return path


def test_identifiability_json(tmp_path, capsys):
    poses = _s2_poses(tmp_path)
    assert main(["identifiability", "--poses", str(poses), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_params"] == 27 and out["rank"] == 27
    assert {"n_params", "rank", "cond_unscaled", "cond_scaled", "singular_values", "weakest", "dependencies",
            "pruning", "indices"} <= set(out)
    assert out["cond_scaled"] == pytest.approx(out["singular_values"][0] / out["singular_values"][-1])
    assert [w["weight"] for w in out["weakest"]] == sorted([w["weight"] for w in out["weakest"]], reverse=True)
    assert main(["identifiability", "--poses", str(poses), "--eq25", "y", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rank"] == 26 and out["dependencies"] == [["dpz5", "dpzt"]]
    assert out["pruning"][0]["removed"] in ("dpz5", "dpzt")


def test_campaign_json(capsys):
    assert main(["campaign", "--trials", "4", "--models", "27,27-dpz3", "--eval", "E2", "--eval", "E1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {(r["model"], r["eval_region"]): r for r in out["summary"]}
    assert set(rows) == {("27", "E1"), ("27", "E2"), ("27-dpz3", "E1"), ("27-dpz3", "E2")}
    r = rows[("27", "E2")]
    assert r["n_params"] == 27 and rows[("27-dpz3", "E2")]["n_params"] == 26
    assert r["floor_mm"] < r["after_mean_mm"] < r["before_mm"]
    assert r["failed"] == 0
