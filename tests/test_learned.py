"""Physical terms for any chain, learned residuals, their CV selection and the hybrid model (issue 13)."""

import math

import pytest
import torch

from torchcal.identifiability import identifiability, identifiable_parameters, random_joint_configurations
from torchcal.identify import identify
from torchcal.learned import LearnedCartesianTerm, LearnedJointTerm, gravity_features, select
from torchcal.measurement_setup import MeasurementSetup
from torchcal.model import CalibrationModel
from torchcal.nongeometric import GravityCompliance, JointHarmonics
from torchcal.plan import one_thread
from torchcal.terms import ErrorTerm


@pytest.fixture(autouse=True)
def _one_thread():
    """The fits here are many tiny ops: one intra-op thread, restored after each test (a bare
    torch.set_num_threads(1) in a fixture ran every later module on one thread)."""
    with one_thread():
        yield


def _q(chain, n, seed):
    return random_joint_configurations(chain, n, torch.Generator().manual_seed(seed))


def _point_model(chain, terms=()):
    return CalibrationModel(chain, MeasurementSetup(kind="point", rotation_weight=1.0), terms)


def _net(cls, chain, hidden=4, scale=0.0, seed=0, requires_grad=False):
    F = gravity_features(chain, torch.zeros(1, chain.n_joints, dtype=torch.float64)).shape[-1]
    n_out = chain.n_joints if cls is LearnedJointTerm else 3
    g = torch.Generator().manual_seed(seed)
    ws = [scale * torch.randn(a, b, generator=g, dtype=torch.float64) for a, b in ((F, hidden), (hidden, hidden),
                                                                                 (hidden, n_out))]
    bs = [scale * torch.randn(b, generator=g, dtype=torch.float64) for b in (hidden, hidden, n_out)]
    net = cls(chain, ws, bs, torch.zeros(F, dtype=torch.float64), torch.ones(F, dtype=torch.float64), 1e-4)
    if requires_grad:  # the stored weights are detached copies; make the leaves the net's own
        net.weights = tuple(w.requires_grad_(True) for w in net.weights)
        net.biases = tuple(b.requires_grad_(True) for b in net.biases)
    return net


