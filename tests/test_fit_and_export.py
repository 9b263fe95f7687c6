"""Issue 20, items 1, 3 and 4: the identifiable set on the tool the user gives, the exact calibrated URDF,
and fits that end by their (noise-scaled) tolerances.

Expected values come from an independent computation: a hand-written least-squares step (numpy), a
plain float64 URDF reader (``tests/zoo_support.PlainFK``, nothing of torchcal), and the reduction of a
model built directly with the given tool.
"""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.zoo_support import PlainFK
from torchcal.builders import export_urdf
from torchcal.calibrate import calibrate, joint_readings
from torchcal.identifiability import identifiable_parameters
from torchcal.measurement_setup import MeasurementSetup
from torchcal.measurements import Measurements
from torchcal.model import CalibrationModel
from torchcal.plan import one_thread
from torchcal.readers import read_ipa, read_mocap
from torchcal.solve import Status, least_squares

DATA = Path(__file__).resolve().parents[1] / "data" / "real"
UR10_DH = DATA / "ipa_ur10" / "ur10_cb3_dh.json"
SERIES_C = DATA / "ipa_ur10" / "Series_C" / "measurements_random_poses.csv"
TIAGO_URDF = DATA / "tiago_mocap" / "tiago_48_hey5.urdf"
TIAGO_TRAIN = DATA / "tiago_mocap" / "qualisys_2021-11-30_static_postures.csv"
DT = torch.float64


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    with one_thread():
        yield


@pytest.fixture(scope="module")
def c1000():
    c = read_ipa(SERIES_C)
    return c.subset(torch.randperm(len(c), generator=torch.Generator().manual_seed(3))[:1000])


@pytest.fixture(scope="module")
def tiago_train():
    return read_mocap(TIAGO_TRAIN)


# ---------------------------------------------------------------------------------------------
# item 4: the noise-level stop
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("chi2, stops", [(0.5e-4, True), (2e-4, False)])
def test_noise_level_stop_is_the_chi2_change_of_the_gauss_newton_step(chi2, stops):
    """A linear problem r = A x - b started at x* + d: numpy says how much chi^2 the full Gauss-Newton step
    changes; the solver must stop before any step exactly when that is below noise_tol."""
    rng = np.random.default_rng(4)
    M, P = 40, 5
    A = rng.normal(size=(M, P)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0])
    b = rng.normal(size=M)
    x_star = np.linalg.lstsq(A, b, rcond=None)[0]
    r_star = A @ x_star - b
    sigma2 = r_star @ r_star / (M - P)
    d = rng.normal(size=P)
    d *= math.sqrt(chi2 * sigma2 / (d @ A.T @ A @ d))  # the GN step from x* + d is -d: chi^2 change = chi2
    x0 = torch.tensor(x_star + d, dtype=DT)[None]
    r0 = A @ (x_star + d) - b
    # the solver's sigma^2 is |r(x0)|^2 / (M - P): the test's target in those terms
    sigma2_0 = r0 @ r0 / (M - P)
    expected_stop = (d @ A.T @ A @ d) / sigma2_0 <= 1e-4
    assert expected_stop == stops
    At, bt = torch.tensor(A, dtype=DT), torch.tensor(b, dtype=DT)
    res = least_squares(lambda x: x @ At.T - bt, x0, ftol=0, xtol=0, gtol=0, noise_tol=1e-4, max_iter=5)
    assert int(res.status[0]) == int(Status.NOISE) and bool(res.success[0])
    assert (int(res.n_iter[0]) == 0) == stops
    if stops:
        assert torch.equal(res.x, x0)  # no step taken
    else:  # where it stopped, the step left changes chi^2 by at most noise_tol (numpy's numbers)
        d_left = res.x[0].numpy() - x_star
        r_left = A @ res.x[0].numpy() - b
        assert (d_left @ A.T @ A @ d_left) / (r_left @ r_left / (M - P)) <= 1e-4


def test_noise_tol_off_keeps_minpack_tests():
    At = torch.eye(3, dtype=DT)
    res = least_squares(lambda x: x @ At.T, torch.ones(1, 3, dtype=DT), max_iter=3)
    assert int(res.status[0]) != int(Status.NOISE)


