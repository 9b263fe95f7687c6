"""The private kernels of torchcal, in one place: the batched forward model and its autograd Jacobians.

Everything here works on a :class:`~torchcal.kinematics.Chain` without input checks (the public
functions of :mod:`torchcal.kinematics` and :mod:`torchcal.jacobian` check and then call these); the
solver's inner loops call them directly. The conventions are those of :mod:`torchcal.kinematics`:
frames ``(R (..., 3, 3), p (..., 3))`` composed left to right by post-multiplication, values
``nominal + joint + error`` per elementary, SI units. Modules import this one as ``_kernels`` and
use its public names; nothing outside imports another module's ``_private`` names.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import torch


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` in plain Python: the torch function imports sympy on its first call
    (~0.4 s of every process's start-up); this one raises the same way on incompatible shapes."""
    n = max((len(s) for s in shapes), default=0)
    out = [1] * n
    for s in shapes:
        for i, d in enumerate(s, n - len(s)):
            if d != 1:
                if out[i] not in (1, d):
                    raise RuntimeError(f"shapes {[tuple(t) for t in shapes]} cannot be broadcast together")
                out[i] = d
    return torch.Size(out)


def rotate(R: torch.Tensor, axis: int, v: torch.Tensor) -> torch.Tensor:
    """``R @ Rot_axis(v)`` by mixing two columns; R (..., 3, 3), v (...)."""
    return rotate_cs(R, axis, torch.cos(v), torch.sin(v))


