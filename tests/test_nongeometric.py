"""Non-geometric terms: exact recovery, a learned residual with nothing to learn, identifiability, gradients."""

import math

import pytest
import torch

import torchcal as tc
from torchcal.identifiability import random_joint_configurations
from torchcal.learned import ResidualMLP, identify_with_terms
from torchcal.nets import StackedMLP
from torchcal.nongeometric import (DEFAULT_NONGEOMETRIC, GearHarmonics, GravityCompliance, JointCompliance,
                                   gravity_torques, puma560_terms, PUMA560_MASSES)

PARAMS = tc.puma560_params("position")


def _q(chain, n, seed):
    return random_joint_configurations(chain, n, torch.Generator().manual_seed(seed))


def test_gravity_torque_of_the_stretched_arm_is_the_hand_sum(chain):
    # q = 0: upper arm horizontal along +y; joint 2 (axis +x) carries every mass at its y lever
    q = torch.zeros(1, 6, dtype=torch.float64)
    tau = gravity_torques(chain, q, PUMA560_MASSES, 1.0)[0]
    ys = {1: 0.0, 2: 0.4318, 3: 0.45212, 4: 0.45212, 5: 0.45212, 6: 0.50212}  # ends of links 1..6 (tool)
    masses = dict(zip(range(1, 7), PUMA560_MASSES))
    expect = -9.81 * (sum(masses[L] * ys[L] for L in range(2, 7)) + 1.0 * ys[6])
    assert float(tau[1]) == pytest.approx(expect, rel=1e-12)
    assert float(tau[0]) == 0.0  # joint 1 is vertical: gravity never loads it


def test_the_pumas_compliance_is_a_preset_of_the_generic_gravity_term(chain):
    """JointCompliance is GravityCompliance with the PUMA's masses: its joint-2 column at the stretched arm is the
    hand sum of the test above, one parameter per joint named k<j+1>; a gravity along +y loads joint 1 instead."""
    term = JointCompliance(chain)
    assert isinstance(term, GravityCompliance) and term.names == ("k2", "k3", "k5")
    q = torch.zeros(1, 6, dtype=torch.float64)
    ys = {1: 0.0, 2: 0.4318, 3: 0.45212, 4: 0.45212, 5: 0.45212, 6: 0.50212}
    masses = dict(zip(range(1, 7), PUMA560_MASSES))
    expect = -9.81 * (sum(masses[L] * ys[L] for L in range(2, 7)) + 1.0 * ys[6])
    B = term.basis(q)[0]  # (6 joints, 3 parameters)
    assert float(B[1, 0]) == pytest.approx(expect, rel=1e-12)
    assert float(B[1, 1:].abs().max()) == 0.0 and float(B[[0, 3, 5]].abs().max()) == 0.0
    sideways = GravityCompliance(chain, joints=(0,), gravity=(0.0, 1.0, 0.0), masses=PUMA560_MASSES, payload=1.0)
    assert sideways.names == ("grav.q1",) and float(sideways.basis(q)[0, 0, 0].abs()) > 1.0


def test_noise_free_recovery_of_compliance_and_harmonics(chain, true_errors):
    model = puma560_terms(chain)
    x_true = model.vector({**dict(zip(chain.error_names, true_errors.tolist())), **DEFAULT_NONGEOMETRIC})
    q = _q(chain, 80, 80)
    meas = model.predict(q, x_true)[:, 0][None]
    fit = identify_with_terms(model, q, meas, PARAMS, ftol=1e-14, xtol=1e-14, gtol=1e-14)
    assert bool(fit.solver.success.all())
    it = model.param_index(model.term_names)
    assert float(((fit.x[0, it] - x_true[it]) / x_true[it]).abs().max()) < 1e-8
    idx = chain.param_index(PARAMS)
    assert float((fit.x[0, idx] - true_errors[idx]).abs().max()) < 1e-12


def test_learned_residual_stays_zero_with_nothing_to_learn(chain, true_errors):
    model = tc.CalibrationModel(chain)
    q, q_new = _q(chain, 48, 81), _q(chain, 20, 82)
    meas = tc.tcp_position(chain, q, true_errors)[None]
    fit = identify_with_terms(model, q, meas, PARAMS, use_residual=torch.tensor([True]), rounds=2, mlp_steps=100)
    with torch.no_grad():
        out = fit.residual(q_new[None])
    # geometry explains the data (targets ~1e-13 m). Adam's normalised steps still move the weights by
    # about the learning rate; the weight decay keeps the output at ~0.1 um, far below any instrument
    assert float(out.abs().max()) < 1e-6


