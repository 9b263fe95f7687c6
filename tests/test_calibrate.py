"""End-to-end tests of ``torchcal.calibrate`` / ``torchcal.evaluate`` and the ``calibrate`` CLI.

Expected values come from the problem statement (simulated ground truth composed here by hand,
published accuracy targets of the real data sets), never from the code under test.
"""

import json
import math
import warnings
from pathlib import Path

import pytest
import torch

from torchcal.calibrate import calibrate
from torchcal.evaluate import evaluate
from torchcal.kinematics import forward_kinematics
from torchcal.measurements import Measurements
from torchcal.plan import one_thread
from torchcal.readers import read_ipa, read_mocap, write_ipa, write_mocap
from torchcal.readers.ipa import UR10_JOINTS
from torchcal.readers.mocap import TIAGO_JOINTS

DATA = Path(__file__).resolve().parents[1] / "data" / "real"
UR10_DH = DATA / "ipa_ur10" / "ur10_cb3_dh.json"
SERIES_B = DATA / "ipa_ur10" / "Series_B" / "measurements_joint_configurations.csv"
SERIES_C = DATA / "ipa_ur10" / "Series_C" / "measurements_random_poses.csv"
TIAGO = DATA / "tiago_mocap"
TIAGO_URDF = TIAGO / "tiago_48_hey5.urdf"
TIAGO_TRAIN = TIAGO / "qualisys_2021-11-30_static_postures.csv"
TIAGO_VALID = TIAGO / "qualisys_2021-11-26_static_postures.csv"
DT = torch.float64


# ---------------------------------------------------------------------------------------------
# hand-written geometry (independent of torchcal's own frame code)
# ---------------------------------------------------------------------------------------------

def rodrigues(axis, angle_deg):
    k = torch.tensor(axis, dtype=DT)
    k = k / k.norm()
    K = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=DT)
    a = math.radians(angle_deg)
    return torch.eye(3, dtype=DT) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def frame(R, p):
    T = torch.eye(4, dtype=DT)
    T[:3, :3] = R
    T[:3, 3] = torch.as_tensor(p, dtype=DT)
    return T


