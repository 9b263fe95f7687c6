"""Elementary transforms, serial chains of them, and the batched forward model.

Conventions (written once, used everywhere in torchcal)
-------------------------------------------------------
* Homogeneous frames are 4x4 matrices acting on column vectors: a point ``x``
  given in frame ``i`` is ``T_0i @ [x, 1]`` in frame ``0``.
* A chain is composed left to right, in the order the equations are written:
  ``T = E_1 @ E_2 @ ... @ E_K``. Each elementary transform ``E_k`` is moved
  *relative to the frame reached so far* (post-multiplication), so a base or
  world->base transform is the first element and the tool the last.
* Every elementary ``E_k`` is a translation along, or a rotation about, one
  axis of the current frame by the value ``v_k = nominal_k + q_j + e_p``:
  its nominal value, plus a joint variable if it is a joint, plus an error
  parameter if it has one. Each error parameter enters exactly one elementary.
* SI units: metres and radians. float64 unless the inputs say otherwise;
  dtype and device follow the inputs.
* Batch dimensions lead and broadcast: joint angles ``(..., n_joints)`` and
  error vectors ``(..., n_params)`` broadcast against each other, so ``B``
  robots x ``N`` poses is ``q`` of shape ``(B, N, n)`` with errors ``(B, 1, P)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import torch

from . import _kernels as kernels
from .errors import (JointLimitError, ShapeError, check_choice, check_finite, check_floating, check_last_dim,
                     check_names, check_same_dtype)

__all__ = [
    "KINDS",
    "Elementary",
    "Link",
    "Chain",
    "elementary",
    "tx",
    "ty",
    "tz",
    "rx",
    "ry",
    "rz",
    "forward_kinematics",
    "tcp_position",
    "link_frames",
]

KINDS = ("tx", "ty", "tz", "rx", "ry", "rz")
_AXIS = {"x": 0, "y": 1, "z": 2}


# ----------------------------------------------------------------------------------------------
# Elementary transforms as batched 4x4 matrices (public, for users and tests)
# ----------------------------------------------------------------------------------------------
def elementary(kind: str, value: torch.Tensor | float) -> torch.Tensor:
    """Batched elementary transform.

    Args:
        kind: one of ``"tx", "ty", "tz"`` (translation, m) or ``"rx", "ry", "rz"`` (rotation, rad).
        value: tensor of shape ``(...)``; a Python float gives a float64 scalar transform.

    Returns:
        Tensor of shape ``(..., 4, 4)``.
    """
    check_choice("kind", kind, KINDS)
    v = torch.as_tensor(value, dtype=torch.float64, device="cpu") if not isinstance(value, torch.Tensor) else value
    check_floating("value", v)
    axis = _AXIS[kind[1]]
    T = torch.zeros(v.shape + (4, 4), dtype=v.dtype, device=v.device)
    T[..., range(4), range(4)] = 1.0
    if kind[0] == "t":
        T[..., axis, 3] = v
        return T
    i, j = (axis + 1) % 3, (axis + 2) % 3
    c, s = torch.cos(v), torch.sin(v)
    T[..., i, i] = c
    T[..., j, j] = c
    T[..., i, j] = -s
    T[..., j, i] = s
    return T


def tx(d):
    """Translation along x by ``d`` (m), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("tx", d)


def ty(d):
    """Translation along y by ``d`` (m), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("ty", d)


def tz(d):
    """Translation along z by ``d`` (m), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("tz", d)


def rx(a):
    """Rotation about x by ``a`` (rad), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("rx", a)


def ry(a):
    """Rotation about y by ``a`` (rad), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("ry", a)


def rz(a):
    """Rotation about z by ``a`` (rad), shape ``(...)`` -> ``(..., 4, 4)``."""
    return elementary("rz", a)


# ----------------------------------------------------------------------------------------------
# Chain description
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Elementary:
    """One elementary transform of a chain.

    Attributes:
        kind: ``"tx" | "ty" | "tz" | "rx" | "ry" | "rz"``.
        nominal: nominal value, m or rad.
        joint: index of the joint variable added to the value, or None for a fixed transform.
        error: name of the error parameter added to the value, or None.
        direction: +1 or -1, the sign with which the joint variable enters (a URDF axis of
            ``(0, -1, 0)`` is ``ry`` with direction -1).
    """

    kind: str
    nominal: float = 0.0
    joint: int | None = None
    error: str | None = None
    direction: int = 1

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Elementary.kind must be one of {KINDS}, got {self.kind!r}")
        if not math.isfinite(self.nominal):
            raise ValueError(f"Elementary.nominal must be finite, got {self.nominal}")
        if self.joint is not None and self.joint < 0:
            raise ValueError(f"Elementary.joint must be a joint index >= 0, got {self.joint}")
        if self.direction not in (1, -1):
            raise ValueError(f"Elementary.direction must be +1 or -1, got {self.direction}")

    @property
    def axis(self) -> int:
        return _AXIS[self.kind[1]]

    @property
    def is_rotation(self) -> bool:
        return self.kind[0] == "r"