# ---------------------------------------------------------------------------------------------
# item 4: real fits converge and say so
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("model", ["registration", "offsets", "geometric", "physical"])
def test_real_fits_end_converged_within_30_iterations(model, ur10, c1000, tiago, tiago_train):
    for chain, data in ((ur10, c1000), (tiago, tiago_train)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TIAGo torso reads 0.2 mm past its stated limit
            cal = calibrate(chain, data, model)
        assert cal.success, (data.source, model, cal.fit.solver.messages[0])
        assert int(cal.fit.solver.n_iter[0]) <= 30, (data.source, model, int(cal.fit.solver.n_iter[0]))
        assert not [w for w in cal.warnings if "did not converge" in w]


# ---------------------------------------------------------------------------------------------
# item 1: the identifiable set is chosen on the tool the user gives
# ---------------------------------------------------------------------------------------------

def _simulated_points(chain, tool_true, n, seed, noise=1e-5, pose_seed=None):
    """A tracker 2 m away sees one point on the flange; every joint origin and offset slightly off (the
    robot drawn with ``seed``, the poses and noise with ``pose_seed``, default ``seed``)."""
    g = torch.Generator().manual_seed(seed)
    T_ib = torch.eye(4, dtype=DT)
    c, s = math.cos(0.7), math.sin(0.7)
    T_ib[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=DT)
    T_ib[:3, 3] = torch.tensor([2.0, -0.4, 0.3], dtype=DT)
    truth = CalibrationModel(chain, MeasurementSetup("point", T_ib, tool_true))
    x = torch.zeros(truth.n_params, dtype=DT)
    for i, name in enumerate(truth.names):
        if not name.startswith(("instrument.", "tool.")):
            x[i] = (math.radians(0.05) if truth.param_is_rotation[i] else 5e-4) * torch.randn((), generator=g, dtype=DT)
    lim = chain.limits_tensor()
    if pose_seed is not None:
        g = torch.Generator().manual_seed(pose_seed)
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, chain.n_joints, generator=g, dtype=DT)
    pts = truth.predict(q, x) + noise * torch.randn(n, 1, 3, generator=g, dtype=DT)
    return Measurements(q=q, joint_names=tuple(chain.meta.get("joints") or [f"q{j + 1}" for j in range(chain.n_joints)]),
                        kind="point", points=pts, source=f"simulated seed {seed}")


@pytest.mark.parametrize("offset_mm", [(0.0, 0.0), (0.3, -0.2)])
def test_the_kept_set_is_the_given_tools_whatever_registration_estimates(ur10, offset_mm):
    """A marker given on the last joint's axis (0, 0, 100 mm): registration estimates it 0.5 mm away, from
    noisy data, differently for every data set. The kept set is that of the model built with the given tool
    (computed here directly), the same for two data sets, and the fit converges well conditioned."""
    given = torch.tensor([[offset_mm[0] * 1e-3, offset_mm[1] * 1e-3, 0.1]], dtype=DT)
    true_tool = given + torch.tensor([[4e-4, -3e-4, 2e-4]], dtype=DT)  # the marker is never where one says
    expected = identifiable_parameters(CalibrationModel(ur10, MeasurementSetup("point", torch.eye(4, dtype=DT),
                                                                               given))).kept
    kept = []
    for seed in (1, 2):
        data = _simulated_points(ur10, true_tool, 64, seed)
        cal = calibrate(ur10, data, "geometric", tool=given)
        assert cal.params == expected
        assert cal.success and float(cal.fit.cond_scaled[0]) < 1e4
        kept.append(cal.params)
    assert kept[0] == kept[1]
    if offset_mm == (0.0, 0.0):  # on the axis: the joint-6 rotation columns vanish for the given tool
        registered = calibrate(ur10, _simulated_points(ur10, true_tool, 64, 1), "geometric")
        assert len(registered.params) > len(expected)  # registration's estimate keeps weak columns


def test_tool_given_for_the_wrong_shape_is_refused(ur10):
    data = _simulated_points(ur10, torch.tensor([[0.0, 0.0, 0.1]], dtype=DT), 16, 3)
    with pytest.raises(ValueError, match=r"tool must be 1 point\(s\) \(K, 3\) m in the tip frame"):
        calibrate(ur10, data, "registration", tool=torch.zeros(2, 3, dtype=DT))


