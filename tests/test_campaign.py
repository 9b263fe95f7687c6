"""Simulated campaigns: exact recovery without noise, noise statistics, reproducibility, prediction."""

import math

import pytest
import torch

import torchcal as tc
from torchcal.campaign import run_campaign
from torchcal.errors import UnknownParameterError
from torchcal.scenario import CampaignConfig, load_scenario, parse_model
from torchcal.simulate import measure

from .conftest import frames_agree


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


def test_noise_free_campaign_reproduces_the_true_robot(scenario):
    cfg = CampaignConfig(trials=2, models=("27",), joint_noise_std=(0.0,) * 6, repeatability=0.0, eval_regions=("E2",))
    res = run_campaign(scenario, cfg)
    after = res.frame[res.frame.metric == "after_max"].value
    assert float(after.max()) < 1e-6
    assert (res.frame.status > 0).all()


def test_joint_noise_floor_matches_the_noise_model(scenario):
    # floor = |tcp(q + dq) - tcp(q)|; E|.|^2 = trace(J_q S J_q^T), J_q from pytorch-kinematics (independent)
    pk = pytest.importorskip("pytorch_kinematics")
    from importlib import resources

    cfg = CampaignConfig(trials=300, models=("27",), repeatability=0.0, eval_regions=("E2",))
    res = run_campaign(scenario, cfg)
    ep = res.eval_plans["E2"]
    urdf = (resources.files("torchcal") / "data" / "puma560_paper.urdf").read_text()
    pchain = pk.build_serial_chain_from_urdf(urdf, "tool").to(dtype=torch.float64)
    # the true robot's geometry differs from the nominal by ~mm: irrelevant for the joint Jacobian at this level
    Jq = pchain.jacobian(ep.q)[:, :3, :]
    S = torch.diag(torch.tensor(scenario.joint_noise_std, dtype=torch.float64) ** 2)
    C = Jq @ S @ Jq.transpose(1, 2)
    expect_ms = float(torch.diagonal(C, dim1=1, dim2=2).sum(-1).mean()) * 1e6  # mm^2
    # mean square over trials x points; its standard error from Var|x|^2 = 2 tr(C^2)
    se = math.sqrt(float((2 * (C @ C).diagonal(dim1=1, dim2=2).sum(-1)).mean()) * 1e12 / (300 * ep.n))
    floor = res.frame[(res.frame.metric == "floor_mean")].value
    # the per-trial RMS is what the model predicts; recompute it from the tensors for the mean square
    from torchcal.simulate import move

    assert 0.08 < float(floor.mean()) < 0.13  # the paper's ~0.1 mm repeatability
    g = torch.Generator().manual_seed(1)
    dq = torch.randn(300, ep.n, 6, generator=g, dtype=torch.float64) * torch.tensor(scenario.joint_noise_std)
    chain = scenario.chain()
    e = scenario.true_error_vector(chain).expand(300, -1)
    d = (move(chain, ep.q, e, dq) - move(chain, ep.q, e, torch.zeros_like(dq))) * 1e3
    ms = float(d.pow(2).sum(-1).mean())
    assert abs(ms - expect_ms) < 4 * se + 1e-3 * expect_ms


def test_instrument_scatter_has_rms_radius_R(scenario):
    chain = scenario.chain()
    q = torch.zeros(4000, 6, dtype=torch.float64)
    R = 5e-5
    g = torch.Generator().manual_seed(2)
    noise = torch.randn(1, 1, 4000, 3, generator=g, dtype=torch.float64) * (R / math.sqrt(3))
    e = torch.zeros(1, 30, dtype=torch.float64)
    p = measure(chain, q, e, torch.zeros(1, 1, 4000, 6, dtype=torch.float64), noise)
    rms = float((p[0] - tc.tcp_position(chain, q)).norm(dim=-1).pow(2).mean().sqrt())
    assert abs(rms / R - 1) < 0.03


def test_initial_error_on_E2_is_about_15mm(scenario):
    # the scenario scaled its errors to 15.1 mm on one draw of E2's wrist angles; over draws the
    # mean is 16.2 +- 0.6 mm (eq. 25 'z') and 15.5 +- 0.7 mm ('y'): 15.1 +- 2.5 mm is > 3.5 sigma
    res = run_campaign(scenario, CampaignConfig(trials=5, models=("27",), eval_regions=("E2",)))
    before = float(res.frame[res.frame.metric == "before_mean"].value.mean())
    assert abs(before - 15.1) < 2.5


def test_same_seed_same_frame_and_trials_independent_of_batch(scenario):
    cfg = CampaignConfig(trials=6, models=("27", "27-dpz3"), eval_regions=("E1", "E2"))
    a = run_campaign(scenario, cfg).frame
    b = run_campaign(scenario, cfg).frame
    assert a.equals(b)  # the same configuration in the same process: the same arithmetic, to the bit
    # 3 trials instead of 6: the draws of trials 0-2 to the bit, their fits (a batch of 6 problems, not
    # 12) to what the solver's stop defines
    c = run_campaign(scenario, CampaignConfig(trials=3, models=("27", "27-dpz3"), eval_regions=("E1", "E2"))).frame
    frames_agree(a[a.trial < 3], c)


def test_predicted_covariance_matches_monte_carlo(scenario):
    res = run_campaign(scenario, CampaignConfig(trials=400, models=("27",), eval_regions=("E2",)))
    p = res.prediction[res.prediction.kind == "param_sd"]
    ratio = p.observed / p.predicted
    # SD estimated from 400 draws: relative standard error 1/sqrt(2 * 399) = 3.5 %; allow 4 sigma
    # per parameter, and the mean ratio within 2 % (first-order prediction at the nominal model)
    assert float((ratio - 1).abs().max()) < 4 * 0.035 + 0.02
    assert abs(float(ratio.mean()) - 1) < 0.03
    rms = res.prediction[res.prediction.kind == "rms_mm"]
    assert abs(float(rms.observed.iloc[0] / rms.predicted.iloc[0]) - 1) < 0.05


def test_bad_configurations_are_clear_errors(scenario):
    with pytest.raises(ValueError, match="27 parameters but 8 points give 24 equations"):
        CampaignConfig(n_points=8, models=("27",))
    with pytest.raises(ValueError, match="repeatability must be >= 0"):
        CampaignConfig(repeatability=-1.0)
    with pytest.raises(ValueError, match="joint_noise_std"):
        CampaignConfig(joint_noise_std=(0.1, -0.1, 0, 0, 0, 0))
    with pytest.raises(UnknownParameterError, match="dq9"):
        parse_model("27-dq9")
    with pytest.raises(ValueError, match="pose"):
        CampaignConfig(models=("30",))
    with pytest.raises(ValueError, match="unknown measurement region 'S7'"):
        run_campaign(scenario, CampaignConfig(meas_region="S7", trials=1))
    assert parse_model("27-dpz3") == tuple(n for n in tc.puma560_params("position") if n != "dpz3")
