"""CalibrationModel: chain + measurement setup + terms, checked against independent computations."""

import math

import pytest
import torch

import torchcal as tc
from torchcal.builders import dh_chain
from torchcal.nongeometric import GravityCompliance

D = math.radians
UR10_DH = ((0, 0.1273, 0, D(90)), (0, 0, -0.612, 0), (0, 0, -0.5723, 0), (0, 0.163941, 0, D(90)),
           (0, 0.1157, 0, D(-90)), (0, 0.0922, 0, 0))


def _rot(axis, angle):
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _frame(axis, angle, t):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = _rot(axis, angle), torch.tensor(t, dtype=torch.float64)
    return T


@pytest.fixture(scope="module")
def ur10():
    return dh_chain(UR10_DH, tool=None)


def _setups():
    T_ib = _frame((0.3, -0.5, 0.8), D(150), (3.1, -1.2, 0.4))
    probe = _frame((0, 0.2, 1), D(12), (0.01, -0.02, 0.093))
    markers = torch.tensor([[0.05, 0.0, 0.08], [0.0, 0.06, 0.1], [-0.04, -0.03, 0.12], [0.02, 0.05, 0.15]],
                           dtype=torch.float64)
    return {"point": tc.MeasurementSetup("point", T_ib, markers[:1]),
            "markers": tc.MeasurementSetup("markers", T_ib, markers),
            "pose": tc.MeasurementSetup("pose", T_ib, probe, rotation_weight=0.3)}


@pytest.mark.parametrize("kind", ["point", "markers", "pose"])
def test_prediction_equals_the_frames_composed_by_hand(ur10, kind):
    setup = _setups()[kind]
    m = tc.CalibrationModel(ur10, setup)
    g = torch.Generator().manual_seed(3)
    x = 1e-3 * torch.randn(m.n_params, generator=g, dtype=torch.float64)
    q = tc.random_configurations(ur10, 7, g)
    y = m.predict(q, x)
    # by hand: the instrument and tool increments of the documented parametrisation
    d = m.as_dict(x)
    e = torch.tensor([d[n] for n in ur10.error_names], dtype=torch.float64)
    F = tc.forward_kinematics(ur10, q, e)

    def incr(T0, name, rotations=True):
        T = T0.clone()
        T[:3, 3] = T0[:3, 3] + torch.tensor([d[f"{name}.{a}"] for a in "xyz"], dtype=torch.float64)
        if rotations:
            R = T0[:3, :3]
            for a, axis in zip(("rx", "ry", "rz"), ((1, 0, 0), (0, 1, 0), (0, 0, 1))):
                R = R @ _rot(axis, d[f"{name}.{a}"])
            T[:3, :3] = R
        return T

    T_ib = incr(setup.instrument, "instrument")
    if kind == "pose":
        expect = T_ib @ F @ incr(setup.tool, "tool")
        assert float((y - expect).abs().max()) < 1e-12
    else:
        pts = setup.tool + torch.tensor([[d[f"marker{k + 1}.{a}"] if kind == "markers" else d[f"tool.{a}"]
                                          for a in "xyz"] for k in range(setup.tool.shape[0])], dtype=torch.float64)
        expect = (T_ib @ F)[:, None, :3, :3] @ pts[None, :, :, None]
        expect = expect[..., 0] + (T_ib @ F)[:, None, :3, 3]
        assert float((y - expect).abs().max()) < 1e-12


@pytest.mark.parametrize("kind", ["point", "markers", "pose"])
@pytest.mark.parametrize("terms", [False, True])
def test_jacobian_equals_central_differences(ur10, kind, terms):
    m = tc.CalibrationModel(ur10, _setups()[kind], (GravityCompliance(ur10),) if terms else ())
    g = torch.Generator().manual_seed(5)
    x = 1e-3 * torch.randn(1, m.n_params, generator=g, dtype=torch.float64)
    q = tc.random_configurations(ur10, 5, g)[None]
    measured = m.predict(q, x).detach().clone()
    if kind == "pose":  # the rotation rows are linearised at the measured rotation (Gauss-Newton): move positions only
        measured[..., :3, 3] += 1e-3
    else:
        measured += 1e-3
    r, J = m.residual_and_jacobian(q, x, measured)
    assert torch.allclose(r, m.residual(q, x, measured), rtol=0, atol=1e-13)
    h = 1e-6
    cols = []
    for i in range(m.n_params):
        dx = torch.zeros_like(x)
        dx[0, i] = h
        cols.append((m.residual(q, x + dx, measured) - m.residual(q, x - dx, measured)) / (2 * h))
    Jfd = torch.stack(cols, -1)
    # central differences of smooth functions of O(1) scale: error ~ h^2 + eps / h ~ 1e-10
    assert float((J - Jfd).abs().max()) < 1e-7
    # a subset of the columns, in any order, is the same columns (to rounding: the batched
    # products that form them are blocked by the number of columns)
    sub = [m.n_params - 1, 0, 7]
    torch.testing.assert_close(m.residual_and_jacobian(q, x, measured, sub)[1], J[..., sub], rtol=0, atol=1e-14)
    # the two kernels give the same numbers
    torch.testing.assert_close(m.residual_and_jacobian(q, x, measured, method="twist")[1],
                               m.residual_and_jacobian(q, x, measured, method="autograd")[1], rtol=0, atol=1e-13)