@dataclass(frozen=True)
class Link:
    """A named, ordered product of elementary transforms (e.g. one equation of the paper)."""

    name: str
    elementaries: tuple[Elementary, ...]

    def __post_init__(self):
        object.__setattr__(self, "elementaries", tuple(self.elementaries))  # a list works too (and hashes)


@dataclass(frozen=True)
class Chain:
    """A serial kinematic chain: links composed in order (see the module conventions).

    Attributes:
        links: the links, first (world/base side) to last (tool side).
        joint_limits: per joint ``(lower, upper)`` in rad, or None.
        name: a label for reports.
        meta: where the chain came from (e.g. the URDF and its joint names, for export).

    Derived:
        n_joints, error_names (in order of appearance), n_params.
    """

    links: tuple[Link, ...]
    joint_limits: tuple[tuple[float, float], ...] | None = None
    name: str = "chain"
    meta: dict = field(default_factory=dict, repr=False, compare=False)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        # lists work too: stored as tuples, so that a chain compares and hashes by value
        object.__setattr__(self, "links", tuple(self.links))
        if self.joint_limits is not None:
            object.__setattr__(self, "joint_limits", tuple(tuple(float(v) for v in l) for l in self.joint_limits))
        joints = [e.joint for e in self.elementaries if e.joint is not None]
        if sorted(joints) != list(range(len(joints))):
            raise ValueError(
                f"Chain {self.name!r}: joint indices must be 0..n-1, each used once, got {joints}"
            )
        names = [e.error for e in self.elementaries if e.error is not None]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"Chain {self.name!r}: error parameter(s) {dup} appear more than once")
        if self.joint_limits is not None:
            if len(self.joint_limits) != len(joints):
                raise ValueError(
                    f"Chain {self.name!r}: joint_limits has {len(self.joint_limits)} entries "
                    f"for {len(joints)} joints"
                )
            for j, (lo, hi) in enumerate(self.joint_limits):
                if not lo < hi:
                    raise ValueError(f"Chain {self.name!r}: joint {j + 1} limits need lower < upper, got ({lo}, {hi})")

    @cached_property
    def elementaries(self) -> tuple[Elementary, ...]:
        return tuple(e for link in self.links for e in link.elementaries)

    @cached_property
    def n_joints(self) -> int:
        return sum(e.joint is not None for e in self.elementaries)

    @cached_property
    def error_names(self) -> tuple[str, ...]:
        return tuple(e.error for e in self.elementaries if e.error is not None)

    @property
    def n_params(self) -> int:
        return len(self.error_names)

    @cached_property
    def param_is_rotation(self) -> tuple[bool, ...]:
        """Per error parameter (in :attr:`error_names` order): True for an angle (rad), False for a length (m)."""
        return tuple(e.is_rotation for e in self.elementaries if e.error is not None)

    def outside_limits(self, q: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
        """``(..., n_joints)`` bool: readings ``q`` (rad, m prismatic) more than ``tol`` past a joint limit the robot
        file states (``meta["limited"]``: a DH table without limits and a URDF's continuous joints state none);
        all False for a chain without limits."""
        if self.joint_limits is None:
            return torch.zeros(q.shape, dtype=torch.bool, device=q.device)
        lim = self.limits_tensor(q.dtype, q.device)
        limited = torch.tensor(self.meta.get("limited", (True,) * self.n_joints), dtype=torch.bool, device=q.device)
        return ((q < lim[:, 0] - tol) | (q > lim[:, 1] + tol)) & limited

    @cached_property
    def joint_is_rotation(self) -> tuple[bool, ...]:
        """Per joint (in joint order): True for a revolute joint (rad), False for a prismatic one (m)."""
        kinds = {e.joint: e.is_rotation for e in self.elementaries if e.joint is not None}
        return tuple(kinds[j] for j in range(self.n_joints))

    def param_index(self, names: Sequence[str]) -> list[int]:
        """Indices of ``names`` in :attr:`error_names`; unknown names raise with the valid list."""
        names = check_names("params", names, self.error_names)
        return [self.error_names.index(n) for n in names]

    def limits_tensor(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """Joint limits as a tensor of shape ``(n_joints, 2)``, rad."""
        if self.joint_limits is None:
            raise ValueError(f"Chain {self.name!r} has no joint limits")
        return torch.tensor(self.joint_limits, dtype=dtype, device="cpu" if device is None else device)

    def errors_from_dict(self, values: dict[str, float], dtype=torch.float64, device=None) -> torch.Tensor:
        """Error vector ``(n_params,)`` from a ``{name: value}`` mapping (SI); missing names are 0."""
        self.param_index(list(values))
        e = torch.zeros(self.n_params, dtype=dtype, device="cpu" if device is None else device)
        for k, v in values.items():
            e[self.error_names.index(k)] = float(v)
        return e

    def errors_to_dict(self, errors: torch.Tensor) -> dict[str, float]:
        """``{name: value}`` (SI) from an error vector of shape ``(n_params,)``."""
        check_last_dim("errors", errors, self.n_params, "one value per error parameter")
        return {n: float(v) for n, v in zip(self.error_names, errors.tolist())}

    # ---- compiled form: segments of (joint elementary, fixed elementaries) -------------------
    @cached_property
    def segments(self):
        """``[(None, base_fixed), (joint_elem_idx, fixed_idx...), ...]`` as index lists."""
        segs: list[tuple[int | None, list[int]]] = [(None, [])]
        for k, e in enumerate(self.elementaries):
            if e.joint is not None:
                segs.append((k, []))
            else:
                segs[-1][1].append(k)
        return segs

    def nominal_tensors(self, dtype, device):
        key = (dtype, device)
        if key not in self._cache:
            els = self.elementaries
            nominal = torch.tensor([e.nominal for e in els], dtype=dtype, device=device)
            err_of = torch.tensor(
                [self.error_names.index(e.error) if e.error is not None else -1 for e in els],
                dtype=torch.long,
                device=device,
            )
            self._cache[key] = (nominal, err_of)
        return self._cache[key]


# ----------------------------------------------------------------------------------------------
# Forward model
# ----------------------------------------------------------------------------------------------






















def check_inputs(chain: Chain, q, errors, enforce_limits: bool):
    check_floating("q", q)
    check_last_dim("q", q, chain.n_joints, "joint angles, rad")
    check_finite("q", q)
    if errors is not None:
        check_floating("errors", errors)
        check_last_dim("errors", errors, chain.n_params, f"error parameters {list(chain.error_names)}")
        check_finite("errors", errors)
        check_same_dtype(("q", "errors"), q, errors)
        try:
            kernels.broadcast_shapes(q.shape[:-1], errors.shape[:-1])
        except RuntimeError:
            raise ShapeError(
                f"batch shapes of q {tuple(q.shape)} and errors {tuple(errors.shape)} do not broadcast"
            ) from None
    if enforce_limits:
        lim = chain.limits_tensor(q.dtype, q.device)
        bad = (q < lim[:, 0]) | (q > lim[:, 1])
        if bool(bad.any()):
            where = bad.nonzero()[0].tolist()
            j = where[-1]
            raise JointLimitError(
                f"q has {int(bad.sum())} value(s) outside the joint limits; first at index "
                f"{tuple(where)}: joint {j + 1} = {math.degrees(float(q[tuple(where)])):.3f} deg, limits "
                f"[{math.degrees(chain.joint_limits[j][0]):.1f}, {math.degrees(chain.joint_limits[j][1]):.1f}] deg"
            )


def forward_kinematics(
    chain: Chain, q: torch.Tensor, errors: torch.Tensor | None = None, *, enforce_limits: bool = False
) -> torch.Tensor:
    """End frame of the chain (the tool frame).

    Args:
        chain: the chain description.
        q: joint variables, rad (m for prismatic joints), shape ``(..., n_joints)``.
        errors: error parameters, SI, shape ``(..., n_params)`` in ``chain.error_names`` order;
            None means zero errors (the nominal model).
        enforce_limits: raise :class:`JointLimitError` when ``q`` is outside the joint limits.

    Returns:
        Homogeneous frames, shape ``broadcast(q, errors batch) + (4, 4)``.
    """
    check_inputs(chain, q, errors, enforce_limits)
    R, p = kernels.compose(chain, q, errors)
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, p[..., None]], dim=-1), bottom], dim=-2)