# ---------------------------------------------------------------------------------------------
# item 3: the calibrated URDF predicts what the calibrated model predicts
# ---------------------------------------------------------------------------------------------

def _urdf_prediction(out, q_by_joint):
    """What a plain URDF reader predicts: the tool links' origins (and frames) in the instrument frame."""
    inst = PlainFK(out.text, out.instrument_link).T({})  # (1, 4, 4): a fixed link below the base
    frames = [torch.linalg.inv(inst) @ PlainFK(out.text, link).T(q_by_joint) for link in out.tool_links]
    return torch.stack(frames, 1)  # (N, K, 4, 4)


def test_urdf_of_the_ur10_probe_fit_is_the_model(ur10, c1000):
    cal = calibrate(ur10, c1000, "geometric")
    out = export_urdf(cal.model, cal.x)
    assert out.instrument_link == "instrument" and out.tool_links == ("flange_tool",) and out.not_exported == ()
    q = joint_readings(ur10, c1000)[:200]
    T = _urdf_prediction(out, {f"joint{j + 1}": q[:, j] for j in range(6)})[:, 0]  # the DH table names none
    want = cal.model.predict(q, cal.x)
    assert float((T[:, :3, 3] - want[:, :3, 3]).norm(dim=-1).max()) < 1e-9  # m: 1e-6 mm
    assert float((T[:, :3, :3] - want[:, :3, :3]).abs().max()) < 1e-12


def test_urdf_of_the_tiago_marker_body_fit_is_the_model(tiago, tiago_train):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = calibrate(tiago, tiago_train, "physical")
    out = export_urdf(cal.model, cal.x)
    K = tiago_train.points.shape[1]
    assert out.tool_links == tuple(f"wrist_ft_tool_link_marker{k + 1}" for k in range(K))
    assert out.not_exported == ("GravityCompliance",)
    # the URDF holds the geometry: compare with the model without its joint-space term
    geo = cal.model.as_dict(cal.x)
    x_geo = cal.x.clone()
    for n in cal.model.term_names:
        x_geo[cal.model.names.index(n)] = 0.0
    q = joint_readings(tiago, tiago_train)
    got = _urdf_prediction(out, dict(zip(tiago.meta["joints"], q.T)))[..., :3, 3]
    want = cal.model.predict(q, x_geo)
    assert float((got - want).norm(dim=-1).max()) < 1e-9
    assert torch.allclose(cal.tool_points(), got.new_tensor([[geo[f"marker{k + 1}.{a}"] for a in "xyz"]
                                                             for k in range(K)]) + cal.model.setup.tool, rtol=0, atol=1e-15)
    # comments of the source URDF (its licence) are kept
    assert "<!--" in TIAGO_URDF.read_text() and "<!--" in out.text


# ---------------------------------------------------------------------------------------------
# item 6 (calibrate's part): every input read and checked before the fit; RESULT.json kept
# ---------------------------------------------------------------------------------------------

def _cli(capsys, argv):
    from torchcal.cli import main

    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture()
def no_fit(monkeypatch):
    """Fails the test if calibrate's fit starts: the refusal must come before it."""
    import torchcal.calibrate as cal_mod

    def refuse(*a, **k):
        raise AssertionError("the fit started before the inputs were checked")

    monkeypatch.setattr(cal_mod, "calibrate", refuse)


def _ur10_args(tmp_path):
    return ["calibrate", "--robot", f"dh:{UR10_DH}", "--data", f"ipa:{SERIES_C}", "--out", tmp_path / "r.json"]


def test_validation_data_of_another_kind_is_refused_before_the_fit(tmp_path, capsys, no_fit):
    rc, _, err = _cli(capsys, _ur10_args(tmp_path) + ["--validate", f"mocap:{TIAGO_TRAIN}"])
    assert rc == 2 and f"--validate mocap:{TIAGO_TRAIN}: markers data (4 point(s) a sample) cannot validate" in err
    assert not (tmp_path / "r.json").exists()


def test_evaluate_of_another_kind_and_register_on_two_rows_are_refused_before_the_fit(tmp_path, capsys, no_fit):
    from torchcal.readers import write_ipa

    rc, _, err = _cli(capsys, _ur10_args(tmp_path) + ["--evaluate", f"mocap:{TIAGO_TRAIN}"])
    assert rc == 2 and "--evaluate" in err and "cannot evaluate a model calibrated on the pose data" in err
    two = write_ipa(read_ipa(SERIES_C).subset(torch.arange(1)), tmp_path / "one.csv")
    rc, _, err = _cli(capsys, _ur10_args(tmp_path) + ["--evaluate", f"ipa:{two}@register"])
    assert rc == 2 and "1 sample(s) give 6 equations; re-registering the instrument frame (6 parameters)" in err


