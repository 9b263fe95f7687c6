"""Any serial robot: DH / modified DH / URDF builders, identifiable sets, export, bad URDFs."""

import glob
import json
import math
import os
import sys
from importlib import resources

import pandas as pd
import pytest
import torch

import torchcal as tc
from torchcal.builders import URDFError, dh_chain, export_urdf, urdf_chain
from torchcal.identifiability import identifiable_parameters
from torchcal.cli import main
from torchcal.identifiability import random_joint_configurations

from .conftest import frames_agree

deg = math.radians
PUMA_DH = [(deg(90), 0.67183, 0, deg(90)), (0, 0, 0.4318, 0), (0, 0.14909, 0.02032, deg(-90)),
           (0, 0.43307, 0, deg(90)), (0, 0, 0, deg(-90)), (0, 0, 0, 0)]
PUMA_TOOL = (0.05, 0.0, 0.15625)
UR10_DH = [(0, 0.1273, 0, deg(90)), (0, 0, -0.612, 0), (0, 0, -0.5723, 0), (0, 0.163941, 0, deg(90)),
           (0, 0.1157, 0, deg(-90)), (0, 0.0922, 0, 0)]  # the published UR10 standard DH table
IIWA_DH = [(0, 0.36, 0, deg(-90)), (0, 0, 0, deg(90)), (0, 0.42, 0, deg(90)), (0, 0, 0, deg(-90)),
           (0, 0.4, 0, deg(-90)), (0, 0, 0, deg(90)), (0, 0.126, 0, 0)]  # a 7-joint arm (KUKA iiwa 14)
PUMA_URDF = (resources.files("torchcal") / "data" / "puma560_paper.urdf").read_text()


def _q(chain, n, seed):
    return random_joint_configurations(chain, n, torch.Generator().manual_seed(seed))


def test_puma_from_dh_from_urdf_and_from_the_paper_agree(chain):
    q = _q(chain, 500, 70)
    ref = tc.tcp_position(chain, q)
    dh = dh_chain(PUMA_DH, tool=PUMA_TOOL, limits=chain.joint_limits)
    ur = urdf_chain(PUMA_URDF, "tool", tool=(0, 0, 0))
    assert float((tc.tcp_position(dh, q) - ref).abs().max()) < 1e-12
    assert float((tc.tcp_position(ur, q) - ref).abs().max()) < 1e-12  # float64 numbers, not float32


def test_modified_dh_gives_the_same_arm():
    # Craig's modified DH of the same PUMA: row i holds (theta_i offset, d_i, a_{i-1}, alpha_{i-1})
    mdh = [(deg(90), 0.67183, 0, 0), (0, 0, 0, deg(90)), (0, 0.14909, 0.4318, 0), (0, 0.43307, 0.02032, deg(-90)),
           (0, 0, 0, deg(90)), (0, 0, 0, deg(-90))]
    m = dh_chain(mdh, convention="modified", tool=PUMA_TOOL)
    s = dh_chain(PUMA_DH, tool=PUMA_TOOL)
    q = _q(s, 300, 71)
    assert float((tc.tcp_position(m, q) - tc.tcp_position(s, q)).abs().max()) < 1e-12


@pytest.mark.parametrize("data, expect", [("position", 27), ("pose", 30)])
def test_identifiable_counts_follow_theory_for_the_puma(data, expect):
    # 4 R + 2 P + 6 for pose data of a 6R arm; position data loses the 3 tool orientations
    ur = urdf_chain(PUMA_URDF, "tool", tool=PUMA_TOOL, tool_orientation=data == "pose")
    assert len(identifiable_parameters(ur, data).kept) == expect
    dh = dh_chain(PUMA_DH, tool=PUMA_TOOL, tool_orientation=data == "pose")
    assert len(identifiable_parameters(dh, data).kept) == expect


def test_seven_joint_arm_counts():
    for data, expect in (("position", 4 * 7 + 6 - 3), ("pose", 4 * 7 + 6)):
        ch = dh_chain(IIWA_DH, tool=(0.03, 0.02, 0.1), tool_orientation=data == "pose")
        assert len(identifiable_parameters(ch, data).kept) == expect


