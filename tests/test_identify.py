"""Batched identification against exact recovery, SciPy's least_squares, and degenerate cases."""

import numpy as np
import pytest
import torch

import torchcal as tc
from torchcal.errors import NonFiniteError, ShapeError, UnknownParameterError
from torchcal.identifiability import extreme_scaling, random_joint_configurations
from torchcal.identify import identify
from torchcal.kinematics import Chain, Elementary, Link
from torchcal.solve import Status, least_squares

from .conftest import EPS, assert_same_fit, assert_steps_above_rounding, random_q

PARAMS = tc.puma560_params("position")


@pytest.fixture(scope="module")
def scale(chain):
    return extreme_scaling(chain, PARAMS)


def _poses(chain, n, seed):
    return random_joint_configurations(chain, n, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_noise_free_recovery_of_the_true_robot(chain, true_errors, scale, method):
    q = _poses(chain, 48, seed=20)
    res = identify(chain, q, tc.tcp_position(chain, q, true_errors), PARAMS, scale=scale, method=method)
    assert bool(res.success.all()), res.solver.messages
    truth = true_errors[chain.param_index(PARAMS)]
    rel = ((res.x[0] - truth) / scale).norm() / (truth / scale).norm()
    assert rel < 1e-9
    assert res.rms_residual[0] < 1e-12


def _noisy_problem(chain, true_errors, n, seed, sigma=5e-5):
    g = torch.Generator().manual_seed(seed)
    q = _poses(chain, n, seed)
    meas = tc.tcp_position(chain, q, true_errors) + sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)
    return q, meas


def test_same_minimum_as_scipy_lm(chain, true_errors, scale):
    scipy_opt = pytest.importorskip("scipy.optimize")
    idx = chain.param_index(PARAMS)
    for seed in (21, 22):
        q, meas = _noisy_problem(chain, true_errors, 40, seed)

        def full(x):
            e = torch.zeros(30, dtype=torch.float64)
            e[idx] = torch.as_tensor(x)
            return e

        fun = lambda x: (tc.tcp_position(chain, q, full(x)) - meas).reshape(-1).numpy()
        jac = lambda x: tc.position_jacobian(chain, q, full(x), PARAMS, method="analytic").reshape(-1, 27).numpy()
        ref = scipy_opt.least_squares(fun, np.zeros(27), jac=jac, method="lm", x_scale=scale.numpy(),
                                      ftol=1e-15, xtol=1e-15, gtol=1e-15)
        res = identify(chain, q, meas, PARAMS, scale=scale, ftol=1e-15, xtol=1e-15, gtol=1e-15)
        xs = torch.as_tensor(ref.x)
        rel = ((res.x[0] - xs) / scale).norm() / (xs / scale).norm()
        assert rel < 1e-6
        assert abs(float(res.cost[0]) - ref.cost) <= 1e-9 * ref.cost + 1e-20


def test_batch_equals_loop(chain, true_errors, scale):
    problems = [_noisy_problem(chain, true_errors * f, 32, 30 + k) for k, f in enumerate((1.0, 0.5, -1.0))]
    q = torch.stack([p[0] for p in problems])
    meas = torch.stack([p[1] for p in problems])
    # three fixed Levenberg-Marquardt steps (no stopping test): the same arithmetic to rounding
    fixed = dict(ftol=0, xtol=0, gtol=0, max_iter=3, history=True)
    batched = identify(chain, q, meas, PARAMS, scale=scale, **fixed)
    assert_steps_above_rounding(batched)
    for b in range(3):
        assert_same_fit(batched, identify(chain, q[b], meas[b], PARAMS, scale=scale, **fixed), b, 0, converged=False)
    # converged: each problem where its own stopping test put it (4 or 7 iterations: a decision at
    # rounding level), within what the stop defines of the other
    batched = identify(chain, q, meas, PARAMS, scale=scale)
    assert bool(batched.success.all()), batched.solver.messages
    for b in range(3):
        single = identify(chain, q[b], meas[b], PARAMS, scale=scale)
        assert bool(single.success[0]), single.solver.messages
        assert_same_fit(batched, single, b, 0)


def test_degenerate_problems_are_marked_and_the_others_solved(chain, true_errors, scale):
    q0, m0 = _noisy_problem(chain, true_errors, 32, 40)
    q = torch.stack([q0, q0[:1].expand(32, 6), q0])
    meas = torch.stack([m0, m0[:1].expand(32, 3), m0.clone()])
    meas[2, 5, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"problem\(s\) \[2\]"):
        identify(chain, q, meas, PARAMS, scale=scale)
    res = identify(chain, q, meas, PARAMS, scale=scale, on_nonfinite="mark")
    assert bool(res.success[0])
    assert res.status[1:].tolist() == [int(Status.RANK_DEFICIENT), int(Status.NONFINITE)]
    assert torch.isfinite(res.x[:2]).all()
    alone = identify(chain, q0, m0, PARAMS, scale=scale)
    assert_same_fit(res, alone, 0, 0)  # converged in a batch of 3, and alone
    assert int(res.solver.rank[1]) == 3  # one point seen 32 times: 3 independent equations


