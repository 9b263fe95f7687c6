"""Scenarios are data: the paper's and a DH robot's file through one reader; configs validated early."""

import json
import math

import pytest
import torch

import torchcal as tc

from .conftest import frames_agree


def test_both_layouts_load_through_one_reader():
    puma = tc.load_scenario()
    ur = tc.load_scenario("ur10_marker")
    assert puma.is_puma and not ur.is_puma
    assert puma.chain().n_joints == 6 and ur.chain().n_params == 33  # 6 base + 4 per link (beta for d at parallel axes) + 3 tool
    assert ur.tool == pytest.approx((0.06, 0.0, 0.05))
    assert ur.true_error_std == pytest.approx({"length": 5e-4, "angle": math.radians(0.05)})
    assert ur.joint_noise_std == pytest.approx((math.radians(0.002),) * 6)
    assert "random" in ur.region_names() and "front" in ur.region_names()


def test_trial_t_is_the_same_whatever_the_number_of_trials_for_a_dh_scenario():
    sc = tc.load_scenario("ur10_marker")
    common = dict(meas_region="random", meas_volume=None, eval_regions=("random",), models=("identifiable",), seed=5)
    a = tc.run_campaign(sc, tc.CampaignConfig(trials=2, **common))
    b = tc.run_campaign(sc, tc.CampaignConfig(trials=4, **common))
    # the draws of trials 0-1 to the bit: true robots, plans, seeds, before / floor errors; the
    # calibrated errors to what the solver's stop defines (solved in a batch of 2 or of 4)
    assert torch.equal(a.truth, b.truth[:2]) and torch.equal(a.plan.q, b.plan.q)
    assert all(torch.equal(a.eval_plans[r].q, b.eval_plans[r].q) for r in a.eval_plans)
    assert a.model_params == b.model_params
    frames_agree(a.frame, b.frame[b.frame.trial < 2])


def test_configs_are_checked_against_the_scenario_before_any_work():
    ur = tc.load_scenario("ur10_marker")
    with pytest.raises(ValueError, match=r"'27' is one of the paper's PUMA sets"):
        tc.run_campaign(ur, tc.CampaignConfig(meas_region="random", meas_volume=None, eval_regions=("random",)))
    with pytest.raises(ValueError, match=r"unknown measurement region 'S9'"):
        tc.run_campaign(tc.load_scenario(), tc.CampaignConfig(meas_region="S9"))
    with pytest.raises(ValueError, match="threshold must be a finite condition number"):
        tc.CampaignConfig(threshold=-1)
    with pytest.raises(ValueError, match="threshold must be a finite condition number"):
        tc.CampaignConfig(threshold=float("nan"))
    with pytest.raises(TypeError, match="n_points must be an integer"):
        tc.CampaignConfig(n_points="32")
    with pytest.raises(TypeError, match="models must be a tuple"):
        tc.CampaignConfig(models="27")


def test_a_bad_scenario_file_names_itself(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"name": "x", "robot": {"kind": "dh", "rows": [[0, 0.1, 0, 0]]},\n "tool_mm": [0, 0, 1],}')
    with pytest.raises(ValueError, match=r"bad.json: not valid JSON \(line 2"):
        tc.load_scenario(p)
    p.write_text(json.dumps({"name": "x", "robot": {"kind": "dh", "rows": [[0, 0.1, 0, 0]]},
                             "true_robot": {"errors": {"dq9_mm": 1.0}}}))
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['dq9'\]"):
        tc.load_scenario(p)


def test_pruned1_removes_exactly_one_parameter_and_names_it():
    sc = tc.load_scenario(eq25="y")
    res = tc.run_campaign(sc, tc.CampaignConfig(models=("27", "pruned1"), trials=2, eval_regions=("E2",)))
    gone = set(res.model_params["27"]) - set(res.model_params["pruned1"])
    assert gone == {"dpz5"}  # the literal eq. 25: dpz5 ~ dpzt exactly, the one the SVD rule must drop
    assert torch.isfinite(res.estimates).all()


def test_adding_a_model_or_spelling_out_a_default_never_redraws_the_data():
    sc = tc.load_scenario()
    base = dict(trials=3, eval_regions=("E2",))
    a = tc.run_campaign(sc, tc.CampaignConfig(models=("27",), **base))
    b = tc.run_campaign(sc, tc.CampaignConfig(models=("27", "pruned", "27-dpz3"), threshold=50.0, **base))
    c = tc.run_campaign(sc, tc.CampaignConfig(models=("27",), repeatability=sc.repeatability, **base))
    # the same data to the bit (true robots, plans, evaluation draws: before / floor errors); the
    # 27-parameter fits, solved in a batch of 3 or of 9 problems, to what the solver's stop defines
    for other in (b, c):
        assert torch.equal(a.truth, other.truth) and torch.equal(a.plan.q, other.plan.q)
        assert a.model_params["27"] == other.model_params["27"]
        f = other.frame
        frames_agree(a.frame, f[f.model == "27"])
    assert torch.equal(a.estimates, c.estimates)  # spelling out a default: the same batch, the same numbers


def test_a_scenario_error_names_the_file(tmp_path):
    p = tmp_path / "short_tool.json"
    p.write_text(json.dumps({"name": "x", "robot": {"kind": "dh", "rows": [[0, 0.1, 0.2, 0]]}, "tool_mm": [60, 0]}))
    with pytest.raises(ValueError, match="short_tool.json"):
        tc.load_scenario(p)
