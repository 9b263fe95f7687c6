"""Identification Jacobians of the TCP position (and pose) with respect to error parameters.

Two kernels compute the same Jacobian and check each other. ``"twist"``: every column is the twist
of one elementary (a rotation about axis ``a`` through ``c`` moves the end point by ``a x (p - c)``, a
translation by its axis), held per robot in the frame at the start of its segment, so one batched
product per segment gives all columns for all poses (:func:`torchcal._kernels.twist_jacobian`).
``"autograd"``: every pose's TCP depends only on its own copy of the errors, so per-pose leaves and
one reverse pass per output coordinate (3 for position, 6 for pose) give the whole block-diagonal
Jacobian -- instead of ``P`` forward passes (jacfwd) or ``3 N`` reverse passes (jacrev), which
materialise far more. The default ``"auto"`` takes the faster: twists for poses (7x), the reverse
passes for positions (1.8x; ``benchmarks/bench_jacobian.py``).
``"jacfwd"`` and ``"jacrev"`` (``torch.func`` with vmap)
are kept for comparison and for models where the expansion does not apply; ``"analytic"`` is
the hand-derived geometric Jacobian (a translation contributes its axis, a rotation
``axis x (p_tcp - p_k)``) and ``"central"`` central differences, both as references.

Shapes: ``q (..., n_joints)``, ``errors (..., P_all)`` -> Jacobian ``batch + (3, P)`` where
``P = len(params)`` (default all of ``chain.error_names``), in m per SI unit (m/m, m/rad).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .errors import check_choice
from . import _kernels as kernels
from ._kernels import orientation_error
from .kinematics import Chain, check_inputs

__all__ = ["METHODS", "position_jacobian", "pose_jacobian", "tcp_and_jacobian", "orientation_error"]

METHODS = ("auto", "twist", "autograd", "jacfwd", "jacrev", "analytic", "central")


def _prepare(chain: Chain, q, errors, params):
    check_inputs(chain, q, errors, False)
    if errors is None:
        errors = torch.zeros(chain.n_params, dtype=q.dtype, device=q.device)
    cols = list(range(chain.n_params)) if params is None else chain.param_index(params)
    return errors, cols


def tcp_and_jacobian(
    chain: Chain,
    q: torch.Tensor,
    errors: torch.Tensor | None = None,
    params: Sequence[str] | None = None,
    *,
    method: str = "auto",
    pose: bool = False,
    fd_step: float = 1e-6,
):
    """TCP position (or pose) and its Jacobian in one pass.

    Args:
        chain, q, errors: as in :func:`torchcal.kinematics.tcp_position`.
        params: names of the columns, default all error parameters.
        method: one of :data:`METHODS`.
        pose: if True the outputs are ``(x, y, z, wx, wy, wz)``: position (m) and a small
            rotation about world axes (rad); otherwise the position only.
        fd_step: step of the central differences, SI.

    Returns:
        ``(y, J)``: ``y`` of shape ``batch + (3,)`` (position, m) or, with ``pose=True``,
        ``(R batch + (3, 3), p batch + (3,))``; ``J`` of shape ``batch + (f, P)``, f = 3 or 6.
    """
    check_choice("method", method, METHODS)
    errors, cols = _prepare(chain, q, errors, params)
    return kernels.tcp_and_jacobian_unchecked(chain, q, errors, cols, method, pose, fd_step)


def position_jacobian(chain: Chain, q, errors=None, params=None, *, method: str = "auto") -> torch.Tensor:
    """Jacobian of the TCP position w.r.t. error parameters, m per SI unit, ``batch + (3, P)``."""
    return tcp_and_jacobian(chain, q, errors, params, method=method)[1]


def pose_jacobian(chain: Chain, q, errors=None, params=None, *, method: str = "auto") -> torch.Tensor:
    """Jacobian of the TCP pose (position m, small rotation rad about world axes), ``batch + (6, P)``."""
    return tcp_and_jacobian(chain, q, errors, params, method=method, pose=True)[1]


def joint_jacobian(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None = None, *, pose: bool = False) -> torch.Tensor:
    """Geometric Jacobian of the end point (or pose) w.r.t. the joint variables, ``batch + (f, n_joints)``
    (f = 3, or 6 with ``pose``: position m and rotation rad about world axes, per rad or m of joint).

    A revolute joint contributes ``axis x (p_end - p_joint)`` (and its axis), a prismatic one its axis,
    with the sign of the joint's direction; ``q (..., n_joints)``, ``errors (..., n_params)``."""
    Rs, ps, (_, p) = kernels.elementary_frames(chain, q, errors)
    cols = [None] * chain.n_joints
    for k, e in enumerate(chain.elementaries):
        if e.joint is None:
            continue
        axis = Rs[k][..., :, e.axis] * e.direction
        if e.is_rotation:
            lin, ang = torch.linalg.cross(axis, p - ps[k]), axis
        else:
            lin, ang = axis, torch.zeros_like(axis)
        cols[e.joint] = torch.cat([lin, ang], -1) if pose else lin
    return torch.stack(cols, -1)


__all__.append("joint_jacobian")
