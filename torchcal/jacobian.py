"""Identification Jacobians of the TCP position (and pose) with respect to error parameters.

The default method is autograd. Every pose's TCP depends only on its own copy of the error
vector, so the errors are expanded to one copy per pose (a leaf of shape ``batch + (P,)``) and
one reverse pass per output coordinate (3 for position, 6 for pose) gives the whole
block-diagonal Jacobian -- instead of ``P`` forward passes (jacfwd) or ``3 N`` reverse passes
(jacrev), which materialise far more. ``"jacfwd"`` and ``"jacrev"`` (``torch.func`` with vmap)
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
from .kinematics import (
    Chain,
    _check_inputs,
    _compose,
    _elementary_frames,
    _joint_values,
    _apply,
    _carry_point,
    _elementary_inputs,
    _stack_point,
    _identity,
    _segment_frames,
    _through_joints,
    _values,
)

__all__ = ["METHODS", "position_jacobian", "pose_jacobian", "tcp_and_jacobian", "orientation_error"]

METHODS = ("autograd", "jacfwd", "jacrev", "analytic", "central")


def _prepare(chain: Chain, q, errors, params):
    _check_inputs(chain, q, errors, False)
    if errors is None:
        errors = torch.zeros(chain.n_params, dtype=q.dtype, device=q.device)
    cols = list(range(chain.n_params)) if params is None else chain.param_index(params)
    return errors, cols


def orientation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Small-angle orientation error of ``R`` w.r.t. ``R_target``, rad, world axes, ``(..., 3)``.

    ``vee(skew(R_target R^T)) = sin(theta) * axis``: first-order equal to the rotation vector,
    smooth (no 0/0 at zero error) and what the identification residual uses.
    """
    D = R_target @ R.transpose(-1, -2)
    return 0.5 * torch.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)


def _pose_outputs(R, p, R_ref):
    # orientation coordinates linearised about the current rotation
    return torch.cat([p, orientation_error(R, R_ref)], dim=-1)


def _autograd_position_jacobian(chain: Chain, q, errors, batch, cols=None, with_joints: bool = False,
                                out_scale: float = 1.0):
    """Position Jacobian by autograd: per-pose leaves for every elementary that carries an error
    (its ``(cos, sin)`` or its translation), one forward pass carrying the tool point, and three
    reverse passes (batched) give every column for every pose. No per-robot derivative and no
    contraction is needed: ``d p / d e_k`` is ``d p / d v_k``. With ``with_joints`` the Jacobian
    w.r.t. the joint variables, ``batch + (3, n_joints)``, is returned too. ``out_scale`` multiplies
    the Jacobians (folded into the cotangents: free)."""
    dtype, device = q.dtype, q.device
    wanted = set(chain.error_names if cols is None else (chain.error_names[c] for c in cols))
    inputs = _elementary_inputs(chain, q.detach(), errors.detach())
    leaves, owner = [], []
    with torch.enable_grad():
        for k, e in enumerate(chain.elementaries):
            if e.error not in wanted and not (with_joints and e.joint is not None):
                continue
            # trigonometry was taken on the natural shape (per robot for fixed ones); copy it per pose
            if e.is_rotation:
                inputs[k] = tuple(t.expand(batch).clone().requires_grad_(True) for t in inputs[k])
                leaves += list(inputs[k])
            else:
                inputs[k] = inputs[k].expand(batch).clone().requires_grad_(True)
                leaves.append(inputs[k])
            owner.append(k)
        out = _stack_point(_carry_point(chain, inputs), batch, dtype, device)
        eye = out_scale * torch.eye(3, dtype=dtype, device=device).reshape((3,) + (1,) * len(batch) + (3,))
        grads = torch.autograd.grad(out, leaves, grad_outputs=eye.expand((3,) + out.shape), is_grads_batched=True,
                                    allow_unused=True)
    grads = iter(torch.zeros((3,) + batch, dtype=dtype, device=device) if g is None else g for g in grads)
    columns, joint_cols = {}, {}
    for k in owner:
        e = chain.elementaries[k]
        if e.is_rotation:
            gc, gs = next(grads), next(grads)
            c, s = inputs[k]
            col = gs * c.detach() - gc * s.detach()  # d/dv = cos d/dsin - sin d/dcos
        else:
            col = next(grads)
        if e.error in wanted:
            columns[e.error] = col
        if with_joints and e.joint is not None:
            joint_cols[e.joint] = col if e.direction == 1 else -col
    names = chain.error_names if cols is None else [chain.error_names[c] for c in cols]
    J = torch.stack([columns[n].movedim(0, -1) for n in names], -1)  # written once, contiguous (..., 3, P)
    if with_joints:
        Jq = torch.stack([joint_cols[j].movedim(0, -1) for j in range(chain.n_joints)], -1)
        return out.detach(), J, Jq
    return out.detach(), J