def test_predict_with_a_missing_file_is_refused_before_the_fit(tmp_path, capsys, no_fit):
    rc, _, err = _cli(capsys, _ur10_args(tmp_path) + ["--predict", tmp_path / "nope.csv",
                                                      "--predict-out", tmp_path / "p.csv"])
    assert rc == 2 and "nope.csv" in err


def test_marker_mm_on_pose_data_is_refused(tmp_path, capsys, no_fit):
    rc, _, err = _cli(capsys, _ur10_args(tmp_path) + ["--marker-mm", "0,0,100"])
    assert rc == 2 and "--marker-mm is the tool point of point data" in err


def test_result_json_is_written_before_an_evaluation_that_fails(tmp_path, capsys, monkeypatch):
    import torchcal.evaluate as ev_mod

    def broken(*a, **k):
        raise RuntimeError("evaluation exploded")

    monkeypatch.setattr(ev_mod, "evaluate", broken)
    three = tmp_path / "few.csv"
    from torchcal.readers import write_ipa

    write_ipa(read_ipa(SERIES_C).subset(torch.arange(300)), three)
    argv = ["calibrate", "--robot", f"dh:{UR10_DH}", "--data", f"ipa:{three}", "--model", "registration",
            "--evaluate", f"ipa:{three}", "--out", tmp_path / "r.json"]
    rc, out, err = _cli(capsys, argv)
    import json

    result = json.loads((tmp_path / "r.json").read_text())
    assert result["success"] and result["evaluations"][0]["error"] == "evaluation exploded"
    assert "evaluation exploded (RESULT.json holds the fit)" in err and rc == 2


def test_validation_data_of_another_robot_get_a_warning(ur10):
    """Same shape, but the points were measured at other joint readings (another robot's file, or its
    rows out of step): the validation error is many times the training residual."""
    tool = torch.tensor([[0.0, 0.05, 0.1]], dtype=DT)
    train = _simulated_points(ur10, tool, 64, 5)
    other = _simulated_points(ur10, tool, 32, 5, pose_seed=6)  # the same robot, other poses
    fake = Measurements(q=other.q, joint_names=other.joint_names, kind="point", points=other.points.roll(1, 0),
                        source="another robot")
    cal = calibrate(ur10, train, "geometric", regularization="cv", validation=fake)
    assert any("another robot" in w and "times worse than the training data" in w for w in cal.warnings)
    fine = calibrate(ur10, train, "geometric", regularization="cv", validation=other)
    assert not any("times worse" in w for w in fine.warnings)


def test_predict_takes_prismatic_joints_in_mm_by_name_and_frames_match_result_json(tmp_path, capsys, tiago,
                                                                                    tiago_train):
    """--predict reads joints as the data readers do (the TIAGo torso in mm, by joint name): the file's
    numbers, converted here by hand, give the API's prediction; RESULT.json's frames are frames()."""
    import json

    q_deg_mm = torch.tensor([[150.0, 10, 20, 30, 40, 50, 60, 70], [300.0, -10, -20, -30, 40, 50, -60, 70]], dtype=DT)
    names = tiago.meta["joints"]
    header = ",".join(f"{n}_mm" if n == "torso_lift_joint" else f"{n}_deg" for n in names)
    (tmp_path / "q.csv").write_text(header + "\n" + "\n".join(",".join(f"{v:g}" for v in row) for row in q_deg_mm.tolist()) + "\n")
    rc, _, err = _cli(capsys, ["calibrate", "--robot", f"urdf:{TIAGO_URDF}", "--tip", "wrist_ft_tool_link",
                               "--data", f"mocap:{TIAGO_TRAIN}", "--model", "offsets", "--out", tmp_path / "r.json",
                               "--predict", tmp_path / "q.csv", "--predict-out", tmp_path / "p.csv"])
    assert rc == 0, err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = calibrate(tiago, tiago_train, "offsets")
    q = q_deg_mm.clone()
    q[:, 0] *= 1e-3
    q[:, 1:] *= math.pi / 180
    want = cal.model.predict(q, cal.x).reshape(2, -1) * 1e3
    got = torch.tensor([[float(v) for v in line.split(",")] for line in (tmp_path / "p.csv").read_text().split()[1:]],
                       dtype=DT)
    assert float((got - want).abs().max()) < 1e-6  # mm, the file's 9 decimals
    result = json.loads((tmp_path / "r.json").read_text())
    fr = cal.frames()
    assert set(result["frames"]) == set(fr) | {"tool"}
    assert torch.allclose(torch.tensor(result["frames"]["instrument_from_base"], dtype=DT), fr["instrument_from_base"],
                          rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["ur5", "panda", "tiago_arm"])