def tcp_position(
    chain: Chain, q: torch.Tensor, errors: torch.Tensor | None = None, *, enforce_limits: bool = False
) -> torch.Tensor:
    """Tool-centre-point position, m, shape ``broadcast(q, errors batch) + (3,)``.

    Arguments as in :func:`forward_kinematics`.
    """
    check_inputs(chain, q, errors, enforce_limits)
    return kernels.tcp(chain, q, errors)








def link_frames(chain: Chain, q: torch.Tensor, errors: torch.Tensor | None = None) -> torch.Tensor:
    """Frame at the end of every link, shape ``batch + (n_links, 4, 4)`` (for plots and checks)."""
    check_inputs(chain, q, errors, False)
    Rs, ps, end = kernels.elementary_frames(chain, q, errors)
    ends, k = [], 0
    for link in chain.links:
        k += len(link.elementaries)
        R, p = (Rs[k], ps[k]) if k < len(Rs) else end
        ends.append(torch.cat([R, p[..., None]], dim=-1))
    M = torch.stack(ends, dim=-3)
    bottom = torch.zeros(M.shape[:-2] + (1, 4), dtype=M.dtype, device=M.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([M, bottom], dim=-2)


def random_configurations(chain: Chain, n: int, generator: torch.Generator | None = None,
                          dtype=torch.float64, device=None) -> torch.Tensor:
    """``n`` joint configurations uniform inside the chain's joint limits, rad (m), ``(n, n_joints)`` on
    ``device`` (default the generator's). They are drawn on the generator's device, so one seed gives the
    same configurations wherever they go."""
    where = generator.device if generator is not None else torch.device("cpu")
    lim = chain.limits_tensor(dtype, where)
    u = torch.rand(n, chain.n_joints, generator=generator, dtype=dtype, device=where)
    return (lim[:, 0] + (lim[:, 1] - lim[:, 0]) * u).to(where if device is None else device)


__all__.append("random_configurations")

