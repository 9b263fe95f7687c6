"""Fixed-point data (no instrument, :mod:`torchcal.fixed_points`): the rows against a hand computation, their
Jacobian against finite differences, the base frame's gauge, recovery of a known robot from simulated
ball-in-socket data (inverse kinematics written here, independent of torchcal.plan), batches against one
problem at a time, the refusals, and Measurements.subset of such data.

Expected values never come from the code under test: numpy by hand, central differences, the truth of a
simulation, or a rigid motion built here."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchcal.builders import urdf_chain
from torchcal.calibrate import calibrate
from torchcal.errors import ShapeError
from torchcal.evaluate import evaluate
from torchcal.fixed_point_fit import fixed_point_reduction, stack
from torchcal.fixed_points import FixedPoints, consistency, distance_errors
from torchcal.identifiability import data_reduction
from torchcal.identify import identify
from torchcal.measurement_setup import MeasurementSetup
from torchcal.measurements import Measurements
from torchcal.model import CalibrationModel
from torchcal.readers.mukca import read_mukca, select_placements

from .conftest import EPS, assert_same_fit, converged_tol, scaled

MUKCA = Path(__file__).resolve().parents[1] / "data" / "real" / "mukca"
PANDA_URDF = MUKCA / "urdf" / "panda.urdf"
REACH = 1.2  # m: no predicted Panda ball centre lies farther from the base origin (0.333 + 0.316 + 0.384 + 0.24)

# the base frame: the origin of the first joint (a rigid motion of everything) and its offset (a rotation about
# the base z axis) -- pure gauge of fixed-point data (data sheet, "Unobservable")
GAUGE = tuple(f"panda_joint1.{a}" for a in ("x", "y", "z", "rx", "ry", "rz", "q"))
# exact gauge by the URDF's structure too: panda_joint2's origin z is a translation along the joint-1 axis,
# its ry (about -z of panda_link1 after the origin's roll of -90 deg) a rotation about that axis
GAUGE_BY_STRUCTURE = ("panda_joint2.z", "panda_joint2.ry")
# parameters a ball-in-socket calibration of the Panda determines: x, y, rx, rz of each joint origin (z and ry
# duplicate the previous joint's axis and offset), the tool point across the last axis
SUPPORT = tuple(f"panda_joint{j}.{a}" for j in (2, 3, 4, 5) for a in ("x", "y", "rx", "rz")) + (
    "panda_joint6.x", "panda_joint6.y", "panda_joint6.rx", "panda_joint7.x", "panda_joint7.y", "tool.x", "tool.y")


@pytest.fixture(scope="module")
def panda():
    return urdf_chain(PANDA_URDF, "ball_link", base="panda_link0")


@pytest.fixture(scope="module")
def model(panda):
    return CalibrationModel(panda, MeasurementSetup("fixed_point"))


@pytest.fixture(scope="module")
def panda_3():
    return read_mukca(MUKCA / "data" / "panda_3")


def _fp(q, point_id, labels, distances, names=None):
    q = torch.as_tensor(q, dtype=torch.float64)
    names = names or tuple(f"q{j}" for j in range(1, q.shape[1] + 1))
    return Measurements(joint_names=tuple(names), q=q, kind="fixed_point",
                        point_id=torch.as_tensor(point_id, dtype=torch.long), point_labels=tuple(labels),
                        distances=tuple(distances), source="test")


# ------------------------------------------------------------------ 1. the rows by hand

def _hand_rows(p, pid, K, distances, weight=None):
    """numpy: the centred points, the weighted distance errors, per-point RMS, pooled RMS, distance errors."""
    pid = np.asarray(pid)
    counts = np.bincount(pid, minlength=K)
    means = np.array([p[pid == k].mean(0) if counts[k] else np.full(3, np.nan) for k in range(K)])
    centred = p - means[pid]
    err = np.array([np.linalg.norm(means[i] - means[j]) - d for i, j, d in distances])
    w = np.array([math.sqrt(counts[i] + counts[j]) if weight is None else weight for i, j, _ in distances])
    per_point = np.array([math.sqrt((centred[pid == k] ** 2).sum(-1).mean()) if counts[k] else np.nan
                          for k in range(K)])
    pooled = math.sqrt((centred ** 2).sum() / len(pid))
    return np.concatenate([centred.ravel(), w * err]), per_point, pooled, err


def test_rows_consistency_and_distance_errors_by_hand():
    rng = np.random.default_rng(11)
    pid = [0, 1, 0, 2, 1, 0, 2]
    dist = ((0, 1, 0.05), (1, 2, 0.07))
    data = _fp(np.zeros((7, 1)), pid, ("a", "b", "c"), dist)
    p = np.array([0.5, -0.2, 0.3]) + 0.03 * rng.standard_normal((7, 3))  # m
    pt = torch.tensor(p)[None]
    atol = 16 * EPS * np.abs(p).max() * math.sqrt(7)  # rounding of the means and of centring 0.5 m points
    for weight in (None, 0.3, 0.0):
        want, per_point, pooled, err = _hand_rows(p, pid, 3, dist, weight)
        got = FixedPoints.of(data, distance_weight=weight).rows(pt)
        assert got.shape == (1, 3 * 7 + 2)
        np.testing.assert_allclose(got[0].numpy(), want, rtol=0, atol=atol)
    w = FixedPoints.of(data).pair_weight[0].numpy()
    np.testing.assert_array_equal(w, [math.sqrt(3 + 2), math.sqrt(2 + 2)])  # sqrt(N_i + N_j)
    F = FixedPoints.of(data)
    c, pooled_got = consistency(pt, F)
    np.testing.assert_allclose(c[0].numpy(), per_point, rtol=0, atol=atol)
    np.testing.assert_allclose(float(pooled_got[0]), pooled, rtol=0, atol=atol)
    np.testing.assert_allclose(distance_errors(pt, F)[0].numpy(), err, rtol=0, atol=atol)
    # a point without samples has no consistency (NaN), and rows of the others are unchanged
    F4 = FixedPoints.of(_fp(np.zeros((7, 1)), pid, ("a", "b", "c", "unused"), dist))
    c4, pooled4 = consistency(pt, F4)
    assert bool(torch.isnan(c4[0, 3])) and not bool(torch.isnan(c4[0, :3]).any())
    np.testing.assert_allclose(F4.rows(pt)[0].numpy(), _hand_rows(p, pid, 3, dist)[0], rtol=0, atol=atol)
    np.testing.assert_allclose(float(pooled4[0]), pooled, rtol=0, atol=atol)


def test_padded_batch_rows_are_each_problems_rows_and_zeros():
    """Two problems of 4 and 7 samples, 2 and 3 points, 1 and 2 distances in one padded batch: each problem's
    rows by hand at its samples, zero rows for padding samples (whatever their points) and padding distances."""
    rng = np.random.default_rng(12)
    small = _fp(np.zeros((4, 1)), [1, 0, 1, 0], ("u", "v"), ((0, 1, 0.05),))
    big = _fp(np.zeros((7, 1)), [0, 1, 0, 2, 1, 0, 2], ("a", "b", "c"), ((0, 1, 0.05), (2, 1, 0.04)))
    F = FixedPoints.of([small, big])
    assert (F.batch, F.n_samples, F.n_points, F.n_distances) == (2, 7, 3, 2)
    p = np.array([0.4, 0.1, 0.2]) + 0.02 * rng.standard_normal((2, 7, 3))
    p[0, 4:] = 1e3  # padding samples: large values that must not leak into any row
    rows = F.rows(torch.tensor(p))
    atol = 16 * EPS * 1e3
    want0 = _hand_rows(p[0, :4], [1, 0, 1, 0], 2, small.distances)[0]
    np.testing.assert_allclose(rows[0, :12].numpy(), want0[:12], rtol=0, atol=atol)
    assert bool((rows[0, 12:21] == 0).all()) and float(rows[0, 22]) == 0.0
    np.testing.assert_allclose(float(rows[0, 21]), want0[12], rtol=0, atol=atol)
    np.testing.assert_allclose(rows[1].numpy(), _hand_rows(p[1], big.point_id.tolist(), 3, big.distances)[0],
                               rtol=0, atol=16 * EPS * math.sqrt(7))
    c, pooled = consistency(torch.tensor(p), F)
    _, per_point, pooled0, err0 = _hand_rows(p[0, :4], [1, 0, 1, 0], 2, small.distances)
    np.testing.assert_allclose(c[0, :2].numpy(), per_point, rtol=0, atol=atol)
    assert bool(torch.isnan(c[0, 2]))
    np.testing.assert_allclose(float(pooled[0]), pooled0, rtol=0, atol=atol)  # over the 4 real samples
    de = distance_errors(torch.tensor(p), F)
    np.testing.assert_allclose(float(de[0, 0]), err0[0], rtol=0, atol=atol)
    assert bool(torch.isnan(de[0, 1]))


# ------------------------------------------------------------------ 2. the Jacobian against finite differences

@pytest.mark.parametrize("method", ["twist", "autograd"])
def test_jacobian_matches_central_differences(model, panda_3, method):
    """Real MUKCa rows (5 of each socket of two placements), at a random nonzero parameter vector; length and
    angle columns of every joint, the gauge, the offsets and the tool."""
    data = panda_3.subset([i for k in range(4) for i in (panda_3.point_id == k).nonzero()[:5, 0].tolist()])
    F = FixedPoints.of(data)
    q = data.q[None]
    x = 1e-3 * torch.randn(1, model.n_params, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    names = ["panda_joint1.rx", "panda_joint1.y", "panda_joint2.x", "panda_joint3.rz", "panda_joint4.q",
             "panda_joint5.ry", "panda_joint6.y", "panda_joint7.rx", "tool.x", "tool.z"]
    cols = model.param_index(names)
    r, J = model.residual_and_jacobian(q, x, F, cols, method=method)
    r_ref = model.residual(q, x, F)
    assert J.shape == (1, 3 * len(data) + 2, len(cols))
    h = 1e-6  # m or rad
    fd = []
    for c in cols:
        xp, xm = x.clone(), x.clone()
        xp[0, c] += h
        xm[0, c] -= h
        fd.append((model.residual(q, xp, F) - model.residual(q, xm, F)) / (2 * h))
    fd = torch.stack(fd, -1)
    # rounding: each row is computed to ~16 eps of the 1 m points (times the distance weight), divided by 2h;
    # truncation h^2/6 |f'''|: <= 2 REACH for the sample rows (the point and the mean turn on radii <= REACH),
    # w 3 b^3 / d^2 for a distance row of weight w, distance d, moved at b (m per unit) by the parameter
    w = float(F.pair_weight.max())
    b = float(fd.abs().max())
    tol = 16 * EPS * REACH * w / h + h ** 2 * (2 * REACH + w * 3 * b ** 3 / 0.05 ** 2) / 6
    err = (J - fd).abs().amax()
    assert float(err) <= tol, f"Jacobian vs central differences: {float(err):.2e} > {tol:.2e}"
    assert float(J.abs().amax()) > 1e6 * tol  # the comparison means something
    np.testing.assert_allclose(r.numpy(), r_ref.numpy(), rtol=0, atol=4 * EPS * REACH * w)
    r3, J3 = model.residual_and_jacobian(q, x, F, cols, out_scale=1e3, method=method)  # mm
    np.testing.assert_allclose(r3.numpy(), 1e3 * r.numpy(), rtol=1e-13, atol=1e3 * 4 * EPS * REACH * w)
    np.testing.assert_allclose(J3.numpy(), 1e3 * J.numpy(), rtol=1e-13, atol=1e3 * 4 * EPS * REACH * w)


# ------------------------------------------------------------------ 3. the gauge, found and named

def _kabsch(a, b):
    """``(R, t)`` minimising ``|R a_i + t - b_i|`` (numpy, SVD)."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _off_rotations(col, centred):
    """How far a Jacobian column's sample rows lie from the span of the rotations of all points about their means,
    ``w x (p_n - m_k)`` (built by hand), and the largest of its distance rows."""
    N = centred.shape[0]
    G = np.stack([np.cross(np.eye(3)[a], centred).ravel() for a in range(3)], 1)  # (3N, 3)
    s = col[:3 * N]
    coef = np.linalg.lstsq(G, s, rcond=None)[0]
    return np.linalg.norm(s - G @ coef), np.abs(col[3 * N:]).max()