def test_ur_type_arm_gets_hayati_beta_and_a_sane_condition():
    ch = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05))
    assert "dbeta2" in ch.error_names and "dbeta3" in ch.error_names and "dd2" not in ch.error_names
    red = identifiable_parameters(ch, "position")
    assert len(red.kept) == 27
    assert {"dbeta2", "dbeta3"} <= set(red.kept)
    assert red.cond < 1e3
    # the dependency groups are named: the joint-1 offset duplicates the base yaw
    assert ("dtheta1", "base.yaw") in red.groups


def test_reduction_is_deterministic_and_dtype_independent():
    ch = urdf_chain(PUMA_URDF, "tool", tool=PUMA_TOOL)
    a = identifiable_parameters(ch, "position")
    b = identifiable_parameters(ch, "position")
    c = identifiable_parameters(ch, "position", dtype=torch.float32)
    assert a == b and a.kept == c.kept


def _pk_points(urdf_text, tip, q, point):
    pk = pytest.importorskip("pytorch_kinematics")
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        pc = pk.build_serial_chain_from_urdf(urdf_text.encode(), tip).to(dtype=torch.float64)
    M = pc.forward_kinematics(q).get_matrix()
    return M[:, :3, :3] @ torch.tensor(point, dtype=torch.float64) + M[:, :3, 3]


@pytest.mark.parametrize("tip", ["tool", "link6"])
def test_export_round_trip_through_pytorch_kinematics(tip):
    # the calibrated tool point is a fixed link below the tip (issue 20 item 3): its origin *is* the
    # measured point, so a reader needs no tool point to remember
    marker = (0.03, -0.02, 0.05)
    ch = urdf_chain(PUMA_URDF, tip, tool=marker)
    g = torch.Generator().manual_seed(72)
    e = 1e-3 * torch.randn(ch.n_params, generator=g, dtype=torch.float64)
    out = export_urdf(ch, e)
    assert out.tool_links == (f"{tip}_tool",) and out.instrument_link is None and out.not_exported == ()
    q = _q(ch, 300, 73)
    got = _pk_points(out.text, out.tool_links[0], q, (0.0, 0.0, 0.0))
    assert float((got - tc.tcp_position(ch, q, e)).abs().max()) < 2e-7  # pk parses in float32
    # read back by torchcal itself: the calibrated model with zero errors, to float64 precision
    back = urdf_chain(out.text, out.tool_links[0], tool=(0.0, 0.0, 0.0))
    assert float((tc.tcp_position(back, q) - tc.tcp_position(ch, q, e)).abs().max()) < 1e-12
    assert back.meta["path"][:-1] == ch.meta["path"]


def test_export_keeps_the_identified_tool_error():
    # bug 4: with only tool errors, the exported URDF must still move the tool point
    ch = urdf_chain(PUMA_URDF, "tool", tool=(0.0, 0.0, 0.1))
    e = torch.zeros(ch.n_params, dtype=torch.float64)
    e[ch.error_names.index("tool.x")] = 7e-4
    out = export_urdf(ch, e)
    q = _q(ch, 20, 5)
    back = urdf_chain(out.text, out.tool_links[0], tool=(0.0, 0.0, 0.0))
    assert float((tc.tcp_position(back, q) - tc.tcp_position(ch, q, e)).norm(dim=-1).max()) < 1e-12
    assert float((tc.tcp_position(back, q) - tc.tcp_position(ch, q)).norm(dim=-1).min()) > 6.9e-4


def test_bad_urdfs_are_clear_errors():
    with pytest.raises(URDFError, match=r"tip link 'hand' is not in the URDF; its links are \["):
        urdf_chain(PUMA_URDF, "hand")
    looped = PUMA_URDF.replace('<child link="link3"/>', '<child link="link2"/>')
    with pytest.raises(URDFError, match="two parent joints"):
        urdf_chain(looped, "tool")
    floating = PUMA_URDF.replace('name="joint4" type="revolute"', 'name="joint4" type="floating"')
    with pytest.raises(URDFError, match="joint 'joint4' is floating"):
        urdf_chain(floating, "tool")
    with pytest.raises(URDFError, match="not valid XML"):
        urdf_chain("<robot><link name='a'>", "a")