def test_recalibrating_from_the_calibrated_urdf_changes_nothing(name, tmp_path):
    """A user calibrates, later recalibrates starting from the calibrated URDF (its tool link as the tip,
    the calibrated point at its origin): the fit converges at once and predicts what the first did.
    Before the reduction tolerance was 1e-4, the slightly non-parallel axes of such a URDF kept columns
    1e-3 apart and the fits ran to the iteration limit (cond up to 5.7e5)."""
    from tests import zoo_support as zoo
    from torchcal.builders import urdf_chain

    if zoo.erd_robots() is None:
        pytest.skip("example-robot-data is not installed")
    sim = zoo.simulate(zoo.CASE_BY_NAME[name])
    zoo.write_inputs(sim, tmp_path)
    chain = zoo.load_chain(sim)
    first = zoo.api_calibrate(chain, sim.train, sim.marker)
    out = export_urdf(first.model, first.x)
    (tmp_path / "calibrated.urdf").write_text(out.text)
    again_chain = urdf_chain(tmp_path / "calibrated.urdf", out.tool_links[0], tool=None)
    second = zoo.api_calibrate(again_chain, sim.train, torch.zeros(1, 3, dtype=DT))
    assert second.success and int(second.fit.solver.n_iter[0]) <= 5, second.fit.solver.messages[0]
    moved = (zoo.predict(second, sim.q_held) - zoo.predict(first, sim.q_held)).norm(dim=-1)
    assert float(moved.max()) < 1e-6, float(moved.max())  # m: 1 um, a tenth of the 0.01 mm noise


def test_a_subset_keeps_its_commanded_poses_and_writes_them_back(tmp_path):
    """meta['goal'] (one commanded pose per sample) follows a subset, so write_ipa of a subset keeps it."""
    from torchcal.readers import write_ipa

    c = read_ipa(SERIES_C)
    idx = torch.tensor([5, 0, 17])
    sub = c.subset(idx)
    assert torch.equal(sub.meta["goal"], c.meta["goal"][idx])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "leaving the Goal columns out"
        back = read_ipa(write_ipa(sub, tmp_path / "sub.csv"))
    torch.testing.assert_close(back.meta["goal"], sub.meta["goal"], rtol=0, atol=1e-9)


def test_float32_calibration_succeeds_and_agrees_with_float64(ur10, c1000):
    """issue 23 item 6: float32 data give a converged fit (before: 'no step lowered the cost' at float32's
    rounding floor, success False), whose predictions agree with the float64 fit's to what float32 holds:
    eps32 x cond x |p| (the sensitivity of the solution to a relative perturbation of eps32)."""
    q = joint_readings(ur10, c1000)
    a = calibrate(ur10, c1000, "geometric")
    b = calibrate(ur10, c1000.to(torch.float32), "geometric")
    assert b.x.dtype == torch.float32 and b.success, b.fit.solver.messages[0]
    pa, pb = a.model.predict(q, a.x)[..., :3, 3], a.model.predict(q, b.x.double())[..., :3, 3]
    bound = torch.finfo(torch.float32).eps * float(a.fit.cond_scaled[0]) * float(pa.norm(dim=-1).max())
    assert float((pa - pb).norm(dim=-1).max()) < bound


