"""The campaign engine of models with error terms (torchcal.campaign.run_model_campaign): a context-driven term
(thermal growth) simulated and identified, exact recovery without noise, the seed rule, the one schema."""

from __future__ import annotations

import math

import pytest
import torch

from torchcal.builders import dh_chain
from torchcal.campaign import Identification, run_model_campaign
from torchcal.identifiability import identifiable_parameters
from torchcal.kinematics import random_configurations
from torchcal.measurement_setup import MeasurementSetup
from torchcal.model import CalibrationModel
from torchcal.simulate import measure
from torchcal.thermal import ThermalGrowth

d = math.radians
UR10_DH = ((0, 0.1273, 0, d(90)), (0, 0, -0.612, 0), (0, 0, -0.5723, 0), (0, 0.163941, 0, d(90)),
           (0, 0.1157, 0, d(-90)), (0, 0.0922, 0, 0))
ALPHA = 23e-6


@pytest.fixture(scope="module")
def setup():
    chain = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05), name="ur10")
    model = CalibrationModel(chain, MeasurementSetup("point"), (ThermalGrowth(chain, reference=20.0),))
    geometric = identifiable_parameters(chain, "position").kept
    g = torch.Generator().manual_seed(11)
    truth = {n: float(v) for n, v in zip(geometric, (2e-4 * torch.randn(len(geometric), generator=g,
                                                                         dtype=torch.float64)).tolist())}
    x_true = model.vector({**truth, "thermal.alpha": ALPHA})
    q = random_configurations(chain, 40, torch.Generator().manual_seed(1))
    q_eval = random_configurations(chain, 30, torch.Generator().manual_seed(2))
    temps = {"temperature": torch.linspace(20.0, 30.0, 40, dtype=torch.float64)}
    eval_temps = {"temperature": torch.linspace(30.0, 20.0, 30, dtype=torch.float64)}
    idents = (Identification("geometric", geometric), Identification("thermal", geometric + ("thermal.alpha",)))
    return chain, model, x_true, q, q_eval, temps, eval_temps, idents


def _run(setup, trials, **kw):
    chain, model, x_true, q, q_eval, temps, eval_temps, idents = setup
    kw = {"joint_std": torch.full((6,), math.radians(0.002), dtype=torch.float64), "repeatability": 5e-5, **kw}
    return run_model_campaign(model, x_true, q, q_eval, idents, trials=trials, context=temps, eval_context=eval_temps,
                              seed=4, parts=("test",), **kw)


def test_noise_free_campaign_recovers_the_thermal_coefficient_and_the_geometry(setup):
    chain, model, x_true, *_ = setup
    res = _run(setup, 2, joint_std=torch.zeros(6, dtype=torch.float64), repeatability=0.0)
    x = res.fit.x.reshape(2, 2, -1)
    alpha = model.names.index("thermal.alpha")
    # the data are exact: the thermal model fits them to the solver's tolerance (|dx| ~ 1e-10 of |x| ~ 1e-3)
    assert torch.allclose(x[:, 1, alpha], torch.full((2,), ALPHA, dtype=torch.float64), rtol=0, atol=1e-10)
    assert float((x[:, 1] - x_true).abs().max()) < 1e-8
    assert float(res.after[:, 1].max()) < 1e-5  # mm
    # without the term the geometry cannot follow a 10 K span: tens of um at the held-out poses
    assert float(res.after[:, 0].mean()) > 0.01
    assert float(res.floor.abs().max()) < 1e-9


def test_trial_t_draws_the_same_numbers_whatever_the_number_of_trials(setup):
    small, big = _run(setup, 2), _run(setup, 4)
    assert torch.equal(small.measured, big.measured[:2]) and torch.equal(small.actual, big.actual[:2])
    # fitted numbers in another batch shape: to a tolerance far below the 0.04 mm noise floor
    assert torch.allclose(small.after, big.after[:2], rtol=0, atol=1e-9)


def test_the_thermal_term_is_simulated_with_the_temperatures_given(setup):
    chain, model, x_true, q, _, temps, _, _ = setup
    zeros = torch.zeros(1, 1, q.shape[0], 6, dtype=torch.float64), torch.zeros(1, 1, q.shape[0], 3, dtype=torch.float64)
    warm = measure(model, q, x_true[None], *zeros, temps)
    reference = {"temperature": torch.full((q.shape[0],), 20.0, dtype=torch.float64)}
    cold = measure(model, q, x_true[None], *zeros, reference)
    # at the reference temperature the term is zero: the chain alone with the true geometry
    plain = CalibrationModel(chain, MeasurementSetup("point"))
    geometry_only = plain.predict(q, x_true[: plain.n_params])[:, 0]
    assert torch.equal(cold[0], geometry_only)
    grown = (warm[0] - cold[0]).norm(dim=-1)  # grows with T - 20 K: 10 K x 23e-6 / K x ~1 m = ~0.2 mm at the end
    assert float(grown[0]) == 0.0 and 5e-5 < float(grown[-1]) < 5e-4
    with pytest.raises(ValueError, match="temperature"):
        measure(model, q, x_true[None], *zeros)