def angle_between(Ra, Rb):
    """Rotation angle of Ra^T Rb, rad, ``(N,)``."""
    D = Ra.transpose(-1, -2) @ Rb
    return torch.arccos(((D.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))


def draw_errors(chain, seed, length=0.3e-3, angle=math.radians(0.03)):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(chain.n_params, generator=g, dtype=DT)
    scale = torch.tensor([angle if r else length for r in chain.param_is_rotation], dtype=DT)
    return z * scale


def random_q(limits, n, seed):
    g = torch.Generator().manual_seed(seed)
    lo, hi = limits[:, 0], limits[:, 1]
    return lo + (hi - lo) * torch.rand(n, limits.shape[0], generator=g, dtype=DT)


def chain_errors_of(cal, chain):
    """The chain's error vector read from the calibration's named parameters."""
    d = cal.model.as_dict(cal.x)
    return chain.errors_from_dict({n: d[n] for n in chain.error_names})


# ---------------------------------------------------------------------------------------------
# shared data
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small problems: one intra-op thread is as fast and does not collapse when the cores are shared."""
    with one_thread():
        yield


@pytest.fixture(scope="module")
def series_c():
    return read_ipa(SERIES_C)


@pytest.fixture(scope="module")
def series_b():
    return read_ipa(SERIES_B)


@pytest.fixture(scope="module")
def c_subsets(series_c):
    perm = torch.randperm(len(series_c), generator=torch.Generator().manual_seed(7))
    return series_c.subset(perm[:300]), series_c.subset(perm[300:500])


@pytest.fixture(scope="module")
def c_offsets_cal(ur10, c_subsets):
    return calibrate(ur10, c_subsets[0], "offsets")


@pytest.fixture(scope="module")
def tiago_data():
    return read_mocap(TIAGO_TRAIN), read_mocap(TIAGO_VALID)


# ---------------------------------------------------------------------------------------------
# 1. recovery of a known calibration from simulated files
# ---------------------------------------------------------------------------------------------

UR10_T_IB = frame(rodrigues([0.3, -0.5, 0.8], 150.0), [2.1, -2.4, 1.3])            # ~3.47 m away
UR10_PROBE = frame(rodrigues([1.0, 2.0, 0.5], 3.0), [0.002, -0.0015, 0.093])       # ~93 mm along flange z


def _ur10_probe_poses(chain, q, e_true):
    return UR10_T_IB @ forward_kinematics(chain, q, e_true) @ UR10_PROBE


def test_ur10_pose_recovery_from_simulated_ipa_files(ur10, tmp_path):
    e_true = draw_errors(ur10, seed=11)
    lim = ur10.limits_tensor()
    q_tr, q_ev, q_new = random_q(lim, 80, 1), random_q(lim, 40, 2), random_q(lim, 50, 3)
    # nominal probe frame off by 10 mm and 5 deg: the registration must find the real one
    tool_nominal = UR10_PROBE @ frame(rodrigues([0.0, 1.0, 1.0], 5.0), [0.01, 0.0, 0.0])
    files = []
    for name, q in (("train", q_tr), ("eval", q_ev)):
        (tmp_path / name).mkdir()
        meas = Measurements(UR10_JOINTS, q, "pose", poses=_ur10_probe_poses(ur10, q, e_true),
                            tool_nominal=tool_nominal)
        files.append(write_ipa(meas, tmp_path / name / "measurements.csv"))
    train, ev = read_ipa(files[0]), read_ipa(files[1])
    assert torch.allclose(train.tool_nominal, tool_nominal, atol=1e-12)

    cal = calibrate(ur10, train, "geometric")
    assert cal.success
    pred = cal.model.predict(q_new, cal.x)
    true = _ur10_probe_poses(ur10, q_new, e_true)
    assert float((pred[:, :3, 3] - true[:, :3, 3]).norm(dim=-1).max()) < 1e-6
    assert float(angle_between(pred[:, :3, :3], true[:, :3, :3]).max()) < 1e-6
    s = evaluate(cal, ev).summary()
    assert s["n"] == 40 and s["position_mean_mm"] < 1e-3 and s["rotation_mean_deg"] < 1e-4


TIAGO_T_IB = frame(rodrigues([-0.4, 0.7, 0.2], 120.0), [1.5, 0.8, -0.6])
TIAGO_MARKERS = torch.tensor([[0.05, 0.02, 0.06], [-0.03, 0.09, 0.04], [0.02, -0.11, 0.08],
                              [0.10, 0.05, 0.03]], dtype=DT)                       # 50..150 mm from the tip


def _tiago_points(chain, q, e_true):
    F = TIAGO_T_IB @ forward_kinematics(chain, q, e_true)
    return (F[:, None, :3, :3] @ TIAGO_MARKERS[None, :, :, None])[..., 0] + F[:, None, :3, 3]


def test_tiago_marker_body_recovery_from_simulated_mocap_files(tiago, tmp_path):
    assert tuple(tiago.meta["joints"]) == TIAGO_JOINTS
    norms = TIAGO_MARKERS.norm(dim=-1)
    assert bool(((norms > 0.05) & (norms < 0.15)).all())
    e_true = draw_errors(tiago, seed=5)
    lim = tiago.limits_tensor()
    q_tr, q_ev, q_new = random_q(lim, 60, 4), random_q(lim, 30, 5), random_q(lim, 40, 6)
    files = []
    for name, q in (("train", q_tr), ("eval", q_ev)):
        meas = Measurements(TIAGO_JOINTS, q, "markers", points=_tiago_points(tiago, q, e_true))
        files.append(write_mocap(meas, tmp_path / f"{name}.csv"))
    train, ev = read_mocap(files[0]), read_mocap(files[1])
    assert train.points.shape == (60, 4, 3)

    cal = calibrate(tiago, train, "geometric")
    assert cal.success
    pred = cal.model.predict(q_new, cal.x)
    assert pred.shape == (40, 4, 3)
    assert float((pred - _tiago_points(tiago, q_new, e_true)).norm(dim=-1).max()) < 1e-6
    s = evaluate(cal, ev).summary()
    assert s["n"] == 30 and s["position_mean_mm"] < 1e-3 and "rotation_mean_deg" not in s


# ---------------------------------------------------------------------------------------------
# 2. held-out evaluation against a direct computation
# ---------------------------------------------------------------------------------------------

def test_evaluate_matches_hand_composed_prediction_on_series_b(ur10, c_offsets_cal, series_b):
    cal = c_offsets_cal
    fr = cal.frames()
    assert set(fr) == {"instrument_from_base", "tool"}  # the keys of RESULT.json's frames
    e = chain_errors_of(cal, ur10)
    q = series_b.q                                   # UR10 joints in the chain's order
    T = fr["instrument_from_base"] @ forward_kinematics(ur10, q, e) @ fr["tool"]
    my_pos = (T[:, :3, 3] - series_b.poses[:, :3, 3]).norm(dim=-1)
    my_rot = angle_between(T[:, :3, :3], series_b.poses[:, :3, :3])

    ev = evaluate(cal, series_b)
    assert not ev.reregistered and ev.n == len(series_b) == 1495
    assert ev.position_error.shape == (1495, 1)
    for i in (0, 1, 17, 500, 1494):                   # a few rows by hand ...
        assert abs(float(ev.position_error[i, 0]) - float(my_pos[i])) < 1e-9
    assert torch.allclose(ev.position_error[:, 0], my_pos, rtol=0, atol=1e-9)  # ... and all of them
    assert torch.allclose(ev.rotation_error, my_rot, rtol=0, atol=1e-9)

    s = ev.summary()
    assert set(s) == {"path", "n", "reregistered", "position_mean_mm", "position_rms_mm", "position_max_mm",
                      "rotation_mean_deg", "rotation_max_deg"}
    assert s["path"] == str(SERIES_B) and s["n"] == 1495 and s["reregistered"] is False
    assert s["position_mean_mm"] == pytest.approx(float(my_pos.mean()) * 1000, abs=1e-9)
    assert s["position_rms_mm"] == pytest.approx(float(my_pos.pow(2).mean().sqrt()) * 1000, abs=1e-9)
    assert s["position_max_mm"] == pytest.approx(float(my_pos.max()) * 1000, abs=1e-9)
    assert s["rotation_mean_deg"] == pytest.approx(math.degrees(float(my_rot.mean())), abs=1e-9)
    assert s["rotation_max_deg"] == pytest.approx(math.degrees(float(my_rot.max())), abs=1e-9)
    assert 0.1 < s["position_mean_mm"] < 5.0        # a calibrated UR10: sub-mm to mm, not m


def test_evaluate_markers_matches_hand_composition_and_has_no_rotation(tiago, tiago_data):
    tr, va = tiago_data
    cal = calibrate(tiago, tr, "registration")
    fr = cal.frames()
    assert "instrument_from_base" in fr
    d = cal.model.as_dict(cal.x)
    markers = cal.model.setup.tool + torch.tensor(
        [[d[f"marker{k + 1}.{a}"] for a in "xyz"] for k in range(4)], dtype=DT)
    F = fr["instrument_from_base"] @ forward_kinematics(tiago, va.joints_for(TIAGO_JOINTS), chain_errors_of(cal, tiago))
    pred = (F[:, None, :3, :3] @ markers[None, :, :, None])[..., 0] + F[:, None, :3, 3]
    mine = (pred - va.points).norm(dim=-1)
    ev = evaluate(cal, va)
    assert ev.rotation_error is None and ev.position_error.shape == (62, 4)
    assert torch.allclose(ev.position_error, mine, rtol=0, atol=1e-9)
    s, s0 = ev.summary(), ev.summary(point=0)
    assert "rotation_mean_deg" not in s and "rotation_max_deg" not in s
    assert s["position_mean_mm"] == pytest.approx(float(mine.mean()) * 1000, abs=1e-9)
    assert s0["position_rms_mm"] == pytest.approx(float(mine[:, 0].pow(2).mean().sqrt()) * 1000, abs=1e-9)
    assert s0["position_max_mm"] == pytest.approx(float(mine[:, 0].max()) * 1000, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# 3. re-registration of a moved instrument
# ---------------------------------------------------------------------------------------------

def test_reregister_undoes_a_moved_instrument(c_offsets_cal, c_subsets):
    cal = c_offsets_cal
    ev_data = c_subsets[1]
    M = frame(rodrigues([0.2, 0.9, -0.4], 30.0), [1.0, 0.0, 0.0])
    moved = Measurements(ev_data.joint_names, ev_data.q, "pose", poses=M @ ev_data.poses, rows=ev_data.rows,
                         source="moved")
    still = evaluate(cal, ev_data, reregister=True)
    again = evaluate(cal, moved, reregister=True)
    assert again.reregistered and still.reregistered
    assert abs(again.summary()["position_mean_mm"] - still.summary()["position_mean_mm"]) < 1e-4
    assert torch.allclose(again.position_error, still.position_error, rtol=0, atol=1e-7)
    assert torch.allclose(again.rotation_error, still.rotation_error, rtol=0, atol=1e-7)
    # a re-registration on the instrument's own placement changes little
    plain = evaluate(cal, ev_data).summary()["position_mean_mm"]
    assert abs(still.summary()["position_mean_mm"] - plain) < 0.2
    assert evaluate(cal, moved).summary()["position_mean_mm"] > 100.0


# ---------------------------------------------------------------------------------------------
# 4. real UR10 accuracy targets
# ---------------------------------------------------------------------------------------------

def test_ur10_series_c_half_split_geometric_and_registration(ur10, series_c):
    perm = torch.randperm(len(series_c), generator=torch.Generator().manual_seed(0))
    h = len(series_c) // 2
    train, test = series_c.subset(perm[:h]), series_c.subset(perm[h:])
    geo = evaluate(calibrate(ur10, train, "geometric"), test).summary()
    assert geo["position_mean_mm"] <= 0.45          # issue target (independent SciPy fit: 0.445)
    reg = evaluate(calibrate(ur10, train, "registration"), test).summary()
    assert 0.8 <= reg["position_mean_mm"] <= 1.0      # data sheet: 0.90


def test_ur10_physical_on_series_c_predicts_series_b(ur10, series_c, series_b):
    s = evaluate(calibrate(ur10, series_c, "physical"), series_b).summary()
    assert s["n"] == 1495 and s["position_mean_mm"] <= 0.70


# ---------------------------------------------------------------------------------------------
# 5. TIAGo against FIGAROH
# ---------------------------------------------------------------------------------------------

def _bl_rmse_mm(ev):
    return float(ev.position_error[:, 0].pow(2).mean().sqrt()) * 1000


def test_tiago_geometric_cv_and_registration_against_figaroh(tiago, tiago_data):
    tr, va = tiago_data
    geo = calibrate(tiago, tr, "geometric", regularization="cv", validation=va)
    assert _bl_rmse_mm(evaluate(geo, va)) <= 3.07                      # FIGAROH full model
    reg = calibrate(tiago, tr, "registration")
    assert abs(_bl_rmse_mm(evaluate(reg, va)) - 4.87) <= 0.2 * 4.87    # FIGAROH: 4.87 mm


# ---------------------------------------------------------------------------------------------
# 6. outliers, degrees of freedom, CLI
# ---------------------------------------------------------------------------------------------

def _point_data(chain, n, seed, marker=(0.01, -0.02, 0.12), rows=None, noise=0.0):
    q = random_q(chain.limits_tensor(), n, seed)
    F = UR10_T_IB @ forward_kinematics(chain, q, draw_errors(chain, seed + 100))
    p = F[:, :3, :3] @ torch.tensor(marker, dtype=DT) + F[:, :3, 3]
    if noise:
        p = p + noise * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed + 200), dtype=DT)
    return q, p


def test_outlier_row_is_named_by_its_source_row(ur10):
    q, p = _point_data(ur10, 60, seed=21, noise=2e-5)
    p[23] += torch.tensor([0.03, -0.04, 0.0], dtype=DT)  # 50 mm
    rows = tuple(range(101, 161))
    data = Measurements(tuple(f"j{i}" for i in range(6)), q, "point", points=p[:, None, :], rows=rows,
                        source="sim")
    cal = calibrate(ur10, data, "geometric")
    assert cal.outliers == (124,)


def test_as_many_equations_as_parameters_leaves_no_dof(ur10):
    q, p = _point_data(ur10, 3, seed=31)
    data = Measurements(tuple(f"j{i}" for i in range(6)), q, "point", points=p[:, None, :])
    cal = calibrate(ur10, data, "registration")  # instrument (6) + tool point (3) = 9 = 3 samples x 3
    assert len(cal.params) == 9
    assert cal.dof == 0


def test_cli_refuses_missing_out_folder_before_computing(tmp_path, capsys, monkeypatch):
    import torchcal.calibrate as cal_mod
    from torchcal.cli import main

    def no_fit(*a, **k):
        raise AssertionError("the fit started before the output folder was checked")

    monkeypatch.setattr(cal_mod, "calibrate", no_fit)
    rc = main(["calibrate", "--robot", f"dh:{UR10_DH}", "--data", f"ipa:{SERIES_C}",
               "--out", str(tmp_path / "missing" / "r.json")])
    assert rc == 2
    assert "--out" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()


def _write_subset(data, idx, folder):
    folder.mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # what the subset does not carry is left out
        return write_ipa(data.subset(idx), folder / "measurements.csv")


def test_cli_calibrate_writes_result_json(ur10, series_c, tmp_path, capsys):
    from torchcal.cli import main

    perm = torch.randperm(len(series_c), generator=torch.Generator().manual_seed(3))
    train = _write_subset(series_c, perm[:300], tmp_path / "train")
    held = _write_subset(series_c, perm[300:450], tmp_path / "held")
    out = tmp_path / "r.json"
    rc = main(["calibrate", "--robot", f"dh:{UR10_DH}", "--model", "registration", "--data", f"ipa:{train}",
               "--evaluate", f"ipa:{held}", "--evaluate", f"ipa:{held}@register", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    r = json.loads(out.read_text())
    assert r["model"] == "registration" and r["n_params"] == 12      # instrument 6 + probe frame 6
    T_ib = torch.tensor(r["frames"]["instrument_from_base"], dtype=DT)
    tool = torch.tensor(r["frames"]["tool"], dtype=DT)
    for T in (T_ib, tool):
        assert T.shape == (4, 4)
        assert torch.allclose(T[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=DT))
        assert torch.allclose(T[:3, :3] @ T[:3, :3].T, torch.eye(3, dtype=DT), atol=1e-9)
    assert 0.05 < float(tool[:3, 3].norm()) < 0.2                      # ~0.1 m probe, in m
    # registration only: the chain stays nominal, so the file's frames alone predict the probe
    held_data = read_ipa(held)
    P = (T_ib @ forward_kinematics(ur10, held_data.q) @ tool)[:, :3, 3]
    mine = (P - held_data.poses[:, :3, 3]).norm(dim=-1) * 1000
    e0, e1 = r["evaluations"]
    keys = {"path", "n", "reregistered", "position_mean_mm", "position_rms_mm", "position_max_mm",
            "rotation_mean_deg"}
    assert keys <= set(e0) and keys <= set(e1)
    assert e0["path"] == str(held) and e0["n"] == 150 and e0["reregistered"] is False
    assert e1["path"] == str(held) and e1["n"] == 150 and e1["reregistered"] is True
    assert e0["position_mean_mm"] == pytest.approx(float(mine.mean()), abs=1e-6)
    assert e0["position_rms_mm"] == pytest.approx(float(mine.pow(2).mean().sqrt()), abs=1e-6)
    assert e0["position_max_mm"] == pytest.approx(float(mine.max()), abs=1e-6)
    assert 0.5 < e0["position_mean_mm"] < 1.5 and 0.5 < e1["position_mean_mm"] < 1.5


# ---------------------------------------------------------------------------------------------
# batched and memoised paths equal the plain ones
# ---------------------------------------------------------------------------------------------

def test_batched_residual_report_equals_one_problem_at_a_time(tiago, tiago_data):
    from torchcal.calibrate import (_batched_residual_report, build_model, joint_readings, measured_tensor, register,
                                    residual_report)

    train = tiago_data[0]
    q = joint_readings(tiago, train)
    m = build_model(tiago, register(tiago, train, q), "geometric")
    meas = measured_tensor(train)
    g = torch.Generator().manual_seed(3)
    x = torch.randn(5, m.n_params, generator=g, dtype=DT) * 1e-3
    idx = torch.stack([torch.randperm(len(train), generator=g)[:20] for _ in range(5)])  # (5, 20) sample sets
    batched = _batched_residual_report(m, q[idx], x, meas[idx])
    for b in range(5):  # one problem's rows are the same sums in another batch layout: to rounding of the points
        torch.testing.assert_close(batched[b], residual_report(m, q[idx[b]], x[b], meas[idx[b]]), rtol=0,
                                   atol=1000 * torch.finfo(DT).eps * float(meas.abs().max()))


def test_reduction_memo_returns_the_plain_reduction_and_tells_setups_apart(ur10, c_subsets):
    from dataclasses import replace

    from torchcal.calibrate import build_model, register
    from torchcal.identifiability import reduction_of
    from torchcal.identifiability import identifiable_parameters

    setup = register(ur10, c_subsets[0])
    red = reduction_of(build_model(ur10, setup, "physical"))
    assert red == identifiable_parameters(build_model(ur10, setup, "physical"))
    assert reduction_of(build_model(ur10, setup, "physical")) is red  # an equal model built anew: memo hit
    moved = replace(setup, rotation_weight=setup.rotation_weight * 2)
    other = reduction_of(build_model(ur10, moved, "physical"))
    assert other is not red and other == identifiable_parameters(build_model(ur10, moved, "physical"))
    assert reduction_of(build_model(ur10, setup, "geometric")) is not red  # other terms, other key