def _puma_with_redundant_params():
    """The paper's PUMA plus a joint-1 offset dq1 (same axis as the base yaw dgb) and a shoulder
    height error dpz1 (along z, like dpzb when the base angles are nominal zero)."""
    base = tc.puma560()
    links = list(base.links)
    a01 = links[1].elementaries
    links[1] = Link(links[1].name, (Elementary("rz", a01[0].nominal, joint=0, error="dq1"),
                                    Elementary("tz", a01[1].nominal, error="dpz1")) + a01[2:])
    return Chain(tuple(links), base.joint_limits, name="puma_redundant")


def test_known_exact_dependencies_are_named():
    chain = _puma_with_redundant_params()
    params = [n for n in chain.error_names if n not in ("dgt", "dbt", "dat")]
    rep = tc.identifiability(chain, _poses(chain, 64, 50), params)
    assert rep.rank == len(params) - 2
    assert set(rep.dependencies) == {("dpzb", "dpz1"), ("dgb", "dq1")}
    assert {s.removed for s in rep.pruning[:2]} <= {"dpzb", "dpz1", "dgb", "dq1"}


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_rank_deficient_problem_gives_no_nan(method):
    chain = _puma_with_redundant_params()
    params = [n for n in chain.error_names if n not in ("dgt", "dbt", "dat")]
    q = _poses(chain, 40, 51)
    e = torch.zeros(chain.n_params, dtype=torch.float64)
    e[chain.param_index(["dgb", "dpx2"])] = torch.tensor([1e-3, 1e-3], dtype=torch.float64)
    res = identify(chain, q, tc.tcp_position(chain, q, e), params, scaling="jac", method=method)
    assert torch.isfinite(res.x).all()
    assert int(res.status[0]) == Status.RANK_DEFICIENT
    assert res.rms_residual[0] < 1e-9  # the data are still fitted: only the split dgb/dq1 is undetermined


def test_solver_reports_max_iter_and_zero_residual_gtol():
    # Rosenbrock in least-squares form, batched: problem 0 from far, problem 1 at the minimum
    fun = lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)
    x0 = torch.tensor([[-1.2, 1.0], [1.0, 1.0]], dtype=torch.float64)
    short = least_squares(fun, x0, max_iter=2)
    assert short.status.tolist() == [int(Status.MAX_ITER), int(Status.GTOL)]
    full = least_squares(fun, x0, history=True)
    assert bool(full.success.all())
    torch.testing.assert_close(full.x, torch.ones(2, 2, dtype=torch.float64), atol=1e-8, rtol=0)
    h = full.cost_history[0]
    h = h[torch.isfinite(h)]
    assert bool((h[1:] <= h[:-1]).all())  # LM accepts only decreasing steps