def test_float32_campaign_draws_the_same_and_calibrates_to_what_float32_holds():
    """issue 23 item 7: dtype='float32' identifies in float32 on the same draws (before / floor equal to the
    bit) and moves calibrated errors by less than eps32 x cond x |p| (0.012 mm for the standard scenario)."""
    import torchcal as tc

    sc = tc.load_scenario()
    runs = {dt: tc.run_campaign(sc, tc.CampaignConfig(meas_region="S2", trials=20, models=("27",), dtype=dt))
            for dt in ("float64", "float32")}
    a, b = (runs[d].frame.set_index(["trial", "model", "eval_region", "metric"]).value for d in runs)
    drawn = a.index.get_level_values("metric").str.startswith(("before", "floor"))
    assert (a[drawn] == b[drawn]).all()
    cond = float(runs["float64"].frame.cond_scaled.max())
    bound_mm = torch.finfo(torch.float32).eps * cond * 1.0 * 1e3  # |p| <= 1 m for the PUMA
    assert float((a[~drawn] - b[~drawn]).abs().max()) < bound_mm
    with pytest.raises(ValueError, match="CampaignConfig.dtype"):
        tc.CampaignConfig(dtype="float16")


def test_inputs_on_another_device_are_named_and_models_convert():
    """identify names the argument that sits on another device (the meta device stands in for a GPU);
    Measurements, MeasurementSetup and CalibrationModel convert with .to()."""
    import torchcal as tc

    chain = tc.puma560()
    q = torch.zeros(8, 6, dtype=DT)
    with pytest.raises(TypeError, match=r"measured is on meta but q is on cpu"):
        tc.identify(chain, q, torch.zeros(8, 3, dtype=DT, device="meta"))
    setup = MeasurementSetup("point", torch.eye(4, dtype=DT), torch.tensor([[0.0, 0.0, 0.1]], dtype=DT))
    m = CalibrationModel(chain, setup).to(torch.float32)
    assert m.setup.instrument.dtype == torch.float32 and m.setup.tool.dtype == torch.float32
    data = Measurements(q=q, joint_names=tuple(f"q{j + 1}" for j in range(6)), kind="point",
                        points=torch.zeros(8, 1, 3, dtype=DT)).to(torch.float32)
    assert data.q.dtype == torch.float32 and data.points.dtype == torch.float32


def test_the_iteration_limit_reached_at_the_noise_level_is_convergence():
    """One Levenberg-Marquardt step from 10 SDs away leaves (numpy's numbers) a chi^2 change far below 1e-4:
    at max_iter=1 that is NOISE, not MAX_ITER; without noise_tol it stays MAX_ITER."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(40, 5))
    b = rng.normal(size=40)
    x_star = np.linalg.lstsq(A, b, rcond=None)[0]
    d = rng.normal(size=5)
    r_star = A @ x_star - b
    d *= math.sqrt(100 * (r_star @ r_star / 35) / (d @ A.T @ A @ d))  # chi^2 change 100: 10 SDs
    At, bt = torch.tensor(A, dtype=DT), torch.tensor(b, dtype=DT)
    x0 = torch.tensor(x_star + d, dtype=DT)[None]
    kw = dict(ftol=0, xtol=0, gtol=0, max_iter=1)
    res = least_squares(lambda x: x @ At.T - bt, x0, noise_tol=1e-4, **kw)
    d_left = res.x[0].numpy() - x_star
    r_left = A @ res.x[0].numpy() - b
    assert (d_left @ A.T @ A @ d_left) / (r_left @ r_left / 35) < 1e-4
    assert int(res.status[0]) == int(Status.NOISE) and int(res.n_iter[0]) == 1
    assert int(least_squares(lambda x: x @ At.T - bt, x0, **kw).status[0]) == int(Status.MAX_ITER)


def test_a_given_probe_frame_calibrates_to_the_same_robot_as_the_registered_one(ur10, c1000):
    """tool= for pose data: the file's nominal probe frame as the model's tool, registration's estimate as the
    start of its six errors (intrinsic XYZ angles): the same calibrated predictions as the registered tool."""
    a = calibrate(ur10, c1000, "geometric")
    b = calibrate(ur10, c1000, "geometric", tool=c1000.tool_nominal)
    assert b.success and torch.equal(b.model.setup.tool, c1000.tool_nominal.to(DT))
    pa, pb = a.model.predict(c1000.q, a.x)[..., :3, 3], b.model.predict(c1000.q, b.x)[..., :3, 3]
    assert float((pa - pb).norm(dim=-1).max()) < 1e-9  # m: two parametrisations of one minimum
