"""Identification Jacobians against finite differences, gradcheck and the hand-derived one."""

import pytest
import torch

import torchcal as tc
from torchcal.jacobian import METHODS

from .conftest import random_q


def _central(chain, q, e, h=1e-6):
    cols = []
    for k in range(chain.n_params):
        d = torch.zeros_like(e)
        d[k] = h
        cols.append((tc.tcp_position(chain, q, e + d) - tc.tcp_position(chain, q, e - d)) / (2 * h))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("at", ["zero", "true"])
def test_autograd_jacobian_equals_central_differences(chain, true_errors, at):
    q = random_q(chain, 64, seed=10)
    e = torch.zeros(30, dtype=torch.float64) if at == "zero" else true_errors
    J = tc.position_jacobian(chain, q, e)
    # truncation h^2 |p'''| ~ 1e-12 m, rounding eps |p| / h ~ 1e-10 m
    assert (J - _central(chain, q, e)).abs().max() < 1e-8


@pytest.mark.parametrize("method", [m for m in METHODS if m != "autograd"])
@pytest.mark.parametrize("pose", [False, True])
def test_every_method_agrees_with_autograd(chain, true_errors, method, pose):
    q = random_q(chain, 20, seed=11).reshape(4, 5, 6)
    E = (true_errors * torch.tensor([[1.0], [-0.5]], dtype=torch.float64))[:, None, None, :]
    names = ["dgb", "dq2", "dpz3", "da5", "dpzt", "dat"]
    f = tc.pose_jacobian if pose else tc.position_jacobian
    J = f(chain, q, E, names, method=method)
    assert J.shape == (2, 4, 5, 6 if pose else 3, len(names))
    tol = 1e-8 if method == "central" else 1e-12
    assert (J - f(chain, q, E, names, method="autograd")).abs().max() < tol


@pytest.mark.parametrize("at", ["zero", "random"])
def test_gradcheck_tcp_in_errors_and_joints(chain, at):
    q = random_q(chain, 3, seed=12).requires_grad_(True)
    g = torch.Generator().manual_seed(13)
    e = torch.zeros(30, dtype=torch.float64) if at == "zero" else 1e-3 * torch.randn(30, generator=g, dtype=torch.float64)
    e.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q_, e_: tc.forward_kinematics(chain, q_, e_), (q, e))


def test_pose_jacobian_orientation_rows_are_axes_of_rotation(chain):
    # at q = 0 the base yaw turns the tool about world z; a translation does not turn it
    q = torch.zeros(6, dtype=torch.float64)
    J = tc.pose_jacobian(chain, q, params=["dgb", "dpxb"])
    torch.testing.assert_close(J[3:, 0], torch.tensor([0.0, 0, 1], dtype=torch.float64))
    torch.testing.assert_close(J[3:, 1], torch.zeros(3, dtype=torch.float64))


def test_jacobian_rank_27_for_position_data(chain):
    q = random_q(chain, 64, seed=14)
    J = tc.position_jacobian(chain, q, params=tc.puma560_params("position")).reshape(-1, 27)
    assert int(torch.linalg.matrix_rank(J)) == 27


def test_unknown_method_and_names(chain):
    q = torch.zeros(6, dtype=torch.float64)
    with pytest.raises(ValueError, match="method must be one of"):
        tc.position_jacobian(chain, q, method="magic")
    with pytest.raises(KeyError, match="unknown parameter"):
        tc.position_jacobian(chain, q, params=["dq1"])
