"""Non-geometric errors: joint compliance, gear transmission harmonics, gravity deflections, scalar drift.

Interface. A *physical* term maps joint angles to a joint-space correction that is linear in
its parameters: ``correction(q, theta) = basis(q) @ theta``, ``q (..., n)`` rad, ``theta (..., P)``
SI, result ``(..., n)`` rad; ``names`` label the parameters. The actual joint angle is
``q + sum of corrections``, and the TCP follows from the geometric chain at that angle, so the
same batched solver identifies geometric and physical parameters together (the Jacobian of a
term is ``d p / d q @ basis(q)``). Learned terms (networks fitted on what the physical model leaves)
are in :mod:`torchcal.learned`.

Joint compliance (:func:`JointCompliance`, a preset of the generic :class:`GravityCompliance` with known
masses): ``dq_j = k_j tau_j(q)`` with ``tau_j`` the gravity torque about joint j of a point-mass link model
(a mass at the end of every link, at the nominal geometry) and ``k_j`` in rad/(N m). The PUMA-560 masses below are the usual literature values (Armstrong, Khatib & Burdick
1986: 17.4 kg upper arm, 4.8 kg forearm, 0.82 / 0.34 / 0.09 kg wrist links) plus 1 kg at the tool,
placed at the ends of the links (their frames' origins): crude, documented, enough to give the
configuration dependence of real compliance errors.

Gear harmonics: ``dq_j = sum_n a_jn sin(n q_j) + b_jn cos(n q_j)`` for the chosen multiples ``n``.
A multiple ``n = 0`` is a constant -- exactly a joint offset, which the identifiability
analysis then names as dependent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .errors import check_choice
from .kinematics import Chain, random_configurations
from .model import CalibrationModel
from .terms import ErrorTerm, as_context
from . import _kernels as kernels

__all__ = ["PUMA560_MASSES", "PUMA560_PAYLOAD", "JointCompliance", "GearHarmonics", "gravity_torques"]

PUMA560_MASSES = (0.0, 17.4, 4.8, 0.82, 0.34, 0.09)  # kg at the end of links 1..6 (after the base link)
PUMA560_PAYLOAD = 1.0  # kg at the tool point
STANDARD_GRAVITY = 9.81  # m/s^2
GRAVITY = (0.0, 0.0, -STANDARD_GRAVITY)


def gravity_torques(chain: Chain, q: torch.Tensor, masses: Sequence[float], payload: float = 0.0,
                    gravity: Sequence[float] = GRAVITY) -> torch.Tensor:
    """Gravity torque about every joint axis, N m, ``(..., n_joints)``.

    ``masses[i]`` is a point mass at the end of link ``i + 1`` of the chain (link 0 is the base),
    ``payload`` one at the TCP; a mass loads the joints of its own and earlier links. ``gravity``: m/s^2 in the
    base frame.
    """
    Rs, ps, (_, p_end) = kernels.elementary_frames(chain, q, None)
    ends, where, k = [], {}, 0
    for L, link in enumerate(chain.links):
        for e in link.elementaries:
            if e.joint is not None:
                where[e.joint] = (L, k)
            k += 1
        ends.append(ps[k] if k < len(ps) else p_end)
    loads = [(L, m, ends[L]) for L, m in zip(range(1, len(chain.links)), masses) if m] + \
        ([(len(chain.links), payload, p_end)] if payload else [])
    g = torch.tensor(tuple(gravity), dtype=q.dtype, device=q.device)
    tau = []
    for j in range(chain.n_joints):
        Lj, kj = where[j]
        e = chain.elementaries[kj]
        axis = Rs[kj][..., :, e.axis] * e.direction
        t = torch.zeros(q.shape[:-1], dtype=q.dtype, device=q.device)
        for L, m, c in loads:
            if L >= Lj:
                t = t + (torch.linalg.cross(c - ps[kj], (m * g).expand_as(c)) * axis).sum(-1)
        tau.append(t)
    return torch.stack(tau, -1)


# The scenario's default non-geometric truth: compliance of joints 2, 3, 5 and once/twice-per-turn
# harmonics of joints 1-3, scaled so that their mean effect over the standard E2 evaluation poses is
# 10 % of the geometric initial error (1.66 of 16.6 mm), as the paper's "90 % geometric" suggests.
DEFAULT_NONGEOMETRIC = {
    "k2": 3.6e-5, "k3": 5.4e-5, "k5": 9.0e-5,  # rad / (N m)
    **{n: math.radians(v) for n, v in {
        "h1s1": 0.018, "h1c1": -0.018, "h1s2": 0.009, "h1c2": 0.0126,
        "h2s1": -0.0054, "h2c1": 0.018, "h2s2": 0.0036, "h2c2": -0.0144,
        "h3s1": 0.018, "h3c1": 0.0072, "h3s2": -0.0108, "h3c2": 0.0162}.items()},
}


def puma560_terms(chain: Chain):
    """The PUMA-560 as a :class:`~torchcal.model.CalibrationModel` with the default physical terms:
    compliance of joints 2, 3, 5 and harmonics (multiples 1 and 2) of joints 1-3."""
    return CalibrationModel(chain, terms=(JointCompliance(chain), GearHarmonics(chain)))


__all__ += ["DEFAULT_NONGEOMETRIC", "puma560_terms"]



class _BasisMemo:
    """The last few ``basis(q)`` results of a term, looked up by the *value* of ``q``.

    The LM evaluates the residual many times at the same joint readings (only the parameters
    change), and a gravity regressor costs a forward kinematics pass; the solver hands the model a
    fresh gather ``q[active]`` each time, so the lookup compares values (``torch.equal``), not
    identities. ``q`` is kept as a clone, so later in-place edits of the caller's tensor cannot
    alias an entry; the stored basis is read-only by contract (callers combine it, never write
    into it). Tensors that carry autograd or functorch state are never memoised."""

    def __init__(self, size: int = 4, owner=None):
        self.size, self.owner = size, owner  # owner: what the stored results were computed for
        self.entries: list[tuple[torch.Tensor, torch.Tensor]] = []

    @staticmethod
    def plain(q: torch.Tensor) -> bool:
        """``q`` is an ordinary tensor (no gradient, no vmap / jvp wrapper)."""
        return not q.requires_grad and not torch._C._functorch.is_functorch_wrapped_tensor(q)

    def get(self, q: torch.Tensor, compute):
        """``compute(q)`` (``(..., n_joints, P)``), or the stored result for equal readings ``q (..., n)``."""
        if not self.plain(q):
            return compute(q)
        for i, (k, v) in enumerate(self.entries):
            if k.shape == q.shape and k.dtype == q.dtype and k.device == q.device and torch.equal(k, q):
                if i:
                    self.entries.insert(0, self.entries.pop(i))
                return v.clone()  # a caller may modify what it gets
        out = compute(q)
        if self.plain(out):
            self.entries.insert(0, (q.detach().clone(), out.clone()))
            del self.entries[self.size:]
        return out


class GravityCompliance(ErrorTerm):
    """Gravity-driven joint deflections for any serial chain: ``dq_j = sum_c k_jc tau_jc(q)``.

    ``tau_jc = ((c(q) - p_j(q)) x g) . a_j(q)`` is the torque about joint j's axis ``a_j`` of a
    unit weight at a point ``c`` downstream of it (the origins of the later joints and the chain's
    end point), computed on the nominal chain; ``k_jc`` (rad per N m of a 1 kg weight, i.e. the
    product of the joint's compliance and a lumped mass) are the parameters ``grav.<joint>@<point>``.
    Link masses and centres are unknown; their gravity torques are combinations of these
    regressors, and the identifiability analysis removes the ones the data cannot separate.

    Args:
        chain: the robot chain (nominal geometry; gravity along ``gravity`` in its base frame).
        joints: 0-based joints that deflect (default every revolute joint whose axis is not
            parallel to gravity at every pose, decided on the chain's zero configuration: axes
            along gravity carry no gravity torque).
        gravity: unit direction of gravity in the base frame (default ``-z``), m/s^2 folded into k.
        points: ``"joints+tip"`` (default) or ``"tip"`` (a unit weight at the end point only).
        masses: known point masses, kg, at the ends of links 1, 2, ... (and ``payload`` at the end point): then
            one compliance per joint, ``dq_j = k_j tau_j(q)`` with ``tau_j`` their gravity torque
            (:func:`gravity_torques`, ``g = 9.81 m/s^2`` along ``gravity``), parameters ``grav.<joint>``
            (``naming="puma"``: ``k<j+1>``) in rad/(N m) -- the PUMA's :func:`JointCompliance` is this preset.
    """

    def __init__(self, chain: Chain, joints: Sequence[int] | None = None, gravity=(0.0, 0.0, -1.0),
                 points: str = "joints+tip", joint_names: Sequence[str] | None = None,
                 masses: Sequence[float] | None = None, payload: float = 0.0, naming: str = "grav"):
        check_choice("points", points, ("joints+tip", "tip"))
        check_choice("naming", naming, ("grav", "puma"))
        self.chain = chain
        self.gravity = tuple(float(v) for v in gravity)
        self.masses = None if masses is None else tuple(float(m) for m in masses)
        self.payload = float(payload)
        els = chain.elementaries
        self._joint_el = {e.joint: k for k, e in enumerate(els) if e.joint is not None}
        names = list(joint_names or chain.meta.get("joints") or [f"q{j + 1}" for j in range(chain.n_joints)])
        if joints is None:
            q0 = torch.zeros(1, chain.n_joints, dtype=torch.float64, device="cpu")
            Rs, _, _ = kernels.elementary_frames(chain, q0, None)
            g = torch.tensor(self.gravity, dtype=torch.float64, device="cpu")
            joints = [j for j in range(chain.n_joints) if els[self._joint_el[j]].is_rotation and
                      float(torch.linalg.cross(Rs[self._joint_el[j]][0, :, els[self._joint_el[j]].axis], g).norm()) > 1e-6]
        self.joints = tuple(joints)
        self.points = points
        self._pairs = []
        if self.masses is not None:  # one known load per joint (``points`` does not apply)
            self._weight = tuple(STANDARD_GRAVITY * v for v in self.gravity)  # m/s^2: the masses' weight
            self.names = tuple(f"k{j + 1}" if naming == "puma" else f"grav.{names[j]}" for j in self.joints)
            return
        for j in self.joints:
            later = [] if points == "tip" else [c for c in range(j + 1, chain.n_joints)]
            for c in later:
                self._pairs.append((j, c))
            self._pairs.append((j, None))
        # a point on joint j's axis (a DH origin along it, e.g. the UR's wrist) never loads the joint: its
        # regressor is rounding noise, which a column-normalised rank test would take for a parameter
        self._pairs = [pc for pc in self._pairs if not self._vanishes(pc)]
        self.names = tuple(f"grav.{names[j]}@{'tip' if c is None else names[c]}" for j, c in self._pairs)

    def _vanishes(self, pair, n: int = 64, rtol: float = 1e-9) -> bool:

        q = random_configurations(self.chain, n, torch.Generator().manual_seed(0), torch.float64)
        Rs, ps, (_, p_end) = kernels.elementary_frames(self.chain, q, None)
        j, c = pair
        k = self._joint_el[j]
        lever = (p_end if c is None else ps[self._joint_el[c]]) - ps[k]
        axis = Rs[k][..., :, self.chain.elementaries[k].axis]
        g = torch.tensor(self.gravity, dtype=q.dtype, device=q.device).expand_as(lever)
        tau = (torch.linalg.cross(lever, g) * axis).sum(-1)
        return float(tau.abs().max()) <= rtol * max(float(lever.norm(dim=-1).max()), 1e-12)

    def basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(..., n_joints, P)``: joint deflection per unit parameter, rad (memoised by the value of
        ``q (..., n)``: the solver asks again at the same readings every iteration)."""
        defined_by = (self.chain, self.gravity, self.masses, self.payload)  # a changed term computes afresh
        memo = self.__dict__.get("_memo")
        if memo is None or memo.owner != defined_by:
            memo = self.__dict__["_memo"] = _BasisMemo(owner=defined_by)
        return memo.get(q, self._basis)

    def _basis(self, q: torch.Tensor) -> torch.Tensor:
        """:meth:`basis`, computed."""
        if self.masses is not None:
            tau = gravity_torques(self.chain, q, self.masses, self.payload, self._weight)
            B = torch.zeros(q.shape + (len(self.joints),), dtype=q.dtype, device=q.device)
            for i, j in enumerate(self.joints):
                B[..., j, i] = tau[..., j]
            return B
        Rs, ps, (_, p_end) = kernels.elementary_frames(self.chain, q, None)
        g = torch.tensor(self.gravity, dtype=q.dtype, device=q.device)
        els = self.chain.elementaries
        out = torch.zeros(q.shape + (len(self._pairs),), dtype=q.dtype, device=q.device)
        for i, (j, c) in enumerate(self._pairs):
            k = self._joint_el[j]
            axis = Rs[k][..., :, els[k].axis] * els[k].direction
            point = p_end if c is None else ps[self._joint_el[c]]
            out[..., j, i] = (torch.linalg.cross(point - ps[k], g.expand_as(point)) * axis).sum(-1)
        return out

    def __repr__(self) -> str:
        loads = f"masses={self.masses}" if self.masses is not None else f"points={self.points!r}"
        return f"GravityCompliance(joints={self.joints}, {loads}, {len(self.names)} parameters)"


__all__ += ["GravityCompliance"]


class JointHarmonics(ErrorTerm):
    """Gear transmission harmonics for any serial chain: ``dq_j = sum_n s_jn sin(n q_j) + c_jn cos(n q_j)``.

    Parameters ``harm.<joint>.s<n>`` and ``harm.<joint>.c<n>`` (rad) for every joint of ``joints``
    (0-based; default every revolute joint) and multiple ``n`` of ``multiples``. A multiple ``0`` gives
    only the constant ``harm.<joint>.c0`` -- exactly the joint's offset, which
    :func:`torchcal.identifiability.identifiable_parameters` then removes and names with it.
    """

    def __init__(self, chain: Chain, joints: Sequence[int] | None = None, multiples: Sequence[int] = (1, 2),
                 joint_names: Sequence[str] | None = None, naming: str = "harm"):
        check_choice("naming", naming, ("harm", "puma"))
        els = chain.elementaries
        rev = [e.joint for e in els if e.joint is not None and e.is_rotation]
        self.chain = chain
        self.joints = tuple(sorted(rev) if joints is None else joints)
        self.multiples = tuple(int(n) for n in multiples)
        if any(n < 0 for n in self.multiples) or len(set(self.multiples)) != len(self.multiples):
            raise ValueError(f"JointHarmonics: multiples must be distinct integers >= 0, got {multiples}")
        names = list(joint_names or chain.meta.get("joints") or [f"q{j + 1}" for j in range(chain.n_joints)])
        # the paper-style table (naming="puma") keeps the sine of a multiple 0 too: a zero column, named as such
        # by the identifiability analysis
        self._cols = [(j, n, sc) for j in self.joints for n in self.multiples
                      for sc in (("c",) if n == 0 and naming == "harm" else "sc")]
        self.names = tuple(f"harm.{names[j]}.{sc}{n}" if naming == "harm" else f"h{j + 1}{sc}{n}"
                           for j, n, sc in self._cols)

    def basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(..., n_joints, P)``: joint correction per unit parameter, rad."""
        out = torch.zeros(q.shape + (len(self._cols),), dtype=q.dtype, device=q.device)
        for i, (j, n, sc) in enumerate(self._cols):
            out[..., j, i] = torch.sin(n * q[..., j]) if sc == "s" else torch.cos(n * q[..., j])
        return out

    def __repr__(self) -> str:
        return f"JointHarmonics(joints={self.joints}, multiples={self.multiples}, {len(self.names)} parameters)"




def JointCompliance(chain: Chain, joints: Sequence[int] = (1, 2, 4), masses: Sequence[float] = PUMA560_MASSES,
                    payload: float = PUMA560_PAYLOAD) -> GravityCompliance:
    """The PUMA-560's joint compliance, a preset of :class:`GravityCompliance` with known masses: ``dq_j = k_j
    tau_j(q)`` for ``joints`` (0-based; default 2, 3, 5), ``tau_j`` the gravity torque of :data:`PUMA560_MASSES`
    at the ends of the links and :data:`PUMA560_PAYLOAD` at the tool; parameters ``k<j+1>`` in rad/(N m) (the
    names of :data:`DEFAULT_NONGEOMETRIC`)."""
    return GravityCompliance(chain, joints=joints, masses=masses, payload=payload, naming="puma")


def GearHarmonics(chain: Chain, joints: Sequence[int] = (0, 1, 2), multiples: Sequence[int] = (1, 2)) -> JointHarmonics:
    """The PUMA-560's gear harmonics, a preset of :class:`JointHarmonics`: joints 1-3 (0-based ``joints``), once-
    and twice-per-turn, parameters ``h<j+1>s<n>``, ``h<j+1>c<n>`` in rad (the names of :data:`DEFAULT_NONGEOMETRIC`)."""
    return JointHarmonics(chain, joints=joints, multiples=multiples, naming="puma")


__all__ += ["JointHarmonics"]


class ScalarDrift(ErrorTerm):
    """Joint offsets that drift linearly with a measured scalar (e.g. temperature):
    ``dq_j = c_j (s - s_0)``, parameters ``drift.<joint>`` in rad per unit of ``s``.

    The scalar comes per sample from the data (``Measurements.temperature`` for ``"temperature"``) through
    the ``context`` argument of :meth:`torchcal.model.CalibrationModel.predict` and
    :func:`torchcal.identify.identify`. ``reference`` ``s_0`` is the scalar at which the geometric
    parameters hold (default 0; :func:`torchcal.calibrate.calibrate` uses the training data's mean).

    Args:
        chain: the robot chain. joints: 0-based joints that drift (default every joint).
        scalar: the context key. reference: ``s_0``.
    """

    def __init__(self, chain: Chain, joints: Sequence[int] | None = None, scalar: str = "temperature",
                 reference: float = 0.0, joint_names: Sequence[str] | None = None):
        self.chain = chain
        self.joints = tuple(range(chain.n_joints) if joints is None else joints)
        self.scalar = str(scalar)
        self.reference = float(reference)
        self.context_keys = (self.scalar,)
        names = list(joint_names or chain.meta.get("joints") or [f"q{j + 1}" for j in range(chain.n_joints)])
        self.names = tuple(f"drift.{names[j]}" for j in self.joints)

    def basis(self, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """``(..., n_joints, P)``: joint correction per unit parameter, rad per unit of the scalar."""
        s = as_context(context, q, q.shape[:-1])[self.scalar] - self.reference
        out = torch.zeros(q.shape + (len(self.joints),), dtype=q.dtype, device=q.device)
        for i, j in enumerate(self.joints):
            out[..., j, i] = s
        return out

    def __repr__(self) -> str:
        return f"ScalarDrift({self.scalar!r}, joints={self.joints}, reference={self.reference:g})"


__all__ += ["ScalarDrift"]
