"""Forward model of the paper's PUMA-560 against independent formulations and hand derivations."""

import math
from importlib import resources

import numpy as np
import pytest
import torch

import torchcal as tc
from torchcal.errors import JointLimitError, NonFiniteError, ShapeError, UnknownParameterError
from torchcal.kinematics import rx, ry, rz, tx, ty, tz
from torchcal.urdf import chain_to_urdf

from .conftest import EPS, random_q

deg = math.radians


def q_deg(*v):
    return torch.tensor([deg(x) for x in v], dtype=torch.float64)


# ---- elementary transforms -------------------------------------------------------------------
def test_elementary_rotations_match_textbook_matrices():
    a = 0.3
    c, s = math.cos(a), math.sin(a)
    expect = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }
    for f, k in ((rx, "x"), (ry, "y"), (rz, "z")):
        T = f(torch.tensor(a, dtype=torch.float64))
        torch.testing.assert_close(T[:3, :3], torch.tensor(expect[k], dtype=torch.float64))
    T = tx(torch.tensor([1.0, 2.0], dtype=torch.float64)) @ ty(torch.tensor(3.0, dtype=torch.float64)) @ tz(
        torch.tensor(4.0, dtype=torch.float64)
    )
    assert T.shape == (2, 4, 4)
    torch.testing.assert_close(T[:, :3, 3], torch.tensor([[1.0, 3, 4], [2.0, 3, 4]], dtype=torch.float64))


