"""The batched solver on problems that go wrong: an overshooting Gauss-Newton step, a Jacobian that
points uphill, residuals that turn NaN during the iterations -- each marked in its own status, the
other problems of the batch untouched."""

import pytest
import torch

from torchcal.solve import Status, least_squares

F64 = torch.float64
EPS = torch.finfo(F64).eps
FTOL = 1e-10  # least_squares' default ftol and xtol


def _rosenbrock(x):
    """Rosenbrock in least-squares form, ``x (B, 2) -> r (B, 2)``."""
    return torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], -1)


def _rosenbrock_jac(x):
    r = _rosenbrock(x)
    J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
    J[:, 0, 0] = -20 * x[:, 0]
    J[:, 0, 1] = 10
    J[:, 1, 0] = -1
    return r, J


def _exp(x):
    """``r = 10 (exp(x) - 1)``: from ``x = -3`` the full Gauss-Newton step lands at ``x = 16``."""
    return 10 * (torch.exp(x) - 1)


def _assert_same_problem(batched, single, b):
    """Problem ``b`` of ``batched`` is problem 0 of ``single``: both converged, to the same point within
    what the problem and the stopping tests define -- another batch size may round ``J^T J`` differently
    (issue 20 item 5), so not to the bit, and not in the same number of iterations. Each stops within
    ``sqrt(2 ftol cost) / s_min`` (ftol) or ``xtol |x|`` (xtol) of the minimum, two of them twice that,
    plus the rounding of a solve, ``1000 eps cond |x|``. A problem disturbed by another of the batch
    (a NaN, an uphill direction, an overshoot) lands elsewhere or fails."""
    assert bool(batched.success[b]) and bool(single.success[0]), (batched.messages[b], single.messages[0])
    sv, x = single.singular_values[0], single.x[0]
    s_min = sv[int(single.rank[0]) - 1]
    cond = float(sv[0] / s_min)
    tol = float(2 * ((2 * FTOL * single.cost[0]).sqrt() / s_min + FTOL * (FTOL + x.norm()))
                + 1e3 * EPS * cond * (1 + x.abs().max()))
    d = float((batched.x[b] - x).norm())
    assert d <= tol, f"problem {b}: {d:.3e} from the same problem solved alone (tolerance {tol:.3e})"
    # the cost at points within tol: its stop (ftol) and the change of 0.5 |r|^2 over tol
    c_tol = 3 * FTOL * float(single.cost[0]) + float(sv[0]) * tol * (float((2 * single.cost[0]).sqrt()) + float(sv[0]) * tol)
    assert abs(float(batched.cost[b] - single.cost[0])) <= c_tol


def test_gn_does_not_accept_a_step_that_raises_the_cost():
    x0 = torch.tensor([[-3.0, -3.0]], dtype=F64)
    cost0 = float(0.5 * (_exp(x0) ** 2).sum())
    full = x0 + torch.exp(-x0) - 1  # the undamped Gauss-Newton step: x = 16.1
    assert float(0.5 * (_exp(full) ** 2).sum()) > 1e10 * cost0  # it overshoots
    res = least_squares(_exp, x0, method="gn", history=True)
    assert bool(res.success[0]), res.messages
    assert float(res.cost[0]) < cost0
    torch.testing.assert_close(res.x, torch.zeros_like(x0), atol=1e-8, rtol=0)
    h = res.cost_history[0]
    h = h[torch.isfinite(h)]
    assert bool((h[1:] <= h[:-1]).all())  # every accepted step lowers the cost


def test_gn_stops_with_no_progress_on_an_uphill_direction_and_leaves_the_others_alone():
    def jac(x):
        r, J = _rosenbrock_jac(x)
        J = J.clone()
        J[1] = -J[1]  # problem 1: wrong sign, the Gauss-Newton direction goes uphill
        return r, J

    x0 = torch.tensor([[-1.2, 1.0], [-1.2, 1.0], [0.5, 0.3]], dtype=F64)
    res = least_squares(_rosenbrock, x0, jac, method="gn")
    assert int(res.status[1]) == Status.NO_PROGRESS
    assert not bool(res.success[1])
    assert torch.equal(res.x[1], x0[1])  # no uphill step was taken
    assert res.nfev[1] >= 30  # the step was halved before giving up
    for b in (0, 2):
        assert bool(res.success[b]), res.messages
        _assert_same_problem(res, least_squares(_rosenbrock, x0[b:b + 1], _rosenbrock_jac, method="gn"), b)


