"""One device policy: every allocation follows its inputs. With the default device set to ``meta`` (a device
with no data, standing in for an accelerator that CPU inputs must never touch) identify and calibrate run on
CPU inputs and give what they give with the default device left alone: an allocation that did not follow its
inputs would land on ``meta`` and fail, or mix devices."""

from pathlib import Path

import torch

import torchcal as tc
from torchcal.builders import urdf_chain
from torchcal.calibrate import calibrate
from torchcal.identifiability import random_joint_configurations
from torchcal.readers import read_measurements
from torchcal.readers.mukca import read_mukca, select_placements

REAL = Path(__file__).resolve().parents[1] / "data" / "real"


def _agree_on_the_meta_default(cases: dict) -> None:
    """Each of ``cases`` (name -> a call returning a tensor) gives on CPU inputs, with the default device set to
    ``meta``, what it gave with the default device left alone (restored after)."""
    expected = {name: fn() for name, fn in cases.items()}
    torch.set_default_device("meta")
    try:
        for name, fn in cases.items():
            got = fn()
            assert got.device.type == "cpu", name
            torch.testing.assert_close(got, expected[name], rtol=1e-12, atol=1e-15, msg=name)
    finally:
        torch.set_default_device(None)


def _cases(chain, ur10, tiago):
    q = random_joint_configurations(chain, 40, torch.Generator().manual_seed(0))
    x = torch.zeros(len(chain.error_names), dtype=torch.float64)
    x[3] = 1e-3
    meas = tc.tcp_position(chain, q, x)[None]
    c = read_measurements(f"ipa:{REAL / 'ipa_ur10' / 'Series_C' / 'measurements_random_poses.csv'}")
    c200, c80 = c.subset(list(range(200))), c.subset(list(range(80)))
    mocap = read_measurements(f"mocap:{REAL / 'tiago_mocap' / 'qualisys_2021-11-30_static_postures.csv'}")
    cases = {
        "identify, PUMA point data": lambda: tc.identify(tc.CalibrationModel(chain), q, meas,
                                                         tc.puma560_params("position")).errors,
        "calibrate geometric, UR10 pose data": lambda: calibrate(ur10, c200, "geometric").x,
        "calibrate physical, UR10 pose data": lambda: calibrate(ur10, c200, "physical").x,
        "calibrate geometric, TIAGo marker body": lambda: calibrate(tiago, mocap, "geometric", check_readings=False).x,
        "calibrate hybrid, UR10 pose data": lambda: calibrate(ur10, c80, "hybrid").x,
    }
    return cases


def test_identify_and_calibrate_follow_their_inputs_device(chain, ur10, tiago):
    _agree_on_the_meta_default(_cases(chain, ur10, tiago))


def test_fixed_point_calibration_follows_its_inputs_device():
    panda = urdf_chain(REAL / "mukca" / "urdf" / "panda.urdf", "ball_link", base="panda_link0")
    data = select_placements(read_mukca(REAL / "mukca" / "data" / "panda_3"), ("frontcenter", "backleft", "backright"))
    _agree_on_the_meta_default({"calibrate, MUKCa fixed points": lambda: calibrate(panda, data, "geometric").x})


def test_campaign_design_and_simulation_follow_their_inputs_device(chain):
    """A campaign (no input tensors: its plan and draws are made on the CPU), pose design and simulation on CPU
    inputs give with the meta default device what they give without."""
    from torchcal.campaign import CampaignConfig, run_campaign
    from torchcal.design import select_poses
    from torchcal.scenario import load_scenario
    from torchcal.simulate import simulate

    scenario = load_scenario()  # an object of its own: the tests' shared scenario keeps its caches untouched
    cand = random_joint_configurations(chain, 200, torch.Generator().manual_seed(0))
    test_q = random_joint_configurations(chain, 40, torch.Generator().manual_seed(1))
    truth = scenario.true_error_vector(chain)
    js = torch.full((6,), 1e-4, dtype=torch.float64)
    config = CampaignConfig(trials=2, n_points=32)
    cases = {
        "campaign": lambda: torch.tensor(run_campaign(scenario, config).frame.value.to_numpy(), device="cpu"),
        "design d": lambda: torch.tensor(select_poses(chain, cand, 16, criterion="d").indices, device="cpu"),
        "design test": lambda: torch.tensor(select_poses(chain, cand, 16, criterion="test", test_q=test_q).indices,
                                            device="cpu"),
        "simulate": lambda: simulate(chain, cand[:30], truth, joint_std=js, trials=3),
    }
    _agree_on_the_meta_default(cases)


def test_a_learned_term_moves_its_tensors():
    """A learned term's .to moves every tensor it holds (the meta device stands in for an accelerator) and leaves
    the original where it was."""
    from torchcal.learned import LearnedJointTerm

    chain = tc.puma560()
    W = [torch.zeros(4, 3, dtype=torch.float64), torch.zeros(3, 3, dtype=torch.float64),
         torch.zeros(3, 6, dtype=torch.float64)]
    b = [torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), torch.zeros(6, dtype=torch.float64)]
    term = LearnedJointTerm(chain, W, b, torch.zeros(4, dtype=torch.float64), torch.ones(4, dtype=torch.float64), 1e-4,
                            lo=torch.zeros(4, dtype=torch.float64), hi=torch.ones(4, dtype=torch.float64))
    on = term.to(device="meta", dtype=torch.float32)
    moved = on.weights + on.biases + (on.mean, on.std, on.lo, on.hi)
    assert all(t.device.type == "meta" and t.dtype == torch.float32 for t in moved)
    assert term.weights[0].device.type == "cpu" and term.weights[0].dtype == torch.float64