def test_gravity_compliance_recovered_noise_free(ur10):
    m = _point_model(ur10, (GravityCompliance(ur10),))
    red = identifiable_parameters(m)
    assert any(n.startswith("grav.") for n in red.kept)
    g = torch.Generator().manual_seed(1)
    truth = m.zeros()
    idx = m.param_index(red.kept)
    scale = torch.tensor([1e-4 if m.names[i].startswith("grav.") else 1e-3 for i in idx], dtype=torch.float64)
    truth[idx] = scale * torch.randn(len(idx), generator=g, dtype=torch.float64)
    q, q_new = _q(ur10, 60, 2), _q(ur10, 40, 3)
    meas = m.predict(q, truth)[:, 0]
    fit = identify(m, q, meas, red.kept, scaling="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15, max_iter=50)
    x = fit.errors[0]
    grav = [i for i in idx if m.names[i].startswith("grav.")]
    rel = ((x[grav] - truth[grav]) / truth[grav]).abs().max()
    assert float(rel) < 1e-9
    assert float((m.predict(q_new, x) - m.predict(q_new, truth)).abs().max()) < 1e-12


def test_constant_harmonic_is_named_with_the_joint_offset(ur10):
    h = JointHarmonics(ur10, joints=(1,), multiples=(0, 1))
    assert h.names == ("harm.q2.c0", "harm.q2.s1", "harm.q2.c1")
    m = _point_model(ur10, (h,))
    red = identifiable_parameters(m)
    assert "harm.q2.c0" in red.removed
    group = red.groups[red.removed.index("harm.q2.c0")]
    assert "dtheta2" in group
    assert "harm.q2.s1" in red.kept and "harm.q2.c1" in red.kept
    rep = identifiability(m, _q(ur10, 50, 4), scaling="jac")
    assert any("harm.q2.c0" in d and "dtheta2" in d for d in rep.dependencies)


def test_gradients_of_every_term_finite_at_zero(ur10):
    q = torch.zeros(3, ur10.n_joints, dtype=torch.float64)
    q[1, 1] = -math.pi / 2  # UR10's stretched-up configuration; q[2] = pi on every joint
    q[2] = math.pi
    q.requires_grad_(True)
    nets = [_net(LearnedJointTerm, ur10, requires_grad=True), _net(LearnedCartesianTerm, ur10, requires_grad=True)]
    terms = (GravityCompliance(ur10), JointHarmonics(ur10, multiples=(0, 1, 2))) + tuple(nets)
    m = _point_model(ur10, terms)
    x = m.zeros().requires_grad_(True)
    out = m.predict(q, x).sum()
    leaves = [q, x] + [t for n in nets for t in n.weights + n.biases]
    grads = torch.autograd.grad(out, leaves, allow_unused=True)
    for leaf, gr in zip(leaves, grads):
        assert gr is not None and bool(torch.isfinite(gr).all())
    assert float(grads[1].abs().sum()) > 0  # the term parameters do move the prediction
    # every weight is zero: the hidden units are tanh(0) = 0, so the output biases carry the signal
    assert float(grads[2 + 5].abs().sum()) > 0 and float(grads[2 + 6 + 5].abs().sum()) > 0


def test_learned_terms_enter_predict_and_the_jacobian_residual_consistently(ur10):
    q = _q(ur10, 7, 5)
    for cls in (LearnedJointTerm, LearnedCartesianTerm):
        net = _net(cls, ur10, scale=1.0, seed=6)
        base, m = _point_model(ur10, (GravityCompliance(ur10),)), _point_model(ur10, (GravityCompliance(ur10), net))
        assert m.names == base.names
        x = 1e-4 * torch.randn(m.n_params, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
        meas = base.predict(q, x)[None]
        d = (m.predict(q, x) - base.predict(q, x))[:, 0]
        assert float(d.norm(dim=-1).min()) > 1e-7  # the net moves the prediction
        if cls is LearnedCartesianTerm:
            # the offset added to ~1 m positions and taken off again: their rounding, 1000 eps |p| (~2e-13 m)
            tol = 1e3 * torch.finfo(torch.float64).eps * float(base.predict(q, x).abs().max())
            torch.testing.assert_close(d, net.cartesian_offset(q), rtol=0, atol=tol)
        r = m.residual(q[None], x[None], meas)
        r2, J = m.residual_and_jacobian(q[None], x[None], meas, list(range(5)))
        assert torch.allclose(r, r2, atol=1e-14)


def test_learned_term_switched_off_when_truth_is_geometric(ur10):
    m = _point_model(ur10)
    red = identifiable_parameters(m)
    truth = m.zeros()
    idx = m.param_index(red.kept)
    truth[idx] = 1e-3 * torch.randn(len(idx), generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    q = _q(ur10, 80, 9)
    noise = 5e-5 * torch.randn(80, 3, generator=torch.Generator().manual_seed(10), dtype=torch.float64)
    meas = m.predict(q, truth)[:, 0] + noise
    sel = select(ur10, m.setup, q, meas, physical=("none",), steps=150,
                 nets={"kinds": ("joint", "cartesian"), "hidden": (4,), "weight_decay": (1e-5, 1e-3)})
    assert sel["physical"] == "none"
    assert sel["learned"] is None
    assert sel["learned_off_reason"].startswith("switched off")
    assert len(sel["learned_cv"]) == 4


def test_learned_term_kept_when_truth_has_an_unmodelled_smooth_joint_error(ur10):
    class Truth(ErrorTerm):  # a smooth gravity-like deflection of joint 3 that no physical candidate here has
        def joint_offset(self, q):
            d = torch.zeros_like(q)
            d[..., 2] = 4e-4 * torch.cos(q[..., 1] + q[..., 2])
            return d

    m = _point_model(ur10)
    q = _q(ur10, 120, 11)
    meas = _point_model(ur10, (Truth(),)).predict(q, m.zeros())[:, 0]
    sel = select(ur10, m.setup, q, meas, physical=("none",), steps=300,
                 nets={"kinds": ("joint",), "hidden": (4,), "weight_decay": (1e-4,)})
    assert sel["learned"] == {"kind": "joint", "hidden": 4, "weight_decay": 1e-4}
    row = sel["learned_cv"][0]
    assert row["gain_mm"] > 0.3 * sel["baseline_cv_mm"]


def test_periodic_terms_only_for_joints_whose_readings_span_a_turn():
    from torchcal.builders import dh_chain
    from torchcal.learned import periodic_joints, physical_candidates

    ch = dh_chain([(0, 0.1, 0.2, 1.5707963267948966), (0, 0, 0.3, 0), (0, 0, 0.2, 0)], tool=(0.05, 0, 0))
    q = torch.zeros(50, 3, dtype=torch.float64)
    q[:, 0] = torch.linspace(-1.0, 1.2, 50)     # 2.2 rad: part of a turn (as joint 1 in the UR10's Series C)
    q[:, 1] = torch.linspace(-3.2, 3.2, 50)     # a whole turn
    q[:, 2] = torch.linspace(0.0, 3.3, 50)      # half a turn: enough for the second harmonic only
    assert periodic_joints(ch, q) == (1,)
    assert periodic_joints(ch, q, multiple=2) == (1, 2)
    terms = physical_candidates(ch, ("gravity+harmonics",), q)["gravity+harmonics"]
    harm = [t for t in terms if type(t).__name__ == "JointHarmonics"][0]
    assert harm.joints == (1,)


def test_a_learned_term_fades_far_from_its_training_data():
    from torchcal.builders import dh_chain
    from torchcal.learned import LearnedCartesianTerm, gravity_features

    ch = dh_chain([(0, 0.1, 0.2, 1.5707963267948966), (0, 0, 0.3, 0), (0, 0, 0.2, 0)], tool=(0.05, 0, 0))
    g = torch.Generator().manual_seed(0)
    q_train = 0.3 * torch.rand(200, 3, generator=g, dtype=torch.float64)
    f = gravity_features(ch, q_train)
    mu, sd = f.mean(0), f.std(0).clamp_min(1e-9)
    X = (f - mu) / sd
    W = [torch.randn(X.shape[1], 4, generator=g, dtype=torch.float64), torch.randn(4, 3, generator=g, dtype=torch.float64)]
    b = [torch.zeros(4, dtype=torch.float64), torch.ones(3, dtype=torch.float64)]
    net = LearnedCartesianTerm(ch, W, b, mu, sd, 1e-4, support=X)
    assert torch.allclose(net.trust(X[:5]), torch.ones(5, dtype=torch.float64), rtol=0, atol=1e-12)  # in full
    q_far = torch.full((5, 3), 2.5, dtype=torch.float64)
    X_far = (gravity_features(ch, q_far) - mu) / sd
    assert float(net.trust(X_far).max()) < 1e-6                  # another part of the workspace: faded out
    raw = LearnedCartesianTerm(ch, W, b, mu, sd, 1e-4)           # the same net without a support set
    assert torch.allclose(net.cartesian_offset(q_far), raw.cartesian_offset(q_far) * net.trust(X_far)[:, None])


def test_gravity_compliance_recovered_noise_free_on_a_urdf_robot():
    # the case: a URDF robot (the UR5 of example-robot-data), a marker, compliance from the chain
    import glob
    import sys

    from torchcal.builders import urdf_chain

    hits = [p for p in glob.glob(f"{sys.prefix}/**/ur5_robot.urdf", recursive=True) if "example-robot-data" in p]
    if not hits:
        pytest.skip("example-robot-data is not installed (pip install example-robot-data)")
    ch = urdf_chain(hits[0], "tool0", tool=(0.06, 0.0, 0.05))
    m = _point_model(ch, (GravityCompliance(ch),))
    red = identifiable_parameters(m)
    grav = [n for n in red.kept if n.startswith("grav.")]
    assert grav  # gravity regressors survive the reduction next to the complete geometric model
    truth = m.zeros()
    g = torch.Generator().manual_seed(4)
    for n in red.kept:
        truth[m.names.index(n)] = (1e-4 if n.startswith("grav.") else 3e-4) * float(torch.randn(1, generator=g))
    q, q_new = _q(ch, 80, 5), _q(ch, 40, 6)
    fit = identify(m, q, m.predict(q, truth)[:, 0], red.kept, scaling="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                   max_iter=60)
    x = fit.errors[0]
    gi = m.param_index(grav)
    assert float(((x[gi] - truth[gi]) / truth[gi]).abs().max()) < 1e-8
    assert float((m.predict(q_new, x) - m.predict(q_new, truth)).abs().max()) < 1e-12


def test_a_temperature_drift_is_recovered_from_data_that_carry_temperature(ur10):
    # a scalar measured per sample (temperature) drives joint-offset drifts; recovered noise-free, and
    # held-out predictions need the held-out samples' own temperatures
    from dataclasses import replace

    from torchcal.calibrate import calibrate
    from torchcal.evaluate import evaluate
    from torchcal.measurements import Measurements
    from torchcal.nongeometric import ScalarDrift

    g = torch.Generator().manual_seed(9)
    q = _q(ur10, 120, 10)
    temp = 20.0 + 5.0 * torch.rand(120, generator=g, dtype=torch.float64)
    T_ib = torch.eye(4, dtype=torch.float64)
    T_ib[:3, 3] = torch.tensor([1.0, -2.0, 0.3], dtype=torch.float64)
    probe = torch.eye(4, dtype=torch.float64)
    probe[2, 3] = 0.09
    truth_model = CalibrationModel(ur10, MeasurementSetup("pose", T_ib, probe, rotation_weight=0.1),
                                   (ScalarDrift(ur10, reference=float(temp[:80].mean())),))
    x = truth_model.zeros()
    for j, c in zip((1, 2), (4e-5, -3e-5)):  # rad per K on the shoulder and elbow
        x[truth_model.names.index(truth_model.term_names[j])] = c
    poses = truth_model.predict(q, x, {"temperature": temp})
    names = tuple(f"q{j + 1}" for j in range(6))
    data = Measurements(names, q, "pose", poses=poses, temperature=temp, source="simulated")
    train, test = data.subset(range(80)), data.subset(range(80, 120))
    cal = calibrate(ur10, train, "geometric", scalars=("temperature",))
    drift = {n: float(cal.x[cal.model.names.index(n)]) for n in cal.model.term_names}
    assert drift["drift.q2"] == pytest.approx(4e-5, rel=1e-6) and drift["drift.q3"] == pytest.approx(-3e-5, rel=1e-6)
    assert evaluate(cal, test).summary()["position_max_mm"] < 1e-6
    plain = calibrate(ur10, train, "geometric")  # without the drift term the temperature effect stays
    assert evaluate(plain, test).summary()["position_mean_mm"] > 1e-3
    with pytest.raises(ValueError, match="temperature"):
        evaluate(cal, replace(test, temperature=None))