def test_gn_batch_isolation_with_an_overshooting_and_a_nan_problem():
    def fun(x):
        r = _rosenbrock(x)
        return torch.cat([r, _exp(x)], -1)

    def jac(x):
        r, J = _rosenbrock_jac(x)
        e = torch.exp(x)
        Je = torch.diag_embed(10 * e)
        return torch.cat([r, _exp(x)], -1), torch.cat([J, Je], 1)

    x0 = torch.tensor([[-1.2, 1.0], [-3.0, -3.0], [float("nan"), 0.0]], dtype=F64)
    res = least_squares(fun, x0, jac, method="gn")
    assert int(res.status[2]) == Status.NONFINITE
    for b in (0, 1):
        _assert_same_problem(res, least_squares(fun, x0[b:b + 1], jac, method="gn"), b)


def test_ftol_needs_a_decrease():
    # one GN iteration on the overshooting problem: the cost must not have gone up, whatever the status
    x0 = torch.tensor([[-3.0]], dtype=F64)
    res = least_squares(_exp, x0, method="gn", max_iter=1)
    assert float(res.cost[0]) <= float(0.5 * (_exp(x0) ** 2).sum())
    assert int(res.status[0]) != Status.FTOL


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_residuals_that_turn_nan_during_the_iterations_are_nonfinite(method):
    meas = torch.zeros(2, 2, dtype=F64)

    def fun(x):
        return _rosenbrock(x) - meas[:x.shape[0]]

    def jac(x):
        r, J = _rosenbrock_jac(x)
        return r - meas[:x.shape[0]], J

    def corrupt(it, x, cost, active):  # the data of problem 1 go bad after the first iteration
        if it == 0:
            meas[1] = float("nan")

    x0 = torch.tensor([[-1.2, 1.0], [-1.2, 1.0]], dtype=F64)
    res = least_squares(fun, x0, jac, method=method, callback=corrupt)
    assert int(res.status[1]) == Status.NONFINITE, res.messages
    assert "near the current parameters" in res.messages[1]
    assert torch.isfinite(res.x[1]).all() and torch.isfinite(res.cost[1])  # the last good point is kept
    assert bool(res.success[0])
    meas.zero_()
    alone = least_squares(fun, x0[:1], jac, method=method)
    _assert_same_problem(res, alone, 0)


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_a_too_long_step_into_nan_recovers(method):
    # r = sqrt(x) - 1 is NaN for x < 0; from x = 9 the first full step overshoots to x < 0
    fun = lambda x: torch.sqrt(x) - 1
    x0 = torch.tensor([[9.0]], dtype=F64)
    res = least_squares(fun, x0, method=method)
    assert bool(res.success[0]), res.messages
    torch.testing.assert_close(res.x, torch.ones_like(x0), atol=1e-6, rtol=0)


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_nan_at_an_accepted_point_or_in_the_jacobian_is_nonfinite(method):
    calls = {"n": 0}

    def jac_bad_r(x):  # the residual returned with the Jacobian goes NaN for problem 1
        calls["n"] += 1
        r, J = _rosenbrock_jac(x)
        if calls["n"] > 1:
            r = r.clone()
            r[1] = float("nan")
        return r, J

    def jac_bad_J(x):
        r, J = _rosenbrock_jac(x)
        J = J.clone()
        J[1, 0, 0] = torch.where(x[1, 0] != -1.2, float("inf"), J[1, 0, 0])
        return r, J

    x0 = torch.tensor([[-1.2, 1.0], [-1.2, 1.0]], dtype=F64)
    for jac in (jac_bad_r, jac_bad_J):
        res = least_squares(_rosenbrock, x0, jac, method=method)
        assert int(res.status[1]) == Status.NONFINITE, (jac.__name__, res.messages)
        assert int(res.njev[1]) == 2, jac.__name__  # stopped at the first accepted point
        assert torch.isfinite(res.x[1]).all()
        assert bool(res.success[0])