def test_bad_inputs_are_clear_errors(chain, true_errors, scale):
    q, meas = _noisy_problem(chain, true_errors, 32, 60)
    with pytest.raises(ShapeError, match=r"q must have shape \(B=1, N=32, 6\)"):
        identify(chain, q[:31], meas, PARAMS, scale=scale)
    with pytest.raises(ShapeError, match="measured must have shape"):
        identify(chain, q, meas[:, :2], PARAMS, scale=scale)
    with pytest.raises(UnknownParameterError, match=r"\['dq1'\]"):
        identify(chain, q, meas, ["dq1", "dq2"])
    with pytest.raises(ShapeError, match=r"mask must have shape \(B=1, P=27\)"):
        identify(chain, q, meas, PARAMS, scale=scale, mask=torch.ones(1, 26, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"27 parameters to identify but only 24 equations \(8 poses x 3\); at least 9"):
        identify(chain, q[:8], meas[:8], PARAMS, scale=scale)
    with pytest.raises(ValueError, match="scaling must be one of"):
        identify(chain, q, meas, PARAMS, scaling="magic")


def test_observability_indices_follow_their_published_definitions(chain, scale):
    import numpy as np

    q = _poses(chain, 40, 90)
    rep = tc.identifiability(chain, q, PARAMS, scale=scale)
    s = np.asarray(rep.singular_values)
    L, m = len(s), 40
    assert rep.indices["O1"] == pytest.approx(np.prod(s) ** (1 / L) / np.sqrt(m), rel=1e-9)  # Borm & Menq
    assert rep.indices["O2"] == pytest.approx(s[-1] / s[0], rel=1e-12)  # Driels & Pathre
    assert rep.indices["O3"] == pytest.approx(s[-1], rel=1e-12)  # Nahvi et al.
    assert rep.indices["O4"] == pytest.approx(s[-1] ** 2 / s[0], rel=1e-12)  # noise amplification
    assert rep.indices["O5"] == pytest.approx(1 / np.sum(1 / s), rel=1e-12)  # Sun & Hollerbach
    assert rep.cond_scaled == pytest.approx(s[0] / s[-1], rel=1e-12)


def test_pruning_is_the_same_in_float32_and_float64():
    from torchcal.campaign import campaign_plans
    from torchcal.scenario import CampaignConfig, load_scenario

    sc = load_scenario()
    plan, _ = campaign_plans(sc, CampaignConfig(meas_volume="V2", eval_regions=("E2",)))  # a small box: cond ~600
    chain = sc.chain()
    from torchcal.identifiability import analyze, scaled_jacobian

    _, Js, _ = scaled_jacobian(chain, plan.q, PARAMS)
    r64 = analyze(Js, PARAMS, n_poses=plan.n)
    r32 = analyze(Js.float(), PARAMS, n_poses=plan.n)
    assert len(r64.pruning) >= 2
    assert r32.removed == r64.removed
    assert [round(s.cond_scaled_after, 1) for s in r32.pruning] == pytest.approx(
        [round(s.cond_scaled_after, 1) for s in r64.pruning], rel=1e-3)


def test_pose_data_identifies_the_tool_orientation(chain, true_errors):
    # issue 11, bug 1: identify(..., puma560_params("pose"), data="pose") raised IdentifiabilityError, the
    # extreme scaling using the position Jacobian, under which dgt, dbt, dat never move the tool
    params = tc.puma560_params("pose")
    e = true_errors.clone()
    e[[chain.error_names.index(n) for n in ("dgt", "dbt", "dat")]] = torch.tensor([1e-3, -2e-3, 1.5e-3],
                                                                                   dtype=torch.float64)
    q = _poses(chain, 40, 11)
    T = tc.forward_kinematics(chain, q, e)
    res = identify(chain, q, T, params, data="pose")
    assert bool(res.success[0])
    assert float((res.errors[0] - e).abs().max()) < 1e-9  # noise-free pose data: exact recovery of all 30


def test_one_jacobian_for_a_shared_start_equals_one_per_problem(chain):
    # a 2-D q and no per-problem errors0: identify takes one Jacobian at x0 for all problems;
    # the same q given per problem takes B of them -- the same steps to rounding
    params = tc.puma560_params("position")
    q = random_q(chain, 32, seed=21)
    truth = chain.errors_from_dict(tc.true_errors_si())
    g = torch.Generator().manual_seed(22)
    meas = tc.tcp_position(chain, q, truth) + 5e-5 * torch.randn(4, 32, 3, generator=g, dtype=torch.float64)
    kw = dict(ftol=0, xtol=0, gtol=0, max_iter=3, history=True)
    shared = tc.identify(chain, q, meas, params, **kw)
    apart = tc.identify(chain, q.expand(4, 32, 6).clone(), meas, params, **kw)
    assert_steps_above_rounding(apart)
    assert_same_fit(shared, apart, converged=False)
    # problem 0 measured exactly at the nominal model: it stops at x0 (gtol) while the others move,
    # so the solver updates a subset of the shared Jacobian (its copy-before-write path). Three fixed
    # steps for the others (ftol = xtol = 0): the same linearisation points in both, so the same
    # Jacobians to rounding; then converged, each where its own stop put it
    meas = meas.clone()
    meas[0] = tc.tcp_position(chain, q)
    for scaling in ("jac", "extreme"):
        for kw in (dict(ftol=0, xtol=0, max_iter=3), {}):
            a = tc.identify(chain, q, meas, params, scaling=scaling, return_jac=True, **kw)
            b = tc.identify(chain, q.expand(4, 32, 6).clone(), meas, params, scaling=scaling, return_jac=True, **kw)
            assert int(a.solver.n_iter[0]) == 0 and bool((a.solver.n_iter[1:] > 0).all())
            assert int(a.status[0]) == int(Status.GTOL)
            if kw:
                assert a.status.tolist() == b.status.tolist() == [int(Status.GTOL)] + [int(Status.MAX_ITER)] * 3
                assert_same_fit(a, b, converged=False)
                # the Jacobians at the same points, O(1) m per m or rad, computed by one kernel: rounding
                torch.testing.assert_close(a.solver.jac, b.solver.jac, rtol=0, atol=1e3 * EPS)
            else:
                assert bool(a.success.all() & b.success.all())
                assert_same_fit(a, b)
