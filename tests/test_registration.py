"""Closed-form registration: exact recovery on noise-free synthetic data with a large instrument-to-base
transform, errors of the noise's order with noise, shape checks, and one real data set."""

import math
from pathlib import Path

import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcal.errors import ShapeError
from torchcal.registration import average_rotation, kabsch, register_points, register_pose

DT = torch.float64
DATA = Path(__file__).resolve().parents[1] / "data" / "real"


def frame(R, t):
    T = torch.eye(4, dtype=DT)
    T[:3, :3] = torch.as_tensor(R, dtype=DT)
    T[:3, 3] = torch.as_tensor(t, dtype=DT)
    return T


def rotvec(v):
    return torch.as_tensor(Rotation.from_rotvec(v).as_matrix(), dtype=DT)


def big_transform():
    """150 deg about a tilted axis and a ~3.5 m translation: far from identity."""
    axis = torch.tensor([1.0, 2.0, -0.7], dtype=DT)
    axis = axis / axis.norm()
    t = torch.tensor([2.1, -2.6, 0.9], dtype=DT)
    assert 3.3 < float(t.norm()) < 3.6
    return frame(rotvec((axis * math.radians(150)).numpy()), t)


def flange_poses(n, seed=0, spread_deg=None):
    """Flange frames in the base: positions in a 0.8 m cube, orientations random (or within spread_deg of
    a tool pointing down, as a real robot's campaign)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g, dtype=DT) * 0.8 + torch.tensor([-0.4, -0.4, 0.3], dtype=DT)
    if spread_deg is None:
        R = torch.as_tensor(Rotation.random(n, random_state=seed).as_matrix(), dtype=DT)
    else:
        v = (torch.rand(n, 3, generator=g, dtype=DT) * 2 - 1) * math.radians(spread_deg)
        R = torch.as_tensor((Rotation.from_euler("x", 180, degrees=True) * Rotation.from_rotvec(v.numpy()))
                            .as_matrix(), dtype=DT)
    T = torch.eye(4, dtype=DT).repeat(n, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    return T


def rot_angle(R):
    return float(torch.arccos(((torch.diagonal(R, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)).max())


def apply(T, P):
    return P @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


# ------------------------------------------------------------------ kabsch

def test_kabsch_exact_large_transform():
    T = big_transform()
    A = torch.randn(25, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    R, t = kabsch(A, apply(T, A))
    torch.testing.assert_close(R, T[:3, :3], rtol=0, atol=1e-12)
    torch.testing.assert_close(t, T[:3, 3], rtol=0, atol=1e-12)
    assert R.dtype == DT and abs(float(torch.linalg.det(R)) - 1) < 1e-12


def test_kabsch_batched_and_weighted():
    g = torch.Generator().manual_seed(2)
    Rs = torch.as_tensor(Rotation.random(5, random_state=3).as_matrix(), dtype=DT)
    ts = torch.randn(5, 3, generator=g, dtype=DT) * 2
    A = torch.randn(5, 12, 3, generator=g, dtype=DT)
    B = A @ Rs.transpose(-1, -2) + ts[:, None]
    R, t = kabsch(A, B)
    assert R.shape == (5, 3, 3) and t.shape == (5, 3)
    torch.testing.assert_close(R, Rs, rtol=0, atol=1e-12)
    torch.testing.assert_close(t, ts, rtol=0, atol=1e-12)
    # outliers with zero weight are ignored
    B_bad = B.clone()
    B_bad[:, :3] += 10.0
    w = torch.ones(12, dtype=DT)
    w[:3] = 0
    R, t = kabsch(A, B_bad, weights=w)
    torch.testing.assert_close(R, Rs, rtol=0, atol=1e-12)
    torch.testing.assert_close(t, ts, rtol=0, atol=1e-12)


def test_kabsch_reflection_gives_proper_rotation():
    A = torch.randn(10, 3, generator=torch.Generator().manual_seed(4), dtype=DT)
    B = A * torch.tensor([1.0, 1.0, -1.0], dtype=DT)          # a mirror image: best *proper* rotation
    R, _ = kabsch(A, B)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-12
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=DT), rtol=0, atol=1e-12)


def test_kabsch_noise_of_noise_order():
    T = big_transform()
    g = torch.Generator().manual_seed(5)
    A = torch.rand(200, 3, generator=g, dtype=DT) - 0.5            # a 1 m cube
    sigma = 1e-5
    R, t = kabsch(A, apply(T, A) + sigma * torch.randn(200, 3, generator=g, dtype=DT))
    assert rot_angle(R.T @ T[:3, :3]) < 10 * sigma                  # rad, lever ~0.5 m
    assert float((t - T[:3, 3]).norm()) < 10 * sigma * 3.5          # t is carried ~3.5 m


@pytest.mark.parametrize("A, B, w, match", [
    (torch.zeros(5, 2), torch.zeros(5, 2), None, "A must have shape"),
    (torch.zeros(5, 3), torch.zeros(4, 3), None, "B must have the shape"),
    (torch.zeros(2, 3), torch.zeros(2, 3), None, "at least 3 points"),
    (torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(4), "weights must have shape"),
])
def test_kabsch_shape_errors(A, B, w, match):
    with pytest.raises(ShapeError, match=match):
        kabsch(A.double(), B.double(), w if w is None else w.double())


# ------------------------------------------------------------------ average_rotation

def test_average_rotation():
    R0 = big_transform()[:3, :3]
    d = [rotvec([0.1, 0, 0]), rotvec([-0.1, 0, 0]), rotvec([0, 0.05, 0]), rotvec([0, -0.05, 0])]
    Rs = torch.stack([R0 @ x for x in d])
    torch.testing.assert_close(average_rotation(Rs), R0, rtol=0, atol=1e-12)
    batch = torch.stack([Rs, Rs.transpose(-1, -2)])
    out = average_rotation(batch)
    assert out.shape == (2, 3, 3)
    torch.testing.assert_close(out[1], R0.T, rtol=0, atol=1e-12)
    with pytest.raises(ShapeError, match="Rs must have shape"):
        average_rotation(torch.zeros(4, 3, 2, dtype=DT))


# ------------------------------------------------------------------ register_pose

def pose_case(n=40, seed=0, spread_deg=None):
    T_ib = big_transform()
    F = flange_poses(n, seed, spread_deg)
    tool = frame(Rotation.from_euler("xyz", [5, -8, 30], degrees=True).as_matrix(), [0.01, -0.02, 0.109])
    return T_ib, F, tool, T_ib @ F @ tool


def off_tool(tool):
    """A start ~20 mm and ~10 deg from the true tool."""
    t0 = tool.clone()
    t0[:3, 3] += torch.tensor([0.012, -0.010, 0.012], dtype=DT)          # 19.4 mm
    t0[:3, :3] = t0[:3, :3] @ rotvec([0.10, 0.12, -0.08])               # 10.5 deg
    return t0


@pytest.mark.parametrize("spread_deg", [None, 25.0])
def test_register_pose_exact(spread_deg):
    T_ib, F, tool, M = pose_case(spread_deg=spread_deg)
    t0 = off_tool(tool)
    assert 0.019 < float((t0[:3, 3] - tool[:3, 3]).norm()) < 0.021
    assert 9.5 < math.degrees(rot_angle(t0[:3, :3].T @ tool[:3, :3])) < 11
    T_est, tool_est = register_pose(F, M, t0)
    torch.testing.assert_close(T_est, T_ib, rtol=0, atol=1e-9)
    torch.testing.assert_close(tool_est, tool, rtol=0, atol=1e-9)
    T_est, tool_est = register_pose(F, M, None)                        # from identity too
    torch.testing.assert_close(T_est, T_ib, rtol=0, atol=1e-9)
    torch.testing.assert_close(tool_est, tool, rtol=0, atol=1e-9)


def test_register_pose_noise():
    T_ib, F, tool, M = pose_case(n=200, seed=1)
    g = torch.Generator().manual_seed(7)
    sigma_p, sigma_r = 2e-5, 2e-5                                         # 0.02 mm, 0.001 rad
    noisy = M.clone()
    noisy[:, :3, 3] += sigma_p * torch.randn(200, 3, generator=g, dtype=DT)
    for i in range(200):
        noisy[i, :3, :3] = noisy[i, :3, :3] @ rotvec((sigma_r * torch.randn(3, generator=g, dtype=DT)).numpy())
    T_est, tool_est = register_pose(F, noisy, off_tool(tool))
    assert float((T_est[:3, 3] - T_ib[:3, 3]).norm()) < 20 * sigma_p
    assert rot_angle(T_est[:3, :3].T @ T_ib[:3, :3]) < 10 * sigma_p
    assert float((tool_est[:3, 3] - tool[:3, 3]).norm()) < 10 * sigma_p
    assert rot_angle(tool_est[:3, :3].T @ tool[:3, :3]) < 5 * sigma_r


def test_register_pose_shape_errors():
    _, F, tool, M = pose_case(n=5)
    with pytest.raises(ShapeError, match="flange must have shape"):
        register_pose(F[:, :3], M)
    with pytest.raises(ShapeError, match=r"measured must have shape \(5, 4, 4\)"):
        register_pose(F, M[:4])
    with pytest.raises(ShapeError, match="tool0 must have shape"):
        register_pose(F, M, tool[:3])


def test_register_pose_real_ur10():
    """Series C with the commanded poses as flange frames: the registration-only fit of the data sheet
    (0.90 mm mean), the T-Mac origin ~93 mm along flange z, the tracker ~3.8 m away."""
    from torchcal.readers import read_ipa

    m = read_ipa(DATA / "ipa_ur10" / "Series_C" / "measurements_random_poses.csv")
    goal = m.meta["goal"]
    G = torch.eye(4, dtype=DT).repeat(len(m), 1, 1)
    G[:, :3, :3] = torch.as_tensor(Rotation.from_euler("xyz", goal[:, 3:].numpy()).as_matrix(), dtype=DT)
    G[:, :3, 3] = goal[:, :3]
    F = G @ torch.linalg.inv(m.tool_nominal)          # Goal = base * flange * tool_nominal
    T_ib, tool = register_pose(F, m.poses, None)
    err = ((T_ib @ F @ tool)[:, :3, 3] - m.poses[:, :3, 3]).norm(dim=1)
    assert float(err.mean()) < 1.2e-3 and float(err.max()) < 3e-3
    assert 0.090 < float(tool[2, 3]) < 0.096 and float(tool[:2, 3].norm()) < 2e-3
    assert 3.6 < float(T_ib[:3, 3].norm()) < 4.0


# ------------------------------------------------------------------ register_points

MARKERS = torch.tensor([[0.05, 0.0, 0.01], [0.0, 0.05, 0.02], [-0.05, 0.0, 0.0], [0.01, -0.045, 0.03]],
                       dtype=DT)


def points_case(n=40, seed=0, spread_deg=None):
    T_ib = big_transform()
    F = flange_poses(n, seed, spread_deg)
    return T_ib, F, apply(T_ib @ F, MARKERS[None].expand(n, -1, -1))


@pytest.mark.parametrize("spread_deg", [None, 25.0])
def test_register_points_exact(spread_deg):
    T_ib, F, P = points_case(spread_deg=spread_deg)
    assert P.shape == (40, 4, 3)
    for start in (None, MARKERS + 0.015):
        T_est, mk = register_points(F, P, start)
        torch.testing.assert_close(T_est, T_ib, rtol=0, atol=1e-9)
        torch.testing.assert_close(mk, MARKERS, rtol=0, atol=1e-9)


def test_register_points_noise():
    T_ib, F, P = points_case(n=200, seed=2)
    sigma = 1e-4                                                           # 0.1 mm
    noisy = P + sigma * torch.randn(P.shape, generator=torch.Generator().manual_seed(3), dtype=DT)
    T_est, mk = register_points(F, noisy)
    assert float((T_est[:3, 3] - T_ib[:3, 3]).norm()) < 10 * sigma
    assert rot_angle(T_est[:3, :3].T @ T_ib[:3, :3]) < 5 * sigma
    assert float((mk - MARKERS).norm(dim=1).max()) < 5 * sigma
    rms = float((apply(T_est @ F, mk[None].expand(200, -1, -1)) - noisy).pow(2).sum(-1).mean().sqrt())
    assert rms < 2 * sigma * math.sqrt(3)


def test_register_points_shape_errors():
    _, F, P = points_case(n=6)
    with pytest.raises(ShapeError, match=r"measured must have shape \(6, K, 3\)"):
        register_points(F, P[:, :, :2])
    with pytest.raises(ShapeError, match=r"tool0 must have shape \(4, 3\)"):
        register_points(F, P, MARKERS[:3])
    with pytest.raises(ShapeError, match="flange must have shape"):
        register_points(F[0], P)
