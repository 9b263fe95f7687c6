"""The twist Jacobian (a few batched products per segment) against the reverse-mode (autograd) one, and
identification on either kernel: the same numbers to rounding, on chains of every shape the kernels
special-case."""

import math

import pytest
import torch

import torchcal as tc
from torchcal import _kernels as kernels
from torchcal.builders import dh_chain
from torchcal.identifiability import column_scale, identifiable_parameters
from torchcal.jacobian import joint_jacobian
from torchcal.kinematics import Chain, Elementary as E, Link

from .conftest import assert_same_fit, assert_steps_above_rounding, random_q


def _odd_chain():
    """A joint first (no base part), a prismatic joint, a joint entering with direction -1, two joints
    back to back (a segment with no fixed part), an error on a joint elementary and on a prismatic one."""
    links = (
        Link("j1", (E("rz", 0.1, joint=0, error="dq1"), E("tx", 0.3, error="dx1"), E("rx", 0.4, error="dal1"))),
        Link("j2", (E("tz", 0.2, joint=1, error="dd2"),)),
        Link("j3", (E("ry", -0.3, joint=2, direction=-1),)),
        Link("j4", (E("rx", 0.0, joint=3, error="dq4"), E("ty", 0.25, error="dy4"), E("rz", 0.7, error="dg4"),
                    E("tz", 0.1))),
        Link("tool", (E("tx", 0.05, error="tx"), E("ty", -0.02, error="ty"), E("tz", 0.12, error="tz"))),
    )
    return Chain(links, ((-3, 3), (-0.5, 0.5), (-3, 3), (-3, 3)), name="odd")


CHAINS = {
    "puma560": tc.puma560,
    "odd": _odd_chain,
    "dh_modified_RPR": lambda: dh_chain(((0, 0.3, 0, 0), (0.2, 0.1, 0.4, math.radians(90)), (0, 0, 0.3, 0)),
                                        convention="modified", joint_types="RPR", tool=(0.1, 0, 0.05)),
}


def _inputs(chain, batch_q, batch_e, seed):
    g = torch.Generator().manual_seed(seed)
    n = 1
    for d in batch_q:
        n *= d
    lim = chain.limits_tensor()
    q = (lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(n, chain.n_joints, generator=g, dtype=torch.float64))
    e = 2e-2 * torch.randn(batch_e + (chain.n_params,), generator=g, dtype=torch.float64)
    return q.reshape(batch_q + (chain.n_joints,)), e


@pytest.mark.parametrize("name", list(CHAINS))
@pytest.mark.parametrize("pose", [False, True])
@pytest.mark.parametrize("shapes", [((3, 5), (3, 1)),        # B robots x N poses: the solver's layout
                                    ((7,), ()),              # one robot, its poses
                                    ((4,), (4,)),            # one pose per robot
                                    ((2, 5, 3), (2, 1, 3)),  # a pose axis between two robot axes (markers)
                                    ((5,), (2, 1))])         # poses shared by the robots