def test_base_frame_is_found_and_named_unobserved(model, panda_3):
    data = select_placements(panda_3, ["backcenter", "frontcenter", "frontright"])
    data = data.subset(torch.arange(0, len(data), 2))  # every other row: 100 samples
    F = FixedPoints.of(data)
    red = fixed_point_reduction(model, "geometric", data.q, F)
    for n in GAUGE + GAUGE_BY_STRUCTURE:
        assert n in red.unobserved, f"{n} not named unobserved: {red.unobserved}"
        assert n not in red.kept
    assert set(red.unobserved) <= set(red.removed)
    assert data_reduction(model, data.q, F, params=list(model.names)).unobserved == red.unobserved
    # independently: by central differences, every gauge column moves the sample rows only by a rotation of all
    # points about their means and leaves the distances alone; a joint-3 length does not
    q, x0 = data.q[None], model.zeros()[None]
    centred = (FixedPoints.of(data).rows(model.predict(q, x0)[..., 0, :])[0, :3 * len(data)]
               .reshape(-1, 3).numpy())
    h = 1e-6

    def fd(n):
        c = model.names.index(n)
        xp, xm = x0.clone(), x0.clone()
        xp[0, c] += h
        xm[0, c] -= h
        return ((model.residual(q, xp, F) - model.residual(q, xm, F)) / (2 * h))[0].numpy()

    ref = fd("panda_joint3.x")
    assert max(_off_rotations(ref, centred)) > 0.1 * np.linalg.norm(ref)
    tol = 16 * EPS * REACH * float(F.pair_weight.max()) / h * math.sqrt(len(ref))  # rounding of the differences
    assert tol < 1e-6 * np.linalg.norm(ref)
    for n in GAUGE + GAUGE_BY_STRUCTURE:
        off, dist = _off_rotations(fd(n), centred)
        assert off <= tol and dist <= tol, (n, off, dist, tol)