def rotate_cs(R: torch.Tensor, axis: int, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """:func:`rotate` with the cosine and sine of the angle given, ``(...)`` each."""
    i, j = (axis + 1) % 3, (axis + 2) % 3
    c, s = c[..., None], s[..., None]
    ci, cj = R[..., :, i], R[..., :, j]
    cols = [None, None, None]
    cols[i], cols[j] = c * ci + s * cj, c * cj - s * ci
    cols[axis] = R[..., :, axis].expand(cols[i].shape)
    return torch.stack(cols, dim=-1)


def jacobian_method(method: str, pose: bool) -> str:
    """The kernel ``method`` names: ``"auto"`` is the faster one for the rows -- twists for poses, the
    carried point's reverse passes for positions (benchmarks/bench_jacobian.py)."""
    if method == "auto":
        return "twist" if pose else "autograd"
    return method


def apply(R, p, e: Elementary, v):
    """Post-multiply frame (R, p) by elementary ``e`` with value ``v``."""
    if e.is_rotation:
        return rotate(R, e.axis, v), p
    return R, p + R[..., :, e.axis] * v[..., None]


def values(chain: Chain, errors: torch.Tensor | None, dtype, device, batch_shape):
    """Per-elementary values from nominal + errors, shape ``batch_shape + (K,)``."""
    nominal, err_of = chain.nominal_tensors(dtype, device)
    if errors is None or chain.n_params == 0:
        return nominal.expand(batch_shape + nominal.shape)
    has = err_of >= 0
    gathered = errors[..., err_of.clamp(min=0)] * has.to(errors.dtype)
    return nominal + gathered


def identity(batch_shape, dtype, device):
    R = torch.eye(3, dtype=dtype, device=device).expand(batch_shape + (3, 3))
    p = torch.zeros(batch_shape + (3,), dtype=dtype, device=device)
    return R, p


def segment_frames(chain: Chain, vals: torch.Tensor, ebatch) -> list:
    """Products of the fixed elementaries of every segment, on the errors' batch shape.

    Returns one ``(R, p)`` per segment of ``chain.segments`` (the base, then the fixed part
    after each joint), or None where a segment has no fixed elementaries.
    """
    els = chain.elementaries
    out = []
    for _, fixed in chain.segments:
        if not fixed:
            out.append(None)
            continue
        R, p = identity(ebatch, vals.dtype, vals.device)
        for k in fixed:
            R, p = apply(R, p, els[k], vals[..., k])
        out.append((R, p))
    return out


def joint_values(chain: Chain, q: torch.Tensor, vals: torch.Tensor) -> list:
    """Value of every joint elementary (joint variable + nominal + error), one tensor per joint."""
    els = chain.elementaries
    return [signed(q[..., els[k].joint], els[k]) + vals[..., k] for k, _ in chain.segments[1:]]


def signed(qj: torch.Tensor, e: Elementary) -> torch.Tensor:
    return qj if e.direction == 1 else -qj


def through_joints(chain: Chain, thetas: list, segs: list, batch, dtype, device):
    """Compose base, joints and fixed segments: ``S_0 J_1(theta_1) S_1 J_2(theta_2) ...``."""
    els = chain.elementaries
    R, p = segs[0] if segs[0] is not None else identity(torch.Size(), dtype, device)
    for (joint_k, _), theta, F in zip(chain.segments[1:], thetas, segs[1:]):
        R, p = apply(R, p, els[joint_k], theta)
        if F is not None:  # einsum: far faster than broadcasting matmul for many 3x3 products
            p = p + torch.einsum("...ij,...j->...i", R, F[1])
            R = torch.einsum("...ij,...jk->...ik", R, F[0])
    return R.expand(batch + (3, 3)), p.expand(batch + (3,))


def carry_point(chain: Chain, inputs: list):
    """TCP by carrying the origin of the last frame back through every elementary, tip to base.

    ``inputs[k]`` is ``(cos, sin)`` of a rotation elementary's value or a translation's value,
    each broadcastable to the batch. Only scalar fields move: the cheapest graph to reverse.
    """
    v = [None, None, None]  # None: exactly zero so far
    for e, J in zip(reversed(chain.elementaries), reversed(inputs)):
        a = e.axis
        if e.is_rotation:
            i, j = (a + 1) % 3, (a + 2) % 3
            c, s = J
            vi, vj = v[i], v[j]
            if vi is None and vj is None:
                continue
            if vi is None:
                v[i], v[j] = -s * vj, c * vj
            elif vj is None:
                v[i], v[j] = c * vi, s * vi
            else:
                v[i], v[j] = c * vi - s * vj, s * vi + c * vj
        else:
            v[a] = J if v[a] is None else v[a] + J
    return v


def compose(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None):
    """End frame ``(R (..., 3, 3), p (..., 3))``.

    Fixed elementaries between two joints depend only on the errors, so they are composed once per
    robot and applied per pose as planes (:func:`end_frames`).
    """
    ebatch = errors.shape[:-1] if errors is not None else torch.Size()
    batch = broadcast_shapes(q.shape[:-1], ebatch)
    if errors is None:
        errors = torch.zeros(chain.n_params, dtype=q.dtype, device=q.device)
    return end_frames(chain, q, errors, batch)


def elementary_frames(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None):
    """Frames *before* each elementary, unfused: lists of ``R_k (..., 3, 3)``, ``p_k (..., 3)``,
    plus the end frame. Used by the hand-derived Jacobian."""
    dtype, device = q.dtype, q.device
    ebatch = errors.shape[:-1] if errors is not None else torch.Size()
    batch = broadcast_shapes(q.shape[:-1], ebatch)
    vals = values(chain, errors, dtype, device, ebatch)
    R, p = identity(batch, dtype, device)
    Rs, ps = [], []
    for k, e in enumerate(chain.elementaries):
        Rs.append(R)
        ps.append(p)
        v = vals[..., k] + (signed(q[..., e.joint], e) if e.joint is not None else 0.0)
        R, p = apply(R, p, e, v.expand(batch))
    return Rs, ps, (R, p)


def tcp(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None) -> torch.Tensor:
    """TCP position without input checks (the solver's inner loop): the tool point carried back
    through every elementary (:func:`_carry_point`), trigonometry of fixed elementaries taken on
    the errors' batch shape."""
    ebatch = errors.shape[:-1] if errors is not None else torch.Size()
    batch = broadcast_shapes(q.shape[:-1], ebatch)
    return stack_point(carry_point(chain, elementary_inputs(chain, q, errors)), batch, q.dtype, q.device)


def elementary_inputs(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None) -> list:
    """What :func:`_carry_point` takes: per elementary ``(cos, sin)`` of a rotation's value or a
    translation's value, fixed ones on the errors' batch shape, joints on the poses'."""
    vals = values(chain, errors, q.dtype, q.device, errors.shape[:-1] if errors is not None else torch.Size())
    inputs = []
    for k, e in enumerate(chain.elementaries):
        v = vals[..., k]
        if e.joint is not None:
            v = signed(q[..., e.joint], e) + v
        inputs.append((torch.cos(v), torch.sin(v)) if e.is_rotation else v)
    return inputs


def stack_point(x: list, batch, dtype, device) -> torch.Tensor:
    """``[x, y, z]`` from :func:`_carry_point` (None for exact zeros) as one ``batch + (3,)`` tensor."""
    zero = torch.zeros((), dtype=dtype, device=device)
    return torch.stack([(zero if c is None else c).expand(batch) for c in x], -1)


def orientation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Small-angle orientation error of ``R`` w.r.t. ``R_target``, rad, world axes, ``(..., 3)``.

    ``vee(skew(R_target R^T)) = sin(theta) * axis``: first-order equal to the rotation vector,
    smooth (no 0/0 at zero error) and what the identification residual uses.
    """
    D = R_target @ R.transpose(-1, -2)
    return 0.5 * torch.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)


def pose_outputs(R, p, R_ref):
    # orientation coordinates linearised about the current rotation
    return torch.cat([p, orientation_error(R, R_ref)], dim=-1)


def position_jacobian_autograd(chain: Chain, q, errors, batch, cols=None, with_joints: bool = False,
                                out_scale: float = 1.0):
    """Position Jacobian by autograd: per-pose leaves for every elementary that carries an error
    (its ``(cos, sin)`` or its translation), one forward pass carrying the tool point, and three
    reverse passes (batched) give every column for every pose. No per-robot derivative and no
    contraction is needed: ``d p / d e_k`` is ``d p / d v_k``. With ``with_joints`` the Jacobian
    w.r.t. the joint variables, ``batch + (3, n_joints)``, is returned too. ``out_scale`` multiplies
    the Jacobians (folded into the cotangents: free)."""
    dtype, device = q.dtype, q.device
    wanted = set(chain.error_names if cols is None else (chain.error_names[c] for c in cols))
    inputs = elementary_inputs(chain, q.detach(), errors.detach())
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
        carried = carry_point(chain, inputs)
        # one reverse pass per coordinate, each from a scalar (a tensor of cotangents would make
        # autograd import sympy, 0.6 s of the first call in every process)
        zero = torch.zeros(batch, dtype=dtype, device=device)
        per_coord = []
        for i, v in enumerate(carried):
            if v is None or not v.requires_grad:
                per_coord.append([None] * len(leaves))
                continue
            last = all(w is None or not w.requires_grad for w in carried[i + 1:])
            per_coord.append(list(torch.autograd.grad(out_scale * v.sum(), leaves, retain_graph=not last,
                                                      allow_unused=True)))
        out = stack_point([None if v is None else v.detach() for v in carried], batch, dtype, device)
    grads = iter(zip(*[[zero if g is None else g for g in gs] for gs in per_coord]))  # per leaf: 3 planes
    columns, joint_cols = {}, {}
    for k in owner:
        e = chain.elementaries[k]
        if e.is_rotation:
            gc, gs = next(grads), next(grads)
            c, s = (t.detach() for t in inputs[k])
            col = [b * c - a * s for a, b in zip(gc, gs)]  # d/dv = cos d/dsin - sin d/dcos
        else:
            col = list(next(grads))
        if e.error in wanted:
            columns[e.error] = col
        if with_joints and e.joint is not None:
            joint_cols[e.joint] = col if e.direction == 1 else [-t for t in col]
    names = chain.error_names if cols is None else [chain.error_names[c] for c in cols]
    J = _columns_last([columns[n] for n in names])  # written once, contiguous (..., 3, P)
    if with_joints:
        Jq = _columns_last([joint_cols[j] for j in range(chain.n_joints)])
        return out, J, Jq
    return out, J


def _columns_last(cols: list) -> torch.Tensor:
    """``P`` columns, each ``f`` planes ``batch``, as one contiguous ``(*batch, f, P)``: whole planes
    stacked, then one transposing copy (2x faster than stacking on a last axis, which interleaves
    every write)."""
    f = len(cols[0])
    J = torch.stack([t for col in cols for t in col], 0)
    J = J.view((len(cols), f) + J.shape[1:])
    nb = J.ndim - 2
    return J.permute(list(range(2, 2 + nb)) + [1, 0]).contiguous()


def pose_jacobian_autograd(chain: Chain, q, errors, batch):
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
    nominal, _ = chain.nominal_tensors(dtype, device)
    errors = errors.detach()
    eflat = errors.reshape(-1, P)

    # per robot: each segment's 12 numbers (R row-major, p) against its own error parameters
    seg_cols, seg_D = [], []
    for _, fixed in chain.segments:
        idx = [chain.error_names.index(els[k].error) for k in fixed if els[k].error is not None]
        seg_cols.append(idx)
        if not fixed or not idx:
            seg_D.append(None)
            continue

        def seg12(e_own, fixed=fixed):
            R, p = identity(torch.Size(), dtype, device)
            n = 0
            for k in fixed:
                v = nominal[k]
                if els[k].error is not None:
                    v = v + e_own[n]
                    n += 1
                R, p = apply(R, p, els[k], v)
            return torch.cat([R.reshape(9), p])

        seg_D.append(vmap(jacfwd(seg12))(eflat[:, idx]).reshape(ebatch + (12, len(idx))))

    # per pose: reverse passes through the joints with expanded copies of the segments
    vals = values(chain, errors, dtype, device, ebatch)
    segs = segment_frames(chain, vals, ebatch)
    thetas = [t.expand(batch) for t in joint_values(chain, q.detach(), vals)]
    with torch.enable_grad():
        leaf_thetas = [t.clone().requires_grad_(True) for t in thetas]
        leaf_segs = [None if F is None else (F[0].expand(batch + (3, 3)).clone().requires_grad_(True),
                                             F[1].expand(batch + (3,)).clone().requires_grad_(True)) for F in segs]
        R, p = through_joints(chain, leaf_thetas, leaf_segs, batch, dtype, device)
        out = pose_outputs(R, p, R.detach())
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
    for (k, _), L in zip(chain.segments[1:], joint_leaves):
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


def tcp_and_jacobian_unchecked(chain: Chain, q, errors, cols, method="auto", pose=False, fd_step=1e-6, out_scale=1.0):
    """:func:`tcp_and_jacobian` without input checks; ``cols`` are column indices; the Jacobian is
    multiplied by ``out_scale``."""
    batch = broadcast_shapes(q.shape[:-1], errors.shape[:-1])
    method = jacobian_method(method, pose)
    if method == "twist":
        return twist_jacobian(chain, q, errors, batch, cols, pose=pose, out_scale=out_scale)
    if method == "autograd" and not pose:
        return position_jacobian_autograd(chain, q, errors, batch, cols, out_scale=out_scale)
    y, J = tcp_and_jacobian_unscaled(chain, q, errors, cols, method, pose, fd_step, batch)
    return y, (J if out_scale == 1.0 else out_scale * J)


def tcp_and_jacobian_unscaled(chain, q, errors, cols, method, pose, fd_step, batch):
    f = 6 if pose else 3
    if method == "autograd":
        y, J = pose_jacobian_autograd(chain, q, errors, batch)
        return y, J[..., cols]
    if method == "analytic":
        Rs, ps, (R, p) = elementary_frames(chain, q, errors)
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
        R0, p0 = compose(chain, q, errors)
        ebig = errors.expand(batch + errors.shape[-1:])
        columns = []
        for c in cols:
            d = torch.zeros_like(ebig)
            d[..., c] = fd_step
            Rp, pp = compose(chain, q, ebig + d)
            Rm, pm = compose(chain, q, ebig - d)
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
        R1, p1 = compose(chain, q1, e1)
        return pose_outputs(R1, p1, R1.detach()) if pose else p1

    jac = jacfwd if method == "jacfwd" else jacrev
    Jf = vmap(jac(single))(ef, qf)
    J = Jf.reshape(batch + (f, chain.n_params))[..., cols]
    R, p = compose(chain, q, errors)
    return ((R, p) if pose else p), J


# ----------------------------------------------------------------------------------------------
# Twist Jacobian: a few large batched products instead of many small elementwise kernels
# ----------------------------------------------------------------------------------------------
#
# Layout: the batch is brought to (E robots, N poses). Per robot: the fixed part of every segment
# and the twists of its columns (tensors (E, ...)). Per pose: the frame at the start of every
# segment as planes -- nine (E, N) rotation entries R[r][k] and three position entries p[r] -- so
# that every elementwise kernel runs over contiguous (E, N) memory, and the columns of a segment
# come from one batched matrix product.


def _segment_columns(chain: Chain, vals, cos, sin, fixed, joint_k, wanted, with_joints):
    """Per robot (``vals (E, K)``): the fixed part of one segment and the twist of every column it owns.

    A column is an elementary whose value moves the end point: the joint elementary that opens the
    segment (if its error is wanted, or ``with_joints``) and every fixed elementary with a wanted
    error. Each is given in the frame at the start of the segment (after its joint) by its unit
    axis ``u`` and, for rotations, a point ``o`` on the axis (``(3,)`` constants or ``(E, 3)``).

    Returns ``(S, specs)``: ``S = (R (E, 3, 3), p (E, 3))`` the product of the fixed elementaries
    (None when there are none) and ``specs`` a list of ``(elementary index, u, o or None)``.
    """
    els = chain.elementaries
    dtype, device = vals.dtype, vals.device
    E = vals.shape[0]

    def unit(a):
        u = torch.zeros(3, dtype=dtype, device=device)
        u[a] = 1.0
        return u

    specs = []
    if joint_k is not None and (els[joint_k].error in wanted or with_joints):
        e = els[joint_k]
        specs.append((joint_k, unit(e.axis), torch.zeros(3, dtype=dtype, device=device) if e.is_rotation else None))
    R = p = None  # None: the identity so far
    for k in fixed:
        e = els[k]
        if e.error in wanted:
            u, o = (unit(e.axis), torch.zeros(3, dtype=dtype, device=device)) if R is None else (R[:, :, e.axis], p)
            specs.append((k, u, o if e.is_rotation else None))
        if R is None:
            R, p = identity((E,), dtype, device)
        if e.is_rotation:
            R = rotate_cs(R, e.axis, cos[:, k], sin[:, k])
        else:
            p = p + R[:, :, e.axis] * vals[:, k, None]
    return (None if R is None else (R, p)), specs


def _twists(specs, E, dtype, device, scale: float) -> torch.Tensor:
    """Per robot, the unit twists ``xi = (u, d) (E, 6, n)`` of a segment's columns in the frame at
    its start -- a rotation about axis ``u`` through ``o`` is ``(u, o x u)``, a translation along ``u``
    is ``(0, u)`` -- times ``scale``."""
    zero = torch.zeros(3, dtype=dtype, device=device)
    us = torch.stack([u.expand(E, 3) for _, u, _ in specs], -1)  # (E, 3, n)
    rot = torch.tensor([o is not None for _, _, o in specs], dtype=dtype, device=device)
    os_ = torch.stack([(zero if o is None else o).expand(E, 3) for _, _, o in specs], -1)
    xi = torch.cat([us * rot, torch.linalg.cross(os_, us, dim=-2) * rot + us * (1.0 - rot)], -2)
    return xi * scale if scale != 1.0 else xi


def _canonical(q, errors, batch):
    """Bring the batch to ``(E robots, N poses)``: dims where the errors vary are robots, dims where
    they broadcast are poses. Returns ``(q (E, N, n), errors (E, P), shape, perm)``: ``shape`` the
    batch in robot-then-pose order and ``perm`` the permutation back to ``batch`` (None: identity)."""
    nb = len(batch)
    eb = (1,) * (nb - (errors.ndim - 1)) + tuple(errors.shape[:-1])
    robot = [i for i in range(nb) if eb[i] == batch[i]]
    pose = [i for i in range(nb) if eb[i] != batch[i]]
    order = robot + pose
    E = N = 1
    for i in robot:
        E *= batch[i]
    for i in pose:
        N *= batch[i]
    qe = q.expand(tuple(batch) + q.shape[-1:])
    ee = errors.reshape(eb + errors.shape[-1:]).expand(tuple(batch[i] if i in robot else 1 for i in range(nb))
                                                       + errors.shape[-1:])
    if order != list(range(nb)):
        qe = qe.permute(order + [nb])
        ee = ee.permute(order + [nb])
        perm = [order.index(i) for i in range(nb)]
    else:
        perm = None
    shape = tuple(batch[i] for i in order)
    return qe.reshape(E, N, q.shape[-1]), ee.reshape(E, errors.shape[-1]), shape, perm


def _restore(t: torch.Tensor, shape, perm, tail: int) -> torch.Tensor:
    """``t (E, N, *trailing)`` back to the caller's batch (inverse of :func:`_canonical`)."""
    t = t.reshape(tuple(shape) + t.shape[2:])
    if perm is None:
        return t
    nb = len(shape)
    return t.permute(perm + list(range(nb, nb + tail)))


def _forward(chain: Chain, q, errors, wanted=frozenset(), with_joints: bool = False):
    """The forward pass of :func:`twist_jacobian` on the canonical batch, ``q (E, N, n)``, ``errors (E, P)``.

    Returns ``(R, p)`` the end frame as planes (``R[r][k]``, ``p[r]``, each ``(E, N)`` or a per-robot
    ``(E, 1)``), ``starts``: per segment the frame at its start as planes (None for the base), and
    ``specs`` per segment (:func:`_segment_columns`).
    """
    dtype, device = q.dtype, q.device
    els = chain.elementaries
    E = q.shape[0]
    vals = values(chain, errors, dtype, device, (E,))
    cos, sin = torch.cos(vals), torch.sin(vals)
    vcol = vals.T.contiguous()[..., None]  # (K, E, 1): contiguous per-robot operands run far faster
    one, zero = torch.ones(E, 1, dtype=dtype, device=device), torch.zeros(E, 1, dtype=dtype, device=device)
    R = [[one if r == k else zero for k in range(3)] for r in range(3)]
    p = [zero, zero, zero]
    starts, per_segment = [], []
    for joint_k, fixed in chain.segments:
        if joint_k is not None:
            e = els[joint_k]
            theta = signed(q[..., e.joint], e) + vcol[joint_k]  # (E, N)
            if e.is_rotation:
                i, j = (e.axis + 1) % 3, (e.axis + 2) % 3
                c, s = torch.cos(theta), torch.sin(theta)
                for row in R:
                    row[i], row[j] = c * row[i] + s * row[j], c * row[j] - s * row[i]
            else:
                p = [p[r] + R[r][e.axis] * theta for r in range(3)]
        starts.append(None if joint_k is None else ([list(row) for row in R], list(p)))
        S, specs = _segment_columns(chain, vals, cos, sin, fixed, joint_k, wanted, with_joints)
        per_segment.append(specs)
        if S is None:
            continue
        Sc = torch.cat([S[0].reshape(E, 9), S[1]], -1).T.contiguous()[..., None]  # (12, E, 1): R[j][k], p[j]
        p = [torch.addcmul(torch.addcmul(torch.addcmul(p[r], R[r][0], Sc[9]), R[r][1], Sc[10]), R[r][2], Sc[11])
             for r in range(3)]
        R = [[torch.addcmul(torch.addcmul(row[0] * Sc[k], row[1], Sc[3 + k]), row[2], Sc[6 + k]) for k in range(3)]
             for row in R]
    return (R, p), starts, per_segment


def _planes(planes, E: int, N: int) -> torch.Tensor:
    """Stack planes ``(E, N)`` or ``(E, 1)`` on a last axis: ``(E, N, len(planes))``. Stacked whole
    planes first, then one batched transpose: an interleaving stack is 3x slower (and slower still
    on two threads, which share the output's cache lines)."""
    return torch.stack([t.expand(E, N) for t in planes], 1).transpose(1, 2).contiguous()


def _rotations(R, E: int, N: int) -> torch.Tensor:
    """The rotation planes ``R[r][k]`` as one ``(E, N, 3, 3)`` tensor."""
    return _planes([R[r][k] for r in range(3) for k in range(3)], E, N).view(E, N, 3, 3)


def end_frames(chain: Chain, q, errors, batch):
    """End frame ``(R batch + (3, 3), p batch + (3,))`` by the forward pass of :func:`twist_jacobian`."""
    qc, ec, shape, perm = _canonical(q, errors, batch)
    E, N = qc.shape[:2]
    (R, p), _, _ = _forward(chain, qc, ec)
    return _restore(_rotations(R, E, N), shape, perm, 2), _restore(_planes(p, E, N), shape, perm, 1)


def twist_jacobian(chain: Chain, q, errors, batch, cols=None, with_joints: bool = False, pose: bool = False,
                   out_scale: float = 1.0):
    """End point (or frame) and its Jacobian w.r.t. the error parameters, by twists and a few batched
    products -- the same numbers as :func:`position_jacobian_autograd` / :func:`pose_jacobian_autograd`.
    For poses 7x faster than the autograd kernel (no forward-mode pass per segment, no six reverse
    passes); for positions alone the reverse passes of the carried point are faster on a CPU (they
    move 3 planes, this kernel 12 per frame), so ``method="auto"`` takes those.

    Every column is the twist of one elementary: a rotation about the unit axis ``a`` through the
    point ``c`` moves the end point ``p`` by ``a x (p - c)`` and turns the frame at the rate ``a``; a
    translation along ``a`` moves it by ``a``. In the frame ``G`` at the start of the elementary's
    segment (after its joint) the twist ``xi = (u, o x u)`` (or ``(0, u)``) depends on the errors
    only: one per robot. The world twist is ``Ad_G xi`` and the position column
    ``[p_G - p]_x R_G u + R_G d`` is linear in ``xi`` with the pose's ``3 x 6`` matrix
    ``[[p_G - p]_x R_G, R_G]``: one batched product per segment gives all of its columns for all
    poses -- no per-column kernel and no reverse pass.

    Args:
        q: ``(..., n_joints)``; errors: ``(..., n_params)`` (e.g. ``(B, 1, P)`` for ``B`` robots whose
            poses are on the next axis); batch: the broadcast batch shape.
        cols: error columns wanted (default all), in any order.
        with_joints: also return the Jacobian w.r.t. the joint variables, ``batch + (f, n_joints)``.
        pose: 6 rows (position, then the angular rate about world axes) instead of 3.
        out_scale: multiplies the Jacobians.

    Returns:
        ``(p, J[, Jq])`` for positions, ``((R, p), J[, Jq])`` for poses; ``J batch + (f, len(cols))``.
    """
    dtype, device = q.dtype, q.device
    els = chain.elementaries
    names = chain.error_names
    cols = list(range(len(names))) if cols is None else list(cols)
    qc, ec, shape, perm = _canonical(q, errors, batch)
    E, N = qc.shape[:2]
    (R, p), starts, per_segment = _forward(chain, qc, ec, {names[c] for c in cols}, with_joints)
    f = 6 if pose else 3
    zero = torch.zeros((), dtype=dtype, device=device).expand(E, N)

    # one product per segment: a twist (a, m) in the world moves the end point by a x p + m; with
    # (a, m) = Ad_G (u, d) the column is [p_G - p]_x R_G u + R_G d (angular rows: R_G u). Row r of
    # the pose's matrix is [([r] x R_G)[r, :], R_G[r, :]] (and [R_G[r, :], 0] for angular rows).
    blocks, order = [], []
    for start, specs in zip(starts, per_segment):
        if not specs:
            continue
        xi = _twists(specs, E, dtype, device, out_scale)
        if start is None:  # G is the robot's base frame
            one = torch.ones((), dtype=dtype, device=device).expand(E, N)
            RG = [[one if r == k else zero for k in range(3)] for r in range(3)]
            rv = [-t for t in p]
        else:
            RG, pG = start
            rv = [pG[r] - p[r] for r in range(3)]
        rows = []
        for r in range(3):
            a, b = (r + 1) % 3, (r + 2) % 3  # (rv x col_k)_r = rv_a R[b][k] - rv_b R[a][k]
            rows += [rv[a] * RG[b][k] - rv[b] * RG[a][k] for k in range(3)] + RG[r]
        if pose:
            for r in range(3):
                rows += RG[r] + [zero, zero, zero]
        phi = _planes(rows, E, N).view(E, N * f, 6)
        blocks.append(torch.bmm(phi, xi))  # (E, N f, n)
        order += [k for k, _, _ in specs]
    J_all = torch.cat(blocks, -1) if len(blocks) > 1 else blocks[0] if blocks else p[0].new_zeros(E, N * f, 0)
    J_all = J_all.view(E, N, f, -1)
    where = {els[k].error: i for i, k in enumerate(order) if els[k].error is not None}
    pick = [where[names[c]] for c in cols]
    J = J_all if pick == list(range(J_all.shape[-1])) else J_all[..., pick]
    J = _restore(J, shape, perm, 2)
    pw = _restore(_planes(p, E, N), shape, perm, 1)
    out = (_restore(_rotations(R, E, N), shape, perm, 2), pw) if pose else pw
    if with_joints:
        jpos = {els[k].joint: i for i, k in enumerate(order) if els[k].joint is not None}
        sign = torch.tensor([els[order[jpos[j]]].direction for j in range(chain.n_joints)], dtype=dtype, device=device)
        Jq = _restore(J_all[..., [jpos[j] for j in range(chain.n_joints)]] * sign, shape, perm, 2)
        return out, J, Jq
    return out, J


# ---- the nominal walk of planning: frames before given elementaries, skipping exact zeros ----------------
@functools.lru_cache(maxsize=64)
def jacobian_layout(chain: Chain):
    """Per elementary whether it moves the frame (joints and non-zero fixed values), and the
    elementary index of every joint (each joint drives one elementary); cached per chain (by value)."""
    els = chain.elementaries
    moves = tuple(e.joint is not None or e.nominal != 0.0 for e in els)
    index = {e.joint: k for k, e in enumerate(els) if e.joint is not None}
    return moves, index


@dataclass(frozen=True)
class WalkStep:
    """One frame-moving elementary of the nominal walk: ``axis`` (0, 1, 2) and, for a rotation, the
    two columns it mixes ``(i, j)``; a joint's index and sign, or the fixed value's ``(cos, sin)``
    (rotation) or value (translation) as 0-dim tensors, computed once."""

    rotation: bool
    axis: int
    mix: tuple[int, int]
    joint: int | None
    direction: int
    nominal: torch.Tensor
    fixed: tuple | torch.Tensor | None


@functools.lru_cache(maxsize=64)
def walk_steps(chain: Chain, dtype: torch.dtype, device: torch.device) -> tuple:
    """Per elementary of ``chain`` its :class:`WalkStep`, or None where it leaves the frame unchanged
    (a fixed value of exactly zero); cached per chain (by value), dtype and device."""
    moves, _ = jacobian_layout(chain)
    nominal, _ = chain.nominal_tensors(dtype, device)
    steps = []
    for k, e in enumerate(chain.elementaries):
        if not moves[k]:
            steps.append(None)
            continue
        fixed = None
        if e.joint is None:
            fixed = (torch.cos(nominal[k]), torch.sin(nominal[k])) if e.is_rotation else nominal[k]
        steps.append(WalkStep(e.is_rotation, e.axis, ((e.axis + 1) % 3, (e.axis + 2) % 3), e.joint, e.direction,
                           nominal[k], fixed))
    return tuple(steps)


def frames_before(chain: Chain, q: torch.Tensor, ks, end: bool = True):
    """Frames ``(columns, p)`` *before* the elementaries ``ks`` on the nominal chain (the rotation as
    its three columns, each ``(..., 3)``, and the origin ``(..., 3)``), and the end frame (None when
    ``end`` is False: the walk stops after the last of ``ks``).

    The frames of :func:`elementary_frames` (the same operations in the same
    order), skipping the fixed elementaries of value exactly zero: a rotation by 0 or a
    translation by 0 leaves a frame unchanged, so the result is the same to the bit (up to the
    sign of exact zeros) at about half the cost. Every column comes from the same products and
    sums as :func:`rotate` and :func:`apply` form (IEEE
    products and sums are exact-rounded, so the same bits), but the columns are kept apart (no
    stacking), a fixed value's cosine and sine are taken once per chain, and the frames before the
    first joint stay unbatched.
    """
    steps = walk_steps(chain, q.dtype, q.device)
    batch = q.shape[:-1]
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    cols, p = [eye[:, 0], eye[:, 1], eye[:, 2]], torch.zeros(3, dtype=q.dtype, device=q.device)
    want = set(ks)
    stop = len(steps) if end else max(want)
    shape = batch + (3,)
    saved = {}
    for k in range(stop):
        if k in want:
            saved[k] = ([c.expand(shape) for c in cols], p.expand(shape))
        st = steps[k]
        if st is None:
            continue
        if st.joint is not None:
            v = st.nominal + (q[..., st.joint] if st.direction == 1 else -q[..., st.joint])
        if st.rotation:
            c, s = st.fixed if st.joint is None else (torch.cos(v)[..., None], torch.sin(v)[..., None])
            i, j = st.mix
            ci, cj = cols[i], cols[j]
            cols = list(cols)
            cols[i], cols[j] = c * ci + s * cj, c * cj - s * ci
        else:
            p = p + cols[st.axis] * (st.fixed if st.joint is None else v[..., None])
    frame = ([c.expand(shape) for c in cols], p.expand(shape))
    if stop in want:
        saved[stop] = frame
    return saved, (frame if end else None)


def nominal_position_jacobian(chain: Chain, q: torch.Tensor, joints: Sequence[int]):
    """TCP position and its Jacobian w.r.t. the given joints on the nominal chain, ``(..., 3)``,
    ``(..., 3, len(joints))`` (frames from :func:`frames_before`): the Jacobian planning's IK steers by."""
    _, index = jacobian_layout(chain)
    els = chain.elementaries
    ks = [index[j] for j in joints]
    saved, (_, p) = frames_before(chain, q, ks)
    cols = []
    for k in ks:
        e = els[k]
        Rk, pk = saved[k]
        axis = Rk[e.axis] * e.direction
        cols.append(torch.linalg.cross(axis, p - pk) if e.is_rotation else axis)
    return p, torch.stack(cols, -1)