def _erd(name):
    hits = [p for p in glob.glob(os.path.join(sys.prefix, "**", name), recursive=True) if "example-robot-data" in p]
    if not hits:
        pytest.skip("example-robot-data is not installed (pip install example-robot-data)")
    return hits[0]


@pytest.mark.parametrize("urdf, tip, n_joints, expect", [("ur10_robot.urdf", "tool0", 6, 27),
                                                          ("ur5_robot.urdf", "tool0", 6, 27),
                                                          ("panda.urdf", "panda_link8", 7, 31)])
def test_real_robot_urdfs(urdf, tip, n_joints, expect):
    ch = urdf_chain(_erd(urdf), tip, tool=(0.06, 0.0, 0.05))  # a marker off the last joint axis
    assert ch.n_joints == n_joints
    red = identifiable_parameters(ch, "position")
    assert len(red.kept) == expect
    pk = pytest.importorskip("pytorch_kinematics")
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        pc = pk.build_serial_chain_from_urdf(open(_erd(urdf)).read().encode(), tip).to(dtype=torch.float64)
    q = _q(ch, 100, 74)
    assert float((pc.forward_kinematics(q).get_matrix()[:, :3, 3] - tc.tcp_position(urdf_chain(_erd(urdf), tip), q))
                 .abs().max()) < 1e-6


def test_ur10_campaign_approaches_the_noise_floor():
    from torchcal.campaign import run_robot_campaign

    ch = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05))
    res = run_robot_campaign(ch, n_points=(32, 64), trials=20)
    s = res.summary().set_index("n_points")
    assert len(res.params) == 27 and bool((res.status > 0).all())
    for n in (32, 64):
        assert s.floor_mm[n] < s.after_mean_mm[n] < 2.5 * s.floor_mm[n] < s.before_mm[n]
    assert s.after_mean_mm[64] < s.after_mean_mm[32]


def test_calibrate_cli_on_a_users_data_file(tmp_path, capsys):
    ch = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05))
    g = torch.Generator().manual_seed(75)
    truth = 5e-4 * torch.randn(ch.n_params, generator=g, dtype=torch.float64)
    q, q_new = _q(ch, 40, 76), _q(ch, 10, 77)
    meas = tc.tcp_position(ch, q, truth)
    table = pd.DataFrame(torch.rad2deg(q).numpy(), columns=[f"q{j + 1}_deg" for j in range(6)])
    table[["x_mm", "y_mm", "z_mm"]] = (meas * 1e3).numpy()
    table["note"] = "extra columns are ignored"
    table.to_csv(tmp_path / "meas.csv", index=False)
    dh_file = tmp_path / "ur10.json"
    dh_file.write_text(json.dumps({"convention": "standard", "rows": UR10_DH}))
    pd.DataFrame(torch.rad2deg(q_new).numpy(), columns=[f"q{j + 1}_deg" for j in range(6)]).to_csv(
        tmp_path / "new.csv", index=False)
    rc = main(["calibrate", "--robot", f"dh:{dh_file}", "--marker-mm", "60,0,50", "--data", str(tmp_path / "meas.csv"),
               "--predict", str(tmp_path / "new.csv"), "--predict-out", str(tmp_path / "pred.csv"),
               "--out", str(tmp_path / "result.json")])
    assert rc == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["n_params"] == 27 and result["rms_residual_mm"] < 1e-6
    assert all("sd" in p for p in result["params"])
    pred = torch.tensor(pd.read_csv(tmp_path / "pred.csv")[["x_mm", "y_mm", "z_mm"]].to_numpy())
    # noise-free data: the identifiable set reproduces the true robot at new poses
    assert float((pred - tc.tcp_position(ch, q_new, truth) * 1e3).abs().max()) < 1e-4