def test_learned_residual_with_noise_only_is_bounded_by_the_noise(chain, true_errors):
    model = tc.CalibrationModel(chain)
    q, q_new = _q(chain, 48, 83), _q(chain, 50, 84)
    g = torch.Generator().manual_seed(85)
    sigma = 5e-5 / math.sqrt(3)
    meas = (tc.tcp_position(chain, q, true_errors) + sigma * torch.randn(48, 3, generator=g, dtype=torch.float64))[None]
    fit = identify_with_terms(model, q, meas, PARAMS, use_residual=torch.tensor([True]), rounds=2, mlp_steps=200,
                              weight_decay=1e-3)
    with torch.no_grad():
        rms = float(fit.residual(q_new[None]).pow(2).sum(-1).mean().sqrt())
    # with weight decay the network cannot follow the noise: its held-out output stays below the
    # noise's RMS radius R = sigma sqrt(3)
    assert rms < sigma * math.sqrt(3)


def test_identifiability_flags_a_harmonic_that_duplicates_a_joint_offset(chain):
    # the one identifiability analysis covers term parameters like any other
    model = tc.CalibrationModel(chain, terms=(GearHarmonics(chain, joints=(1,), multiples=(0, 1)),))
    rep = tc.identifiability(model, _q(chain, 64, 86), PARAMS + model.term_names, scaling="jac")
    assert ("dq2", "h2c0") in rep.dependencies  # cos(0 q2) = 1: a constant, i.e. the joint-2 offset
    assert ("h2s0",) in rep.dependencies  # sin(0 q2) = 0 never moves anything
    full_model = puma560_terms(chain)
    full = tc.identifiability(full_model, _q(chain, 64, 87), PARAMS + full_model.term_names, scaling="jac")
    assert full.rank == len(PARAMS) + 15  # the default terms are identifiable with the geometry


def test_gradients_of_every_term_are_finite_at_zero(chain):
    q = _q(chain, 5, 88).requires_grad_(True)
    for term in (JointCompliance(chain), GearHarmonics(chain)):
        theta = torch.zeros(len(term.names), dtype=torch.float64, requires_grad=True)
        gq, gt = torch.autograd.grad(term.correction(q, theta).sum(), (q, theta), allow_unused=True)
        assert gt is not None and torch.isfinite(gt).all()
        assert gq is None or torch.isfinite(gq).all()
    start = ResidualMLP.start(6, batch=1).net
    tensors = [t.clone().requires_grad_(True) for t in start.weights + start.biases]
    mlp = ResidualMLP(StackedMLP(tuple(tensors[:3]), tuple(tensors[3:])))
    out = mlp(q[None])
    assert float(out.detach().abs().max()) == 0.0  # the untrained residual changes nothing
    grads = torch.autograd.grad(out.sum(), tensors + [q])
    assert all(torch.isfinite(g).all() for g in grads)


def test_gravity_basis_memo_equals_a_fresh_computation(chain):
    """The memoised regressor is bit-identical to a computation from scratch, follows a changed
    (or in-place edited) q, and is bypassed where gradients flow."""
    from torchcal.nongeometric import GravityCompliance

    term = GravityCompliance(chain)
    q = random_joint_configurations(chain, 40, torch.Generator().manual_seed(1))
    fresh = term._basis(q)
    assert torch.equal(term.basis(q), fresh)
    assert torch.equal(term.basis(q.clone()), fresh)  # an equal copy (the solver's q[active])
    q2 = q.clone()
    q2[3, 1] += 0.1
    assert torch.equal(term.basis(q2), term._basis(q2))
    assert not torch.equal(term.basis(q2), fresh)
    q[0, 0] += 0.2  # in place: the memo keeps its own copy of the readings
    assert torch.equal(term.basis(q), term._basis(q))
    qg = q.clone().requires_grad_(True)
    b = term.basis(qg)
    assert b.requires_grad
    b.sum().backward()
    assert qg.grad is not None and torch.isfinite(qg.grad).all()


def test_gravity_basis_memo_hands_out_copies_and_follows_the_term():
    import torchcal as tc
    from torchcal.nongeometric import GravityCompliance

    chain = tc.puma560()
    term = GravityCompliance(chain)
    q = tc.random_configurations(chain, 5, torch.Generator().manual_seed(2))
    first = term.basis(q)
    fresh = term._basis(q)
    first.mul_(0.0)  # a caller modifying its basis must not change the next one
    torch.testing.assert_close(term.basis(q.clone()), fresh, rtol=0, atol=0)
    term.gravity = (0.0, -1.0, 0.0)  # another term: computed afresh, not the remembered basis
    assert not torch.allclose(term.basis(q), fresh)
    torch.testing.assert_close(term.basis(q), term._basis(q), rtol=0, atol=0)