def test_rigid_motion_of_the_base_changes_the_rows_only_by_its_rotation(model, panda_3):
    data = select_placements(panda_3, ["backleft", "frontcenter"])
    F = FixedPoints.of(data)
    g = torch.Generator().manual_seed(5)
    x = model.zeros()
    for n in GAUGE:  # a large base error: up to 5 cm and 0.3 rad
        size = 0.05 if n.split(".")[1] in ("x", "y", "z") else 0.3
        x[model.names.index(n)] = size * (2 * float(torch.rand(1, generator=g, dtype=torch.float64)) - 1)
    q = data.q[None]
    p0 = model.predict(q, model.zeros()[None])[0, :, 0].numpy()
    p1 = model.predict(q, x[None])[0, :, 0].numpy()
    R, t = _kabsch(p0, p1)
    atol = 32 * EPS * REACH
    np.testing.assert_allclose(p0 @ R.T + t, p1, rtol=0, atol=atol)  # the base parameters are a rigid motion
    assert np.abs(p1 - p0).max() > 0.01
    N = len(data)
    Rh = _random_rotation(7)
    for R_, p_moved in ((R, p1),  # moved by the base parameters
                        (Rh, p0 @ Rh.T + np.array([0.3, -0.1, 0.2]))):  # moved by hand
        r0 = F.rows(torch.tensor(p0)[None])[0].numpy()
        r1 = F.rows(torch.tensor(p_moved)[None])[0].numpy()
        np.testing.assert_allclose(r1[:3 * N].reshape(N, 3), r0[:3 * N].reshape(N, 3) @ R_.T, rtol=0, atol=atol)
        w = float(F.pair_weight.max())
        np.testing.assert_allclose(r1[3 * N:], r0[3 * N:], rtol=0, atol=w * atol)
        bound = 2 * np.linalg.norm(r0) * math.sqrt(len(r0)) * w * atol
        assert abs(np.dot(r1, r1) - np.dot(r0, r0)) <= bound
        assert np.linalg.norm(r0) > 1e-3  # real data: the rows are not zero (8 mm of scatter at the nominal)


