"""The thermal link-growth term (torchcal.thermal): a hand-built grown chain, finite differences, recovery of a
known expansion coefficient from simulated data, and its use through calibrate and the command line."""

from dataclasses import replace

import pytest
import torch

from torchcal.calibrate import build_model, calibrate
from torchcal.kinematics import Chain, Link, forward_kinematics, random_configurations
from torchcal.measurement_setup import MeasurementSetup
from torchcal.measurements import Measurements
from torchcal.model import CalibrationModel
from torchcal.terms import ErrorTerm, term_builder
from torchcal.thermal import ThermalGrowth

ALPHA = 2.3e-5  # 1/K, aluminium


def _grown(chain: Chain, factor: float) -> Chain:
    """``chain`` with every length elementary that carries an error parameter scaled by ``factor`` (by hand)."""
    links = []
    for link in chain.links:
        els = tuple(replace(e, nominal=e.nominal * factor)
                    if e.kind in ("tx", "ty", "tz") and e.error is not None and e.joint is None else e
                    for e in link.elementaries)
        links.append(Link(link.name, els))
    return Chain(tuple(links), chain.joint_limits, name=chain.name, meta=chain.meta)


def _model(ur10, kind="point"):
    tool = torch.tensor([[0.01, 0.02, 0.1]], dtype=torch.float64) if kind == "point" else None
    setup = MeasurementSetup(kind, None, tool if kind == "point" else torch.eye(4, dtype=torch.float64))
    return CalibrationModel(ur10, setup, (ThermalGrowth(ur10, reference=20.0),))


def test_a_warm_arm_is_the_arm_with_longer_links(ur10):
    """At T = 20 + dT every DH length of the arm is (1 + alpha dT) times longer, the tool point unchanged (it is not
    part of the arm): the model's prediction equals the forward kinematics of the hand-grown chain."""
    m = _model(ur10)
    q = random_configurations(ur10, 50, torch.Generator().manual_seed(1))
    x = m.vector({"thermal.alpha": ALPHA})
    for dT in (-7.0, 0.0, 12.5):
        pred = m.predict(q, x, {"temperature": torch.full((50,), 20.0 + dT, dtype=torch.float64)})[:, 0]
        T = forward_kinematics(_grown(ur10, 1 + ALPHA * dT), q)
        hand = T[:, :3, :3] @ m.setup.tool[0] + T[:, :3, 3]
        assert float((pred - hand).norm(dim=-1).max()) < 1e-14


@pytest.mark.parametrize("kind", ["point", "pose"])
def test_thermal_column_matches_central_differences(ur10, kind):
    m = _model(ur10, kind)
    q = random_configurations(ur10, 20, torch.Generator().manual_seed(2))[None]
    ctx = {"temperature": 20.0 + 10 * torch.rand(1, 20, generator=torch.Generator().manual_seed(3), dtype=torch.float64)}
    x = m.vector({"thermal.alpha": ALPHA, "da2": 1e-4})[None]
    meas = m.predict(q, x, ctx).detach()
    col = m.names.index("thermal.alpha")
    _, J = m.residual_and_jacobian(q, x, meas, [col, m.names.index("da2")], context=ctx)
    h = 1e-6  # 1/K: moves the point by h * 1.3 m * 10 K = 13 um; the residual is linear in alpha
    xp, xm = x.clone(), x.clone()
    xp[0, col] += h
    xm[0, col] -= h
    fd = (m.residual(q, xp, meas, ctx) - m.residual(q, xm, meas, ctx)) / (2 * h)
    assert float((fd - J[..., 0]).abs().max()) < 1e-7 * float(fd.abs().max())


def test_known_expansion_is_recovered_from_simulated_warm_up(ur10):
    """Noise-free point data of a robot warming up from 18 to 28 deg C, true geometric errors and alpha: calibrate
    with the thermal term recovers alpha (to the solver's tolerance), without it the held-out error is larger."""
    g = torch.Generator().manual_seed(4)
    setup = MeasurementSetup("point", torch.eye(4, dtype=torch.float64), torch.tensor([[0.0, 0.0, 0.1]],
                                                                                         dtype=torch.float64))
    truth_model = build_model(ur10, setup, "geometric", terms=("thermal",), data=None)
    x_true = truth_model.vector({"thermal.alpha": 3e-5, "da2": 2e-4, "dd4": -1.5e-4, "dtheta3": 3e-4})
    N = 400
    q = random_configurations(ur10, N, g)
    temp = 18.0 + 10 * torch.rand(N, generator=g, dtype=torch.float64)
    pts = truth_model.predict(q, x_true, {"temperature": temp})
    data = Measurements(tuple(f"q{j + 1}" for j in range(6)), q, "point", points=pts, temperature=temp)
    train, test = data.subset(range(300)), data.subset(range(300, N))
    with_term = calibrate(ur10, train, "geometric", terms=("thermal",), tool=setup.tool, noise_tol=None)
    without = calibrate(ur10, train, "geometric", tool=setup.tool, noise_tol=None)
    m = with_term.model
    alpha = float(with_term.x[m.names.index("thermal.alpha")])
    assert abs(alpha - 3e-5) < 1e-9  # 1e-9/K moves the point by ~1e-8 m over 10 K: the solver's tolerance
    q_t = test.q

    def err(cal):
        ctx = {"temperature": test.temperature} if cal.model.context_keys else None
        return float((cal.model.predict(q_t, cal.x, ctx)[:, 0] - test.points[:, 0]).norm(dim=-1).max())

    assert err(with_term) < 1e-8 < 1e-6 < err(without)
    assert "thermal.alpha" in with_term.params and m.param_units[m.names.index("thermal.alpha")] == "1/K"


def test_thermal_term_is_an_error_term_registered_by_name(ur10):
    term = term_builder("thermal")(ur10, None)
    assert isinstance(term, ErrorTerm) and term.acts_on == "elementaries" and term.context_keys == ("temperature",)
    per_link = ThermalGrowth(ur10, per_link=True)
    assert len(per_link.names) > 1 and all(n.startswith("thermal.") for n in per_link.names)
    no_temp = Measurements(("q1",), torch.zeros(2, 1, dtype=torch.float64), "point",
                           points=torch.zeros(2, 1, 3, dtype=torch.float64), source="file.csv")
    with pytest.raises(ValueError, match="file.csv.*temperature"):
        term_builder("thermal")(ur10, no_temp)
    with pytest.raises(ValueError, match="registered terms"):
        term_builder("no-such-term")
