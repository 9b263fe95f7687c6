"""Write a chain (nominal, or with identified errors folded in) as a URDF.

Each joint elementary becomes a URDF joint about (or along) its axis; everything fixed
before it -- the previous link's fixed elementaries, the joint's own nominal offset and its
error -- becomes that joint's ``<origin>``. The result has the same joint variables as the
chain (a URDF joint has no offset, so the paper's ``q1 + 90deg`` sits in the origin) and a last
fixed joint to a ``tool`` link at the TCP. Numbers are written with 17 significant digits.
"""

from __future__ import annotations

import math

import torch

from .kinematics import Chain
from . import _kernels as kernels

__all__ = ["chain_to_urdf", "matrix_to_xyz_rpy"]


def matrix_to_xyz_rpy(R: torch.Tensor, p: torch.Tensor) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """URDF origin of a frame: ``xyz`` (m) and ``rpy`` (rad) with ``R = Rz(y) Ry(p) Rx(r)``."""
    R = R.tolist()
    cp = math.hypot(R[0][0], R[1][0])
    pitch = math.atan2(-R[2][0], cp)
    if cp > 1e-12:
        roll = math.atan2(R[2][1], R[2][2])
        yaw = math.atan2(R[1][0], R[0][0])
    else:  # gimbal lock: put everything in yaw
        roll, yaw = 0.0, math.atan2(-R[0][1], R[1][1])
    return tuple(p.tolist()), (roll, pitch, yaw)


def _fmt(v) -> str:
    return " ".join(f"{x:.17g}" for x in v)


def chain_to_urdf(chain: Chain, errors: torch.Tensor | None = None, *, robot_name: str | None = None,
                  base_link: str = "world", tip_link: str = "tool") -> str:
    """URDF text of ``chain`` with ``errors`` (SI, shape ``(n_params,)``; None = nominal).

    Links are named ``base_link``, ``link1`` ... ``linkN`` and ``tip_link``; joints ``joint1``
    ... ``jointN`` (revolute or prismatic) and ``tool_fixed``.
    """
    dt = torch.float64
    e = torch.zeros(chain.n_params, dtype=dt, device="cpu") if errors is None else errors.detach().to(dt).reshape(-1)
    if e.numel() != chain.n_params:
        raise ValueError(f"errors must have {chain.n_params} values, got {e.numel()}")
    name = robot_name or chain.name
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">', f'  <link name="{base_link}"/>']
    R, p = kernels.identity(torch.Size(), dt, None)
    parent, j = base_link, 0
    for el in chain.elementaries:
        v = torch.tensor(el.nominal, dtype=dt, device="cpu")
        if el.error is not None:
            v = v + e[chain.error_names.index(el.error)]
        if el.joint is None:
            R, p = kernels.apply(R, p, el, v)
            continue
        # the joint's constant part (offset + error) is a fixed rotation/translation before the joint
        R, p = kernels.apply(R, p, el, v)
        xyz, rpy = matrix_to_xyz_rpy(R, p)
        axis = [0, 0, 0]
        axis[el.axis] = el.direction
        jtype = "revolute" if el.is_rotation else "prismatic"
        j += 1
        lines += [
            f'  <joint name="joint{j}" type="{jtype}">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link{j}"/>',
            f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>',
            f'    <axis xyz="{_fmt(axis)}"/>',
        ]
        if chain.joint_limits is not None:
            lo, hi = chain.joint_limits[el.joint]
            lines.append(f'    <limit lower="{lo:.17g}" upper="{hi:.17g}" effort="100" velocity="1"/>')
        lines += ["  </joint>", f'  <link name="link{j}"/>']
        parent = f"link{j}"
        R, p = kernels.identity(torch.Size(), dt, None)
    xyz, rpy = matrix_to_xyz_rpy(R, p)
    lines += [
        '  <joint name="tool_fixed" type="fixed">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{tip_link}"/>',
        f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>',
        "  </joint>",
        f'  <link name="{tip_link}"/>',
        "</robot>",
    ]
    return "\n".join(lines) + "\n"