def _autograd_pose_jacobian(chain: Chain, q, errors, batch):
    """Pose Jacobian (6 rows) by autograd, split where the batch structure allows.

    The fixed segments depend on the errors only (one per robot): their derivatives
    ``dS_i/de_i`` w.r.t. their own parameters come from forward mode on the errors' batch.
    Every pose's output depends on its own copy of the segments and joints: these are expanded
    to one copy per pose and 6 batched reverse passes give ``dy/dS_i`` and ``dy/dtheta_j`` for all
    poses at once. The chain rule contracts ``dy/dS_i @ dS_i/de_i``. (Positions alone use the
    cheaper :func:`_autograd_position_jacobian`.)

    Returns ``((R, p), J)``.
    """
    from torch.func import jacfwd, vmap

    dtype, device = q.dtype, q.device
    P = chain.n_params
    ebatch = errors.shape[:-1]
    f = 6
    els = chain.elementaries
    nominal, _ = chain._tensors(dtype, device)
    errors = errors.detach()
    eflat = errors.reshape(-1, P)

    # per robot: each segment's 12 numbers (R row-major, p) against its own error parameters
    seg_cols, seg_D = [], []
    for _, fixed in chain._segments:
        idx = [chain.error_names.index(els[k].error) for k in fixed if els[k].error is not None]
        seg_cols.append(idx)
        if not fixed or not idx:
            seg_D.append(None)
            continue

        def seg12(e_own, fixed=fixed):
            R, p = _identity(torch.Size(), dtype, device)
            n = 0
            for k in fixed:
                v = nominal[k]
                if els[k].error is not None:
                    v = v + e_own[n]
                    n += 1
                R, p = _apply(R, p, els[k], v)
            return torch.cat([R.reshape(9), p])

        seg_D.append(vmap(jacfwd(seg12))(eflat[:, idx]).reshape(ebatch + (12, len(idx))))

    # per pose: reverse passes through the joints with expanded copies of the segments
    vals = _values(chain, errors, dtype, device, ebatch)
    segs = _segment_frames(chain, vals, ebatch)
    thetas = [t.expand(batch) for t in _joint_values(chain, q.detach(), vals)]
    with torch.enable_grad():
        leaf_thetas = [t.clone().requires_grad_(True) for t in thetas]
        leaf_segs = [None if F is None else (F[0].expand(batch + (3, 3)).clone().requires_grad_(True),
                                             F[1].expand(batch + (3,)).clone().requires_grad_(True)) for F in segs]
        R, p = _through_joints(chain, leaf_thetas, leaf_segs, batch, dtype, device)
        out = _pose_outputs(R, p, R.detach())
        seg_leaves = [None if F is None else list(F) for F in leaf_segs]
        joint_leaves = [[t] for t in leaf_thetas]
        leaves = [t for L in seg_leaves if L is not None for t in L] + [t for L in joint_leaves for t in L]
        eye = torch.eye(f, dtype=dtype, device=device).reshape((f,) + (1,) * len(batch) + (f,))
        grads = torch.autograd.grad(out, leaves, grad_outputs=eye.expand((f,) + out.shape),
                                    is_grads_batched=True, allow_unused=True)
    grads = iter([torch.zeros((f,) + leaf.shape, dtype=dtype, device=device) if g is None else g
                  for g, leaf in zip(grads, leaves)])

    blocks, order = [], []  # columns in segment order, permuted once at the end
    for L, D, idx in zip(seg_leaves, seg_D, seg_cols):
        if L is None:
            continue
        g = [next(grads) for _ in L]
        if D is None:
            continue
        G = torch.cat([g[0].reshape(g[0].shape[:-2] + (9,)), g[1]], -1)
        blocks.append(torch.einsum("f...s,...sp->...fp", G, D))
        order += idx
    # joint elementaries that carry an error (e.g. dq2): d y / d e = d y / d theta
    for (k, _), L in zip(chain._segments[1:], joint_leaves):
        g = [next(grads) for _ in L]
        name = els[k].error
        if name is None:
            continue
        blocks.append(g[0].movedim(0, -1)[..., None])
        order.append(chain.error_names.index(name))
    J = torch.cat(blocks, -1)
    inverse = torch.empty(P, dtype=torch.long, device=device)
    inverse[torch.tensor(order, device=device)] = torch.arange(P, device=device)
    J = J[..., inverse]
    return (R.detach(), p.detach()), J