def test_composition_is_post_multiplication():
    # translate then rotate: the rotation does not move the origin; rotate then translate: it does
    T1 = tc.Chain((tc.Link("a", (tc.Elementary("tx", 1.0), tc.Elementary("rz", math.pi / 2))),))
    T2 = tc.Chain((tc.Link("a", (tc.Elementary("rz", math.pi / 2), tc.Elementary("tx", 1.0))),))
    q = torch.zeros(0, dtype=torch.float64)
    torch.testing.assert_close(tc.tcp_position(T1, q), torch.tensor([1.0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(tc.tcp_position(T2, q), torch.tensor([0.0, 1, 0], dtype=torch.float64))


# ---- hand-derived poses --------------------------------------------------------------------
@pytest.mark.parametrize(
    "q, expect_mm",
    [
        # q = 0: upper arm along +y, forearm up, tool 50 mm along +y and 156.25 mm up
        ((0, 0, 0, 0, 0, 0), (149.09, 502.12, 1261.15)),
        # q2 = 90: upper arm straight up; forearm and tool point backwards (-y)
        ((0, 90, 0, 0, 0, 0), (149.09, -(433.07 + 156.25), 671.83 + 431.8 + 20.32 + 50)),
        # q3 = -90: arm stretched forward, reach 431.8 + 433.07 + 156.25 along +y
        ((0, 0, -90, 0, 0, 0), (149.09, 1021.12, 671.83 - 20.32 - 50)),
        # q1 = 90 turns the arm of q = 0 about z: (x, y) -> (-y, x)
        ((90, 0, 0, 0, 0, 0), (-502.12, 149.09, 1261.15)),
    ],
)
def test_nominal_tcp_at_hand_derived_poses(chain, q, expect_mm):
    p = tc.tcp_position(chain, q_deg(*q)) * 1000
    torch.testing.assert_close(p, torch.tensor(expect_mm, dtype=torch.float64), atol=1e-9, rtol=0)


# world direction each translation error moves the TCP at q = 0 (frames worked out by hand)
_SHIFT_AT_ZERO = {
    "dpxb": (1, 0, 0), "dpyb": (0, 1, 0), "dpzb": (0, 0, 1), "dpx1": (0, 1, 0), "dpx2": (0, 1, 0),
    "dpz3": (1, 0, 0), "dpx3": (0, 1, 0), "dpz4": (0, 0, 1), "dpx4": (0, 1, 0), "dpx5": (0, 1, 0),
    "dpx6": (0, 1, 0), "dpyt": (-1, 0, 0), "dpzt": (0, 0, 1),
}


@pytest.mark.parametrize("eq25, dpz5_dir", [("z", (1, 0, 0)), ("y", (0, 0, 1))])
def test_single_translation_errors_shift_tcp_along_hand_derived_axes(eq25, dpz5_dir):
    chain = tc.puma560(eq25=eq25)
    q = torch.zeros(6, dtype=torch.float64)
    p0 = tc.tcp_position(chain, q)
    for name, direction in {**_SHIFT_AT_ZERO, "dpz5": dpz5_dir}.items():
        e = chain.errors_from_dict({name: 1e-3})
        shift = tc.tcp_position(chain, q, e) - p0
        # two positions of ~1 m, each rounded over some 30 elementary transforms: 1000 eps |p| (2e-13 m);
        # a shift along another axis is off by 1e-3 m
        torch.testing.assert_close(shift, 1e-3 * torch.tensor(direction, dtype=torch.float64), rtol=0,
                                   atol=1e3 * EPS * float(p0.abs().max()), msg=name)


def _rot(axis, a, v):
    c, s = math.cos(a), math.sin(a)
    x, y, z = v
    return {"x": (x, c * y - s * z, s * y + c * z), "y": (c * x + s * z, y, -s * x + c * z),
            "z": (c * x - s * y, s * x + c * y, z)}[axis]


@pytest.mark.parametrize(
    "name, axis, centre_mm",
    [
        ("dgb", "z", (0, 0, 0)),  # base yaw: about world z through the world origin
        ("dab", "x", (0, 0, 0)),  # base roll (first rotation of eq. 20): about world x
        ("dq2", "x", (0, 0, 671.83)),  # joint 2 at q = 0: about world x through the shoulder
        ("dq3", "x", (149.09, 431.8, 671.83)),  # joint 3: about world x through the elbow
        ("dq4", "z", (149.09, 452.12, 0)),  # joint 4: about the vertical forearm axis
    ],
)
def test_single_rotation_errors_rotate_tcp_about_hand_derived_axes(chain, name, axis, centre_mm):
    a = 0.01
    q = torch.zeros(6, dtype=torch.float64)
    p0 = (tc.tcp_position(chain, q) * 1000).tolist()
    c = centre_mm
    rel = [p0[i] - c[i] for i in range(3)]
    expect = [u + v for u, v in zip(_rot(axis, a, rel), c)]
    p = tc.tcp_position(chain, q, chain.errors_from_dict({name: a})) * 1000
    torch.testing.assert_close(p, torch.tensor(expect, dtype=torch.float64), atol=1e-9, rtol=0)


# ---- independent formulations --------------------------------------------------------------
def _dh_puma_tcp(q):
    """Standard DH (Robotics Toolbox convention, as its Puma560) with the scenario's lengths;
    theta_i = q_i + offset_i, A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha), then the tool point."""
    table = [  # offset, d, a, alpha
        (math.pi / 2, 0.67183, 0.0, math.pi / 2),
        (0.0, 0.0, 0.4318, 0.0),
        (0.0, 0.14909, 0.02032, -math.pi / 2),
        (0.0, 0.43307, 0.0, math.pi / 2),
        (0.0, 0.0, 0.0, -math.pi / 2),
        (0.0, 0.0, 0.0, 0.0),
    ]
    q = np.asarray(q, dtype=float)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i, (off, d, a, al) in enumerate(table):
        th = q[..., i] + off
        c, s, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        A = np.zeros(q.shape[:-1] + (4, 4))
        A[..., 0, :] = np.stack([c, -s * ca, s * sa, a * c], -1)
        A[..., 1, :] = np.stack([s, c * ca, -c * sa, a * s], -1)
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3], A[..., 3, 3] = sa, ca, d, 1.0
        T = T @ A
    tool = np.array([0.05, 0.0, 0.15625, 1.0])
    return (T @ tool)[..., :3]


def test_nominal_fk_equals_standard_dh(chain):
    q = random_q(chain, 2000, seed=1)
    p = tc.tcp_position(chain, q).numpy()
    assert np.abs(p - _dh_puma_tcp(q.numpy())).max() < 1e-12


def test_nominal_fk_equals_pytorch_kinematics_on_shipped_urdf(chain):
    pk = pytest.importorskip("pytorch_kinematics")
    urdf = (resources.files("torchcal") / "data" / "puma560_paper.urdf").read_text()
    pchain = pk.build_serial_chain_from_urdf(urdf, "tool").to(dtype=torch.float64)
    q = random_q(chain, 2000, seed=2)
    T_pk = pchain.forward_kinematics(q).get_matrix()
    T = tc.forward_kinematics(chain, q)
    # pytorch-kinematics parses URDF numbers in float32: ~6e-8 relative on ~1 m of arm
    assert (T_pk - T).abs().max() < 2e-7


def test_shipped_urdf_is_the_current_nominal_table(chain):
    shipped = (resources.files("torchcal") / "data" / "puma560_paper.urdf").read_text()
    assert shipped == chain_to_urdf(chain)


def test_urdf_with_errors_folded_in_matches_true_robot(chain, true_errors):
    pk = pytest.importorskip("pytorch_kinematics")
    pchain = pk.build_serial_chain_from_urdf(chain_to_urdf(chain, true_errors), "tool").to(dtype=torch.float64)
    q = random_q(chain, 500, seed=3)
    T = tc.forward_kinematics(chain, q, true_errors)
    assert (pchain.forward_kinematics(q).get_matrix() - T).abs().max() < 1e-6


# ---- batching and dtypes -------------------------------------------------------------------
def test_batch_equals_loop(chain, true_errors):
    q = random_q(chain, 12, seed=4).reshape(3, 4, 6)
    E = true_errors * torch.linspace(0.5, 1.5, 3, dtype=torch.float64)[:, None]
    batched = tc.forward_kinematics(chain, q, E[:, None, :])
    # the same arithmetic in another layout (vectorised or not): rounding of ~1 m positions and unit
    # rotations over some 30 elementary transforms, 1000 eps |T| (2e-13 m); robots' errors swapped: ~1e-3 m
    tol = 1e3 * EPS * float(batched.abs().max())
    for b in range(3):
        for n in range(4):
            torch.testing.assert_close(batched[b, n], tc.forward_kinematics(chain, q[b, n], E[b]), rtol=0, atol=tol)


@pytest.mark.parametrize("qshape, eshape", [((), ()), ((5,), ()), ((2, 3), (2, 1)), ((4, 1, 2), (3, 1)), ((1,), (7,))])
def test_any_leading_shape_broadcasts(chain, true_errors, qshape, eshape):
    q = random_q(chain, 1, seed=5)[0].expand(qshape + (6,))
    e = true_errors.expand(eshape + (30,))
    out = tc.tcp_position(chain, q, e)
    assert out.shape == torch.broadcast_shapes(qshape, eshape) + (3,)
    torch.testing.assert_close(out.reshape(-1, 3)[0], tc.tcp_position(chain, q.reshape(-1, 6)[0], true_errors))


def test_float32_follows_inputs(chain):
    q = random_q(chain, 10, seed=6)
    p32 = tc.tcp_position(chain, q.float())
    assert p32.dtype == torch.float32
    assert (p32.double() - tc.tcp_position(chain, q)).abs().max() < 1e-5


def test_gradients_at_exactly_zero_error_are_finite(chain):
    q = random_q(chain, 8, seed=7).requires_grad_(True)
    e = torch.zeros(30, dtype=torch.float64, requires_grad=True)
    T = tc.forward_kinematics(chain, q, e)
    gq, ge = torch.autograd.grad(T.sum(), (q, e))
    assert torch.isfinite(gq).all() and torch.isfinite(ge).all()
    assert ge.abs().sum() > 0


def test_q1_joint_value_changes_the_pose_but_a_parameter_override_works():
    moved = tc.puma560(nominal={"px2": 0.5})
    q = torch.zeros(6, dtype=torch.float64)
    torch.testing.assert_close(tc.tcp_position(moved, q)[1], torch.tensor(0.50212 - 0.4318 + 0.5, dtype=torch.float64))
    flange = tc.puma560(tool="flange")
    torch.testing.assert_close(tc.tcp_position(flange, q) * 1000,
                               torch.tensor([149.09, 452.12, 671.83 + 433.07 + 56.25], dtype=torch.float64))
    based = tc.puma560(base=(0.1, 0, 0, 0, 0, 0))
    torch.testing.assert_close(tc.tcp_position(based, q)[0], torch.tensor(0.24909, dtype=torch.float64))


# ---- bad input -------------------------------------------------------------------------------
def test_bad_inputs_say_what_was_wrong(chain):
    q = torch.zeros(32, 7, dtype=torch.float64)
    with pytest.raises(ShapeError, match=r"q must have shape \(\.\.\., 6\).*got \(32, 7\)"):
        tc.tcp_position(chain, q)
    with pytest.raises(TypeError, match="floating-point"):
        tc.tcp_position(chain, torch.zeros(6, dtype=torch.long))
    with pytest.raises(NonFiniteError, match="q holds 1 non-finite"):
        tc.tcp_position(chain, torch.tensor([0, 0, float("nan"), 0, 0, 0], dtype=torch.float64))
    with pytest.raises(ShapeError, match="errors must have shape"):
        tc.tcp_position(chain, torch.zeros(6, dtype=torch.float64), torch.zeros(27, dtype=torch.float64))
    with pytest.raises(ShapeError, match="do not broadcast"):
        tc.tcp_position(chain, torch.zeros(4, 6, dtype=torch.float64), torch.zeros(3, 30, dtype=torch.float64))
    with pytest.raises(UnknownParameterError, match=r"\['dpz9'\].*valid names are"):
        chain.errors_from_dict({"dpz9": 1.0})
    with pytest.raises(JointLimitError, match="joint 2 = 250.000 deg"):
        tc.tcp_position(chain, q_deg(0, 250, 0, 0, 0, 0), enforce_limits=True)
    with pytest.raises(ValueError, match="eq25 must be"):
        tc.puma560(eq25="x")


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=6, max_size=6))
def test_fk_equals_dh_for_any_joint_angles(q):
    chain = tc.puma560()
    qt = torch.tensor(q, dtype=torch.float64)
    assert np.abs(tc.tcp_position(chain, qt).numpy() - _dh_puma_tcp(qt.numpy())).max() < 1e-12