def test_generic_ik_reaches_box_points_for_a_ur_arm():
    from torchcal.plan import Box, box_surface_points, plan_poses_generic

    ch = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05))
    box = Box.from_mm([300, 600, -200, 200, 100, 500], "front")
    pts = box_surface_points(box, 24)
    q = plan_poses_generic(ch, pts, seed=1)
    assert float((tc.tcp_position(ch, q) - pts).norm(dim=-1).max()) < 1e-9
    lim = ch.limits_tensor()
    assert bool(((q >= lim[:, 0]) & (q <= lim[:, 1])).all())
    from torchcal.errors import UnreachableError

    with pytest.raises(UnreachableError, match="cannot be reached"):
        plan_poses_generic(ch, torch.tensor([[5.0, 0.0, 0.0]], dtype=torch.float64), restarts=2, iters=10)


@pytest.mark.parametrize("urdf, tip, n", [("ur5_robot.urdf", "tool0", 6), ("panda.urdf", "panda_link8", 7)])
def test_cli_on_real_urdfs(tmp_path, capsys, urdf, tip, n):
    path = _erd(urdf)
    ch = urdf_chain(path, tip, tool=(0.06, 0.0, 0.05))
    q = _q(ch, 32, 91)
    pd.DataFrame(torch.rad2deg(q).numpy(), columns=[f"q{j + 1}_deg" for j in range(n)]).to_csv(tmp_path / "p.csv",
                                                                                                index=False)
    robot = ["--robot", f"urdf:{path}", "--tip", tip, "--marker-mm", "60,0,50"]
    assert main(["identifiability", *robot, "--data", "position", "--poses", str(tmp_path / "p.csv"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reduction"]["n_identifiable"] == 4 * n + 3 and out["rank"] == 4 * n + 3
    assert main(["campaign", *robot, "--points", "32", "--trials", "4", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"][0]
    assert summary["floor_mm"] < summary["after_mean_mm"] < summary["before_mm"]


def test_robot_campaign_trials_do_not_depend_on_the_number_of_trials(tmp_path):
    # issue 11, bug 2: trials 0-1 moved by 0.17 mm when --trials went from 4 to 2
    from torchcal.cli import main

    path = _erd("ur5_robot.urdf")
    args = ["campaign", "--robot", f"urdf:{path}", "--tip", "tool0", "--marker-mm", "60,0,50", "--points", "32",
            "--seed", "5"]
    assert main(args + ["--trials", "2", "--out", str(tmp_path / "a.csv")]) == 0
    assert main(args + ["--trials", "4", "--out", str(tmp_path / "b.csv")]) == 0
    a, b = pd.read_csv(tmp_path / "a.csv"), pd.read_csv(tmp_path / "b.csv")
    # the draws to the bit (seeds, before / floor errors), the calibrated errors to what the solver's
    # stop defines (batches of 2 and 4 problems; iteration counts may differ)
    frames_agree(a, b[b.trial < 2])


def test_xarm7_with_rounded_angles_reduces_to_4n_plus_3(tmp_path, capsys):
    # issue 11, bug 3: the xArm7 URDF writes rpy="1.5708 0 0"; the reduction kept 34 parameters of rank 31
    from torchcal.cli import main

    path = _erd("xarm7.urdf")
    ch = urdf_chain(path, "link_eef", tool=(0.0, 0.06, 0.05))
    q = _q(ch, 40, 3)
    pd.DataFrame(torch.rad2deg(q).numpy(), columns=[f"q{j + 1}_deg" for j in range(7)]).to_csv(tmp_path / "P.csv",
                                                                                                index=False)
    capsys.readouterr()
    rc = main(["identifiability", "--robot", f"urdf:{path}", "--tip", "link_eef", "--marker-mm=0,60,50",
               "--poses", str(tmp_path / "P.csv"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_params"] == 31 and out["rank"] == 31
    assert out["reduction"]["n_identifiable"] == 31 and out["cond_scaled"] < 1e4