def test_twist_equals_autograd(name, pose, shapes):
    chain = CHAINS[name]()
    bq, be = shapes
    q, e = _inputs(chain, bq, be, seed=1)
    batch = torch.broadcast_shapes(q.shape[:-1], e.shape[:-1])
    cols = list(range(chain.n_params))[::-1][: max(2, chain.n_params - 2)]  # a subset, out of order
    f = kernels.twist_jacobian(chain, q, e, batch, cols, with_joints=True, pose=pose, out_scale=2.0)
    if pose:
        (R_ref, p_ref), J_ref = kernels.pose_jacobian_autograd(chain, q, e, batch)
        J_ref = 2.0 * J_ref[..., cols]
        Jq_ref = joint_jacobian(chain, q, e, pose=True) * 2.0
        (R, p), J, Jq = f
        torch.testing.assert_close(R, R_ref, rtol=0, atol=1e-14)
    else:
        p_ref, J_ref, Jq_ref = kernels.position_jacobian_autograd(chain, q, e, batch, cols, with_joints=True,
                                                                  out_scale=2.0)
        p, J, Jq = f
    f_rows = 6 if pose else 3
    assert J.shape == batch + (f_rows, len(cols)) and Jq.shape == batch + (f_rows, chain.n_joints)
    # both are exact derivatives of O(1) functions: they differ by rounding only
    torch.testing.assert_close(p, p_ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(J, J_ref, rtol=0, atol=1e-13)
    torch.testing.assert_close(Jq, Jq_ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("name", list(CHAINS))
def test_end_frames_equal_the_elementary_products(name):
    chain = CHAINS[name]()
    q, e = _inputs(chain, (3, 4), (3, 1), seed=2)
    R, p = kernels.compose(chain, q, e)
    # the frames applied one elementary at a time, per pose (independent of the per-segment planes)
    Rs, ps, (R_ref, p_ref) = kernels.elementary_frames(chain, q, e)
    torch.testing.assert_close(R, R_ref, rtol=0, atol=1e-14)
    torch.testing.assert_close(p, p_ref, rtol=0, atol=1e-14)
    # and the carried point (a third formulation)
    torch.testing.assert_close(p, kernels.tcp(chain, q, e), rtol=0, atol=1e-14)


@pytest.mark.parametrize("data", ["position", "pose"])
def test_identify_is_the_same_on_either_kernel(chain, data):
    params = tc.puma560_params(data)
    q = random_q(chain, 32, seed=4)
    truth = chain.errors_from_dict(tc.true_errors_si())
    g = torch.Generator().manual_seed(5)
    if data == "position":
        meas = tc.tcp_position(chain, q, truth) + 5e-5 * torch.randn(3, 32, 3, generator=g, dtype=torch.float64)
    else:
        T = tc.forward_kinematics(chain, q, truth).expand(3, 32, 4, 4).clone()
        T[..., :3, 3] += 5e-5 * torch.randn(3, 32, 3, generator=g, dtype=torch.float64)
        meas = T
    runs = {}
    for jac in ("twist", "autograd"):
        # the same fixed sequence of Levenberg-Marquardt steps (no stopping test, not yet at the
        # rounding floor), and the converged solutions
        fixed = tc.identify(chain, q, meas, params, data=data, jacobian=jac, ftol=0, xtol=0, gtol=0, max_iter=3,
                            history=True)
        conv = tc.identify(chain, q, meas, params, data=data, jacobian=jac)
        runs[jac] = fixed, conv
    (fa, ca), (fb, cb) = runs["twist"], runs["autograd"]
    assert_steps_above_rounding(fb)
    assert_same_fit(fa, fb, converged=False)
    # converged: each where its stopping test put it (xtol alone or with ftol, after 7 or 8
    # iterations: decided at rounding level), within what that test defines of the other -- far
    # inside the 1-sigma uncertainty of the parameters (~0.1 scaled unit)
    assert bool(ca.success.all() & cb.success.all())
    assert_same_fit(ca, cb)


def test_models_with_terms_and_markers_identify_the_same(chain):
    from torchcal.nongeometric import GravityCompliance

    T_ib = torch.eye(4, dtype=torch.float64)
    T_ib[:3, 3] = torch.tensor([2.0, -0.5, 0.3], dtype=torch.float64)
    markers = torch.tensor([[0.05, 0.0, 0.08], [0.0, 0.06, 0.1], [-0.04, -0.03, 0.12]], dtype=torch.float64)
    m = tc.CalibrationModel(chain, tc.MeasurementSetup("markers", T_ib, markers), (GravityCompliance(chain),))
    g = torch.Generator().manual_seed(6)
    x_true = 1e-3 * torch.randn(m.n_params, generator=g, dtype=torch.float64)
    q = random_q(chain, 24, seed=7)
    meas = m.predict(q, x_true) + 3e-5 * torch.randn(24, 3, 3, generator=g, dtype=torch.float64)
    params = list(identifiable_parameters(m).kept)
    scale = column_scale(m, params, "extreme", n_poses=2000)  # eq. 33 units, fewer poses than identify's
    a = tc.identify(m, q, meas, params, jacobian="twist", scale=scale, ftol=0, xtol=0, gtol=0, max_iter=3)
    b = tc.identify(m, q, meas, params, jacobian="autograd", scale=scale, ftol=0, xtol=0, gtol=0, max_iter=3,
                    history=True)
    assert_steps_above_rounding(b)
    assert_same_fit(a, b, converged=False)