def test_results_come_in_the_one_long_schema_with_units(setup):
    chain, model, *_ = setup
    frame = _run(setup, 2).frame(model, robot="ur10")
    assert {"robot", "trial", "model", "metric", "value", "unit", "status", "n_iter"} <= set(frame.columns)
    units = frame.groupby("metric").unit.first().to_dict()
    assert units["after_mean"] == "mm" and units["thermal.alpha"] == "1/K"
    # the thermal coefficient appears only for the model that identifies it
    assert set(frame[frame.metric == "thermal.alpha"].model) == {"thermal"}
    assert len(frame[frame.metric == "thermal.alpha"]) == 2


def test_identifications_measure_their_own_poses_with_common_draws(setup):
    """Two identifications of the same poses get the same measurements and estimates; another pose set of the
    same size gets the same draws at other poses (common random numbers); unequal sizes are refused."""
    chain, model, x_true, q, q_eval, temps, eval_temps, idents = setup
    geometric = idents[0].params
    a, b = tuple(range(0, 30)), tuple(range(10, 40))
    res = run_model_campaign(model, x_true, q, q_eval, [Identification("a", geometric + ("thermal.alpha",), poses=a),
                                                        Identification("a again", geometric + ("thermal.alpha",),
                                                                       poses=a),
                                                        Identification("b", geometric + ("thermal.alpha",), poses=b)],
                             trials=2, joint_std=torch.zeros(6, dtype=torch.float64), repeatability=5e-5,
                             context=temps, eval_context=eval_temps, seed=4, parts=("poses",))
    assert torch.equal(res.measured[:, 0], res.measured[:, 1])
    assert torch.equal(res.fit.x.reshape(2, 3, -1)[:, 0], res.fit.x.reshape(2, 3, -1)[:, 1])
    def exact(poses):
        return model.predict(q[list(poses)], x_true, {"temperature": temps["temperature"][list(poses)]})[:, 0]

    noise_a, noise_b = res.measured[:, 0] - exact(a), res.measured[:, 2] - exact(b)
    assert torch.allclose(noise_a, noise_b, rtol=0, atol=1e-15)  # the same instrument draws, at other poses
    assert float(noise_a.norm(dim=-1).mean()) > 1e-5  # and they are noise (R = 0.05 mm)
    with pytest.raises(ValueError, match="as many poses"):
        run_model_campaign(model, x_true, q, q_eval, [Identification("a", geometric, poses=a),
                                                      Identification("short", geometric, poses=a[:5])],
                           trials=1, joint_std=torch.zeros(6, dtype=torch.float64), repeatability=5e-5,
                           context=temps, eval_context=eval_temps)


def test_the_engine_refuses_what_it_cannot_simulate(setup):
    """Point models and one context value per pose only: a marker body, or a context per trial, is refused by name."""
    chain, model, x_true, q, q_eval, temps, eval_temps, idents = setup
    kw = dict(trials=2, joint_std=torch.zeros(6, dtype=torch.float64), repeatability=5e-5)
    markers = CalibrationModel(chain, MeasurementSetup("markers", tool=torch.zeros(2, 3, dtype=torch.float64)))
    with pytest.raises(ValueError, match="point measurements.*'markers'"):
        run_model_campaign(markers, markers.zeros(), q, q_eval, [Identification("g", idents[0].params)], **kw)
    per_trial = {"temperature": temps["temperature"].expand(2, -1)}
    with pytest.raises(ValueError, match="context holds one value per pose"):
        run_model_campaign(model, x_true, q, q_eval, idents, context=per_trial, eval_context=eval_temps, **kw)


def test_a_float32_campaign_runs_in_float32_and_agrees_with_float64(setup):
    chain, model, x_true, q, q_eval, temps, eval_temps, idents = setup
    kw = dict(trials=2, joint_std=torch.full((6,), math.radians(0.002), dtype=torch.float64), repeatability=5e-5,
              seed=4, parts=("f32",))
    f64 = run_model_campaign(model, x_true, q, q_eval, idents, context=temps, eval_context=eval_temps, **kw)
    f32 = run_model_campaign(model, x_true.float(), q.float(), q_eval.float(), idents,
                             context={k: v.float() for k, v in temps.items()},
                             eval_context={k: v.float() for k, v in eval_temps.items()}, **kw)
    assert f32.fit.x.dtype == torch.float32 and f32.measured.dtype == torch.float32
    assert bool((f32.status > 0).all()) and bool((f64.status > 0).all())  # float32 stops at its own tolerances
    # float32 holds ~7 digits of a ~1 m reach: 1e-7 m, i.e. 1e-4 mm, far below the 0.04 mm noise floor
    assert float((f32.after.double() - f64.after).abs().max()) < 2e-3