def test_a_bare_chain_is_the_chain(ur10):
    ch = dh_chain(UR10_DH, tool=(0.06, 0.0, 0.05))
    m = tc.as_model(ch)
    assert m.names == ch.error_names and m.wrapped is ch
    q = tc.random_configurations(ch, 4, torch.Generator().manual_seed(1))
    assert torch.allclose(m.predict(q)[:, 0], tc.tcp_position(ch, q), rtol=0, atol=0)


def test_duplicate_names_and_bad_setups_are_refused(ur10):
    with pytest.raises(ValueError, match="marker body needs tool"):
        tc.MeasurementSetup("markers")
    with pytest.raises(ValueError, match=r"must be a \(4, 4\) frame"):
        tc.MeasurementSetup("pose", tool=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="rotation_weight"):
        tc.MeasurementSetup("pose", rotation_weight=-1.0)
    ch = dh_chain(UR10_DH, tool=(0.0, 0.0, 0.1))  # the chain has its own tool link ...
    with pytest.raises(ValueError, match="appear more than once"):  # ... and the setup another one
        tc.CalibrationModel(ch, tc.MeasurementSetup("point", tool=torch.zeros(1, 3, dtype=torch.float64)))


def test_frames_must_be_rigid():
    T = torch.eye(4, dtype=torch.float64)
    T[0, 0], T[0, 1] = 2.0, 0.3
    with pytest.raises(ValueError, match="not a rigid frame"):
        tc.MeasurementSetup("pose", tool=T)
    with pytest.raises(ValueError, match="not a rigid frame"):
        tc.MeasurementSetup("point", instrument=T, tool=torch.zeros(1, 3, dtype=torch.float64))
    bottom = torch.eye(4, dtype=torch.float64)
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row 0 0 0 1"):
        tc.MeasurementSetup("pose", tool=bottom)
    with pytest.raises(ValueError, match="NaN"):
        tc.MeasurementSetup("point", tool=torch.tensor([[float("nan"), 0.0, 0.0]], dtype=torch.float64))


def test_identify_takes_what_predict_returns_and_checks_weights(ur10):
    m = tc.CalibrationModel(ur10, _setups()["point"])
    q = tc.random_configurations(ur10, 20, torch.Generator().manual_seed(2))
    y = m.predict(q)  # (N, 1, 3) for a point
    fit = tc.identify(m, q, y, [n for n in m.names if n.startswith("instrument.")], scaling="jac")
    assert float(fit.rms_residual[0]) < 1e-12
    from torchcal.errors import ShapeError

    with pytest.raises(ShapeError, match=r"sample_weights must have shape \(N=20,\)"):
        tc.identify(m, q, y, ["instrument.x"], scaling="jac", sample_weights=torch.ones(7, dtype=torch.float64))


def test_rms_residual_is_the_rms_of_the_point_errors(ur10):
    # one definition of RMS everywhere: sqrt(mean |e|^2) over samples and points (as evaluate's position_rms_mm)
    m = tc.CalibrationModel(ur10, _setups()["markers"])
    q = tc.random_configurations(ur10, 10, torch.Generator().manual_seed(3))
    y = m.predict(q).clone()
    e = torch.zeros_like(y)
    e[..., 0] = 1e-3  # every point off by 1 mm along x
    fit = tc.identify(m, q, y + e, ["marker1.y"], scaling="jac", max_iter=0)  # no step: the start's residual
    assert float(fit.rms_residual[0]) == pytest.approx(1e-3, rel=1e-9)