def tcp_and_jacobian(
    chain: Chain,
    q: torch.Tensor,
    errors: torch.Tensor | None = None,
    params: Sequence[str] | None = None,
    *,
    method: str = "autograd",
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
    return _tcp_and_jacobian(chain, q, errors, cols, method, pose, fd_step)


def _tcp_and_jacobian(chain: Chain, q, errors, cols, method="autograd", pose=False, fd_step=1e-6, out_scale=1.0):
    """:func:`tcp_and_jacobian` without input checks; ``cols`` are column indices; the Jacobian is
    multiplied by ``out_scale``."""
    batch = torch.broadcast_shapes(q.shape[:-1], errors.shape[:-1])
    if method == "autograd" and not pose:
        return _autograd_position_jacobian(chain, q, errors, batch, cols, out_scale=out_scale)
    y, J = _tcp_and_jacobian_unscaled(chain, q, errors, cols, method, pose, fd_step, batch)
    return y, (J if out_scale == 1.0 else out_scale * J)


def _tcp_and_jacobian_unscaled(chain, q, errors, cols, method, pose, fd_step, batch):
    f = 6 if pose else 3
    if method == "autograd":
        y, J = _autograd_pose_jacobian(chain, q, errors, batch)
        return y, J[..., cols]
    if method == "analytic":
        Rs, ps, (R, p) = _elementary_frames(chain, q, errors)
        els = chain.elementaries
        by_name = {e.error: k for k, e in enumerate(els) if e.error is not None}
        columns = []
        for c in cols:
            k = by_name[chain.error_names[c]]
            axis = Rs[k][..., :, els[k].axis]
            if els[k].is_rotation:
                lin = torch.linalg.cross(axis, p - ps[k])
                ang = axis
            else:
                lin, ang = axis, torch.zeros_like(axis)
            columns.append(torch.cat([lin, ang], -1) if pose else lin)
        J = torch.stack(columns, dim=-1)
        return ((R, p) if pose else p), J
    if method == "central":
        R0, p0 = _compose(chain, q, errors)
        ebig = errors.expand(batch + errors.shape[-1:])
        columns = []
        for c in cols:
            d = torch.zeros_like(ebig)
            d[..., c] = fd_step
            Rp, pp = _compose(chain, q, ebig + d)
            Rm, pm = _compose(chain, q, ebig - d)
            if pose:
                columns.append(torch.cat([(pp - pm), orientation_error(Rp, Rm)], -1) / (2 * fd_step))
            else:
                columns.append((pp - pm) / (2 * fd_step))
        J = torch.stack(columns, dim=-1)
        return ((R0, p0) if pose else p0), J
    # torch.func reference implementations: vmap over a flattened batch
    from torch.func import jacfwd, jacrev, vmap

    qf = q.expand(batch + q.shape[-1:]).reshape(-1, q.shape[-1])
    ef = errors.expand(batch + errors.shape[-1:]).reshape(-1, errors.shape[-1])

    def single(e1, q1):
        R1, p1 = _compose(chain, q1, e1)
        return _pose_outputs(R1, p1, R1.detach()) if pose else p1

    jac = jacfwd if method == "jacfwd" else jacrev
    Jf = vmap(jac(single))(ef, qf)
    J = Jf.reshape(batch + (f, chain.n_params))[..., cols]
    R, p = _compose(chain, q, errors)
    return ((R, p) if pose else p), J


def position_jacobian(chain: Chain, q, errors=None, params=None, *, method: str = "autograd") -> torch.Tensor:
    """Jacobian of the TCP position w.r.t. error parameters, m per SI unit, ``batch + (3, P)``."""
    return tcp_and_jacobian(chain, q, errors, params, method=method)[1]


def pose_jacobian(chain: Chain, q, errors=None, params=None, *, method: str = "autograd") -> torch.Tensor:
    """Jacobian of the TCP pose (position m, small rotation rad about world axes), ``batch + (6, P)``."""
    return tcp_and_jacobian(chain, q, errors, params, method=method, pose=True)[1]


def joint_jacobian(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None = None, *, pose: bool = False) -> torch.Tensor:
    """Geometric Jacobian of the end point (or pose) w.r.t. the joint variables, ``batch + (f, n_joints)``
    (f = 3, or 6 with ``pose``: position m and rotation rad about world axes, per rad or m of joint).

    A revolute joint contributes ``axis x (p_end - p_joint)`` (and its axis), a prismatic one its axis,
    with the sign of the joint's direction; ``q (..., n_joints)``, ``errors (..., n_params)``."""
    Rs, ps, (_, p) = _elementary_frames(chain, q, errors)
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