def _random_rotation(seed):
    Q, Rr = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    Q = Q * np.sign(np.diag(Rr))
    return Q if np.linalg.det(Q) > 0 else -Q


# ------------------------------------------------------------------ 4. recovery from simulated socket data

IK_TOL = 1e-14  # m: a simulated sample's true ball centre is this close to its socket
N_SOCKET = 20  # samples a socket
SIGMA = 5e-5  # m per axis: the noise of the noisy variant


def _ik(model, x, targets, q, n_iter, lim=None):
    """Damped least squares (Levenberg: ``dq = J^T (J J^T + 1e-6 I)^-1 e``, steps at most 0.3 rad) on
    ``model.predict`` with autograd joint Jacobians, every sample at once: ``q (S, n)`` -> the true model's
    ball centres at ``targets (S, 3)``; with ``lim`` the joints are kept inside the limits."""
    for _ in range(n_iter):
        qv = q.clone().requires_grad_(True)
        p = model.predict(qv, x)[:, 0, :]
        J = torch.stack([torch.autograd.grad(p[:, c].sum(), qv, retain_graph=c < 2)[0] for c in range(3)], 1)
        e = (targets - p).detach()
        A = J @ J.transpose(1, 2) + 1e-6 * torch.eye(3, dtype=q.dtype)
        dq = (J.transpose(1, 2) @ torch.linalg.solve(A, e[..., None]))[..., 0]
        dq = dq * (0.3 / dq.norm(dim=-1, keepdim=True)).clamp(max=1.0)
        q = q + dq
        if lim is not None:
            q = torch.minimum(torch.maximum(q, lim[:, 0]), lim[:, 1])
    return q.detach(), (model.predict(q, x)[:, 0, :] - targets).norm(dim=-1)


@pytest.fixture(scope="module")
def sockets(panda, model):
    """A true Panda (0.1-0.5 mm / mrad errors on SUPPORT and on the base frame), 5 placements of a two-socket tool
    (centres 50 mm apart, somewhere in front of the robot), 20 configurations a socket whose TRUE ball centre is
    at the socket: from 48 random starts each, the first 20 that converged inside the limits (0.01 rad margin)."""
    g = torch.Generator().manual_seed(1)

    def u(lo, hi):
        return lo + (hi - lo) * float(torch.rand(1, generator=g, dtype=torch.float64))

    x_true = model.zeros()
    for n in SUPPORT + GAUGE:
        x_true[model.names.index(n)] = u(1e-4, 5e-4) * (1 if u(0, 1) < 0.5 else -1)
    targets = []
    for _ in range(5):
        c = torch.tensor([u(0.35, 0.6), u(-0.3, 0.3), u(0.05, 0.35)], dtype=torch.float64)
        a = u(0, 2 * math.pi)
        targets += [c, c + 0.05 * torch.tensor([math.cos(a), math.sin(a), 0.0], dtype=torch.float64)]
    targets = torch.stack(targets)
    lim = panda.limits_tensor()
    S = 48
    q0 = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(len(targets) * S, panda.n_joints, generator=g,
                                                          dtype=torch.float64)
    q, err = _ik(model, x_true, targets.repeat_interleave(S, 0), q0, 40, lim)
    q, err = q.reshape(len(targets), S, -1), err.reshape(len(targets), S)
    inside = ((q > lim[:, 0] + 0.01) & (q < lim[:, 1] - 0.01)).all(-1)
    picked = []
    for k in range(len(targets)):
        good = ((err[k] < IK_TOL) & inside[k]).nonzero()[:, 0][:N_SOCKET]
        assert len(good) == N_SOCKET, f"socket {k}: only {len(good)} IK solutions"
        picked.append(q[k, good])
    q = torch.cat(picked)
    pid = torch.arange(len(targets)).repeat_interleave(N_SOCKET)
    assert float((model.predict(q, x_true)[:, 0] - targets[pid]).norm(dim=-1).max()) < IK_TOL
    assert float(torch.pdist(q).min()) > 1e-3  # distinct configurations
    data = _fp(q, pid, [f"place{k // 2}/hole_{k % 2}" for k in range(len(targets))],
               [(2 * i, 2 * i + 1, 0.05) for i in range(len(targets) // 2)], names=panda.meta["joints"])
    return {"x": x_true, "targets": targets, "data": data}


def _split(data):
    """The first 4 placements for training, the fifth held out."""
    return data.subset((data.point_id < 8).nonzero()[:, 0]), data.subset((data.point_id >= 8).nonzero()[:, 0])


def test_noise_free_socket_data_recover_the_true_robot(panda, model, sockets):
    train, test = _split(sockets["data"])
    x_true = sockets["x"]
    cal = calibrate(panda, train, "geometric")
    assert set(SUPPORT) <= set(cal.params) and not set(GAUGE) & set(cal.params), cal.params
    fit = cal.fit
    # the data's error: the true robot's own rows on them (by hand; zero for perfect data, here IK_TOL at most), and
    # the rounding of every row (16 eps of the 1 m points, times the weight of a distance row). First order, that
    # moves the fit by |dr| / s_min scaled units and a prediction by at most cond |dr| (no row of the Jacobian is
    # longer than s_max); 10 times that at configurations the fit did not see
    p_true = model.predict(train.q, x_true)[:, 0].numpy()
    rows_true = _hand_rows(p_true, train.point_id.tolist(), train.n_points, train.distances)[0]
    w = np.array([math.sqrt(int((train.point_id == i).sum()) + int((train.point_id == j).sum()))
                  for i, j, _ in train.distances])
    assert np.abs(rows_true).max() <= 2 * w.max() * IK_TOL
    dr = math.sqrt(np.dot(rows_true, rows_true) + (16 * EPS * REACH) ** 2 * (3 * len(train) + np.dot(w, w)))  # m
    cond = float(fit.cond_scaled[0])
    assert math.isfinite(cond)
    s_min = fit.solver.singular_values[:, 0] / fit.cond_scaled
    idx = model.param_index(cal.params)
    z_err = ((cal.x - x_true)[idx] / fit.scale[0]).norm()
    z_tol = converged_tol(fit)[0] + 1e3 * dr / s_min[0]
    assert float(z_err) <= float(z_tol), f"identified parameters off the truth by {float(z_err):.2e} scaled units"
    assert float(scaled(fit).abs().max()) > 1e3 * float(z_tol)  # the truth is far from the nominal in these units
    tol_mm = 10 * cond * dr * 1e3
    s = evaluate(cal, test).summary()
    assert s["consistency_rms_mm"] <= tol_mm and s["consistency_max_mm"] <= tol_mm, (s, tol_mm)
    assert s["distance_error_mm"] <= tol_mm, (s, tol_mm)
    nominal = consistency(model.predict(test.q)[None, :, 0], FixedPoints.of(test))[0]
    assert float(nominal.mean()) * 1e3 > 1e4 * tol_mm  # the nominal robot is far off: the test is not vacuous
    # the calibrated robot is the true one up to a rigid motion of its base, anywhere in its joint space
    lim = panda.limits_tensor()
    g = torch.Generator().manual_seed(9)
    qr = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(200, panda.n_joints, generator=g, dtype=torch.float64)
    pt, pc = model.predict(qr, x_true)[:, 0].numpy(), model.predict(qr, cal.x)[:, 0].numpy()
    R, t = _kabsch(pc, pt)
    np.testing.assert_allclose(pc @ R.T + t, pt, rtol=0, atol=tol_mm * 1e-3)
    assert np.abs(pc - pt).max() > 1e-4  # but not in the base frame of the truth (its base errors are gauge)


def test_noisy_socket_data_give_held_out_consistency_at_the_noise_level(panda, model, sockets):
    """0.05 mm per axis of noise on the true ball centres: the calibrated robot's held-out spread about the socket
    means is the spread of the noise itself (computed from the noise drawn), plus what the fit's own noise adds --
    expected sigma^2 P / N_train per axis of a sample, allowed 4 times that (3 axes)."""
    data, x_true, targets = sockets["data"], sockets["x"], sockets["targets"]
    noise = SIGMA * torch.randn(len(data), 3, generator=torch.Generator().manual_seed(21), dtype=torch.float64)
    q, err = _ik(model, x_true, targets[data.point_id] + noise, data.q.clone(), 4)  # from the exact solutions
    assert float(err.max()) < IK_TOL
    noisy = _fp(q, data.point_id, data.point_labels, data.distances, names=data.joint_names)
    train, test = _split(noisy)
    cal = calibrate(panda, train, "geometric")
    s = evaluate(cal, test).summary()
    n_test = noise[data.point_id >= 8].numpy()
    pid = data.point_id[data.point_id >= 8].numpy()
    spread = [math.sqrt(((n_test[pid == k] - n_test[pid == k].mean(0)) ** 2).sum(-1).mean()) for k in (8, 9)]
    c_noise = 1e3 * float(np.mean(spread))  # mm: what a perfect robot would show
    P, N = len(cal.params), len(train)
    extra = 1e3 * math.sqrt(4 * 3 * SIGMA ** 2 * P / N)
    c_cal = s["consistency_rms_mm"]
    assert 0.95 * c_noise <= c_cal <= math.sqrt(c_noise ** 2 + extra ** 2), (c_cal, c_noise, extra)
    # the distance of the held-out sockets: their means carry sigma sqrt(2 / 20) of noise, the fit a little more
    assert s["distance_error_mm"] <= 2 * SIGMA * 1e3
    nominal = consistency(model.predict(test.q)[None, :, 0], FixedPoints.of(test))[0]
    assert float(nominal.mean()) * 1e3 > 5 * c_cal


# ------------------------------------------------------------------ 5. a padded batch equals one problem at a time

def test_batch_of_two_sizes_equals_each_alone(model, panda_3):
    def first(data, n):  # the first n samples of every socket
        return data.subset([i for k in range(data.n_points) for i in (data.point_id == k).nonzero()[:n, 0].tolist()])

    small = first(select_placements(panda_3, ["frontcenter", "backleft"]), 10)
    large = first(select_placements(panda_3, ["frontleft", "backright", "frontright"]), 14)
    assert len(small) != len(large) and small.n_points != large.n_points
    q, F = stack(lambda d: d.q, [small, large])
    assert q.shape == (2, len(large), 7) and F.n_points == large.n_points
    both = identify(model, q, F, SUPPORT, scaling="jac")
    alone = [identify(model, d.q, FixedPoints.of(d), SUPPORT, scaling="jac") for d in (small, large)]
    for b, one in enumerate(alone):
        assert_same_fit(both, one, slice(b, b + 1), slice(0, 1))
        torch.testing.assert_close(both.rms_residual[b], one.rms_residual[0], rtol=1e-9, atol=0)
    assert bool((both.success).all())
    # the real data: sub-millimetre spread after the fit (the data sheet: ~0.2 mm), from several mm nominal
    assert float(both.rms_residual.max()) < 5e-4


# ------------------------------------------------------------------ 6. refusals

def test_refusals(panda, model, panda_3):
    data = select_placements(panda_3, "frontcenter")
    with pytest.raises(TypeError, match="FixedPoints"):
        identify(model, data.q, torch.zeros(len(data), 3, dtype=torch.float64), ["tool.x"], scaling="jac")
    with pytest.raises(TypeError, match="FixedPoints"):
        model.residual(data.q[None], model.zeros()[None], torch.zeros(1, len(data), 3, dtype=torch.float64))
    point_model = CalibrationModel(panda, MeasurementSetup("point"))
    with pytest.raises(TypeError, match="FixedPoints"):
        identify(point_model, data.q, FixedPoints.of(data), ["tool.x"], scaling="jac")
    with pytest.raises(ValueError, match="sample_weights"):
        identify(model, data.q, FixedPoints.of(data), ["tool.x"], scaling="jac",
                 sample_weights=torch.ones(len(data), dtype=torch.float64))
    with pytest.raises(ValueError, match="instrument"):
        MeasurementSetup("fixed_point", instrument=torch.eye(4, dtype=torch.float64))
    q = np.zeros((3, 1))
    with pytest.raises(ValueError, match="point_id"):
        _fp(q, [0, 1, 2], ("a", "b"), ())  # 2 is not a point
    with pytest.raises(ValueError, match="point_id"):
        _fp(q, [0, -1, 1], ("a", "b"), ())
    with pytest.raises(ShapeError, match="point_id"):
        Measurements(joint_names=("q1",), q=torch.zeros(3, 1, dtype=torch.float64), kind="fixed_point",
                     point_id=torch.tensor([0.0, 1.0, 1.0]), point_labels=("a", "b"))
    with pytest.raises(ShapeError, match="point_id"):
        Measurements(joint_names=("q1",), q=torch.zeros(3, 1, dtype=torch.float64), kind="fixed_point",
                     point_labels=("a", "b"))
    with pytest.raises(ShapeError, match="point_id"):
        _fp(q, [0, 1], ("a", "b"), ())
    for bad in ((0, 0, 0.05), (0, 2, 0.05), (0, 1, 0.0), (0, 1, -0.05)):
        with pytest.raises(ValueError, match="distance"):
            _fp(q, [0, 1, 1], ("a", "b"), (bad,))
    with pytest.raises(ValueError, match="distance_weight"):
        FixedPoints.of(data, distance_weight=-1.0)
    points = Measurements(joint_names=("q1",), q=torch.zeros(2, 1, dtype=torch.float64), kind="point",
                          points=torch.zeros(2, 1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="fixed_point"):
        FixedPoints.of(points)
    for kw, name in (({"model": "hybrid"}, "hybrid"), ({"scalars": ("temperature",)}, "scalars")):
        with pytest.raises(ValueError, match=name):
            calibrate(panda, data, **({"model": "geometric"} | kw))
    with pytest.raises(ValueError, match="reregister"):
        evaluate(calibrate(panda, data, "offsets"), data, reregister=True)


# ------------------------------------------------------------------ 7. subset

def test_subset_compacts_points_and_distances():
    labels = ("A/hole_0", "A/hole_1", "B/hole_0", "B/hole_1", "C/hole_0")
    pid = [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 1]
    dist = ((0, 1, 0.05), (2, 3, 0.06), (1, 4, 0.07), (4, 2, 0.08))
    q = np.arange(len(pid), dtype=float)[:, None]  # the reading names the sample
    data = _fp(q, pid, labels, dist)
    keep = [9, 2, 7, 0, 4, 5]  # no sample of A/hole_1 or B/hole_1; out of order
    sub = data.subset(keep)
    assert sub.q[:, 0].tolist() == [float(i) for i in keep] and sub.rows == tuple(i + 1 for i in keep)
    assert [sub.point_labels[k] for k in sub.point_id.tolist()] == [labels[pid[i]] for i in keep]
    assert set(sub.point_labels) == {"A/hole_0", "B/hole_0", "C/hole_0"}
    assert sub.n_points == 3 and int(sub.point_id.max()) == 2
    named = {(sub.point_labels[i], sub.point_labels[j], d) for i, j, d in sub.distances}
    assert named == {("C/hole_0", "B/hole_0", 0.08)}  # the only distance between kept points
    # every point kept by a sample, every distance kept: the same data up to the order of the samples
    full = data.subset(list(reversed(range(len(pid)))))
    assert {(full.point_labels[i], full.point_labels[j], d) for i, j, d in full.distances} == \
        {(labels[i], labels[j], d) for i, j, d in dist}
    assert [full.point_labels[k] for k in full.point_id.tolist()] == [labels[k] for k in reversed(pid)]
    # the subset's rows are those of the whole data restricted to the kept points
    p = torch.tensor(np.random.default_rng(4).standard_normal((len(pid), 3)))
    F_sub = FixedPoints.of(sub)
    want = _hand_rows(p[keep].numpy(), sub.point_id.tolist(), 3, sub.distances)[0]
    np.testing.assert_allclose(F_sub.rows(p[keep][None])[0].numpy(), want, rtol=0, atol=64 * EPS)


def test_fleet_in_one_batch_equals_each_unit_alone(panda, panda_3):
    """Two units of different sizes, each free in its own identifiable set, solved as one batch: every unit's fit
    equals its calibration alone (scaled parameters and cost to the solver's convergence tolerance)."""
    from torchcal.fleet import calibrate_fleet

    units = [select_placements(read_mukca(MUKCA / "data" / "panda_2"), ("front_center", "back_left", "mid_right")),
             select_placements(panda_3, ("frontcenter", "backright"))]
    fleet = calibrate_fleet(panda, units, "geometric", noise_tol=None)
    for b, unit in enumerate(units):
        alone = calibrate(panda, unit, "geometric", noise_tol=None, check_readings=False)
        assert fleet.units[b].params == alone.params
        assert_same_fit(fleet.units[b].fit, alone.fit)
    table = fleet.table()
    assert set(table.unit) == set(fleet.names) and set(table.parameter) == set(fleet.params)
    assert table.groupby("parameter").fleet_spread.first().notna().any()


def test_calibrated_urdf_of_a_unit_predicts_the_calibrated_ball(panda, panda_3):
    """The calibrated URDF (the fixed ball link it adds) read back by the float64 URDF reader puts the ball where the
    calibrated model does, to 1e-9 m, at every recorded configuration."""
    from torchcal.builders import export_urdf
    from torchcal.kinematics import forward_kinematics

    cal = calibrate(panda, panda_3, "geometric", check_readings=False)
    urdf = export_urdf(cal.model, cal.x)
    back = urdf_chain(urdf.text, urdf.tool_links[0], base="panda_link0", tool=None)
    ball = forward_kinematics(back, panda_3.q)[:, :3, 3]
    assert float((ball - cal.model.predict(panda_3.q, cal.x)[:, 0]).norm(dim=-1).max()) < 1e-9


def test_robust_loss_downweights_a_socket_that_moved(panda, panda_3):
    """A few samples of one socket moved by 5 mm (their joint readings shifted): the Cauchy-reweighted fit gives
    them weights near zero and judges a held-out placement about as the fit on clean data does, while plain
    least squares on the corrupted data is worse."""
    train = select_placements(panda_3, ("frontcenter", "backleft", "backright", "frontleft"))
    held = select_placements(panda_3, ("backcenter", "frontright"))
    bad = torch.nonzero(train.point_id == 0)[:4, 0]
    q = train.q.clone()
    q[bad, 0] += 0.01  # about 5 mm at the ball
    corrupted = train.__class__(**{**{f: getattr(train, f) for f in ("joint_names", "kind", "point_id", "point_labels",
                                                                    "distances", "rows", "source", "meta")}, "q": q})
    clean = evaluate(calibrate(panda, train, check_readings=False), held).summary()["consistency_rms_mm"]
    plain = evaluate(calibrate(panda, corrupted, check_readings=False), held).summary()["consistency_rms_mm"]
    rob_cal = calibrate(panda, corrupted, robust="cauchy", check_readings=False)
    robust = evaluate(rob_cal, held).summary()["consistency_rms_mm"]
    assert float(rob_cal.weights[bad].max()) < 0.1 < float(rob_cal.weights.median())
    assert plain > 1.1 * clean
    assert robust < 1.05 * clean
