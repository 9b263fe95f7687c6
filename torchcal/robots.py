"""Robot models as chains: the PUMA-560 identification model of the seed paper (eqs. 20-26).

The paper (Motta & McMaster) writes the PUMA-560 as world->base, six links and a tool, every
link an ordered product of elementary transforms with named error parameters:

====  =====================================================================================
eq.   link
====  =====================================================================================
20    ``Tx(pxb+dpxb) Ty(pyb+dpyb) Tz(pzb+dpzb) Rx(ab+dab) Ry(bb+dbb) Rz(gb+dgb)``
21    ``Rz(q1+90deg) Tz(pz1) Tx(px1+dpx1) Rx(a1+da1)``
22    ``Rz(q2+dq2) Tx(px2+dpx2) Rx(a2+da2) Ry(b2+db2)``
23    ``Rz(q3+dq3) Tz(pz3+dpz3) Tx(px3+dpx3) Rx(a3+da3)``
24    ``Rz(q4+dq4) Tz(pz4+dpz4) Tx(px4+dpx4) Rx(a4+da4)``
25    ``Rz(q5+dq5) Tz(pz5+dpz5) Tx(px5+dpx5) Rx(a5+da5)`` (``eq25="z"``, default) or
      ``Rz(q5+dq5) Ty(pz5+dpz5) ...`` (``eq25="y"``, the equation as printed)
26    ``Rz(q6) Tx(px6+dpx6) Ty(py6+dpyt) Tz(pz6+dpzt) Rz(gt+dgt) Ry(bt+dbt) Rx(at+dat)``
====  =====================================================================================

Joint 1 has no offset error (it is resolved into the base yaw ``dgb``), and the shoulder
height ``pz1`` none (resolved into ``dpzb``), as the paper explains after eq. 19.

About eq. 25. The paper writes ``T_Y(p_z5)``, a translation *named* z but applied along y.
With the nominal ``pz5 = 0`` both readings give the same nominal arm and differ only in the
direction of the error ``dpz5``. With ``"z"`` it shifts the wrist along the joint-5 axis. With
``"y"`` it shifts it along the y axis of the frame after ``Rz(q5)``, which ``Rx(a5 = -90deg)``
turns into the joint-6 axis: the same direction as the tool offset error ``dpzt`` after
``Rz(q6)``, so with the literal reading ``dpz5`` and ``dpzt`` are exactly dependent for any
data (the identifiability analysis names the pair).

Parameter sets by data type (the paper's counts): ``"pose"`` 30, ``"position"`` 27 (no tool
orientation), ``"flange"`` 24 (no tool at all; target on the flange).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

from .errors import UnknownParameterError, check_choice
from .kinematics import Chain, Elementary, Link

__all__ = [
    "PUMA560_ERROR_NAMES",
    "DATA_TYPES",
    "puma560",
    "puma560_params",
    "puma560_nominal",
    "scenario_path",
    "load_scenario_json",
]

PUMA560_ERROR_NAMES = (
    "dpxb dpyb dpzb dab dbb dgb dpx1 da1 dq2 dpx2 da2 db2 dq3 dpz3 dpx3 da3 "
    "dq4 dpz4 dpx4 da4 dq5 dpz5 dpx5 da5 dpx6 dpyt dpzt dgt dbt dat"
).split()
DATA_TYPES = {"pose": 30, "position": 27, "flange": 24}

# nominal names of the paper (no unit); the scenario file keys them as "<name>_mm" or "<name>_deg"
_NOMINAL_NAMES = (
    "pxb pyb pzb ab bb gb q1_offset pz1 px1 a1 px2 a2 b2 pz3 px3 a3 pz4 px4 a4 "
    "pz5 px5 a5 px6 py6 pz6 gt bt at"
).split()


def scenario_path(name: str = "puma560_paper") -> Path:
    """Path of a scenario shipped in the package data (default: the paper's standard scenario)."""
    p = resources.files("torchcal") / "data" / f"{name}.json"
    if not p.is_file():
        shipped = sorted(f.name[:-5] for f in (resources.files("torchcal") / "data").iterdir() if f.name.endswith(".json"))
        raise FileNotFoundError(f"no shipped scenario {name!r}; shipped scenarios are {shipped}")
    return Path(str(p))


def load_scenario_json(path: str | Path | None = None) -> dict:
    """The scenario as a plain dict (default: the shipped standard scenario)."""
    with open(path if path is not None else scenario_path()) as f:
        return json.load(f)


def to_si(key: str, value: float) -> tuple[str, float]:
    if key.endswith("_mm"):
        return key[:-3], value * 1e-3
    if key.endswith("_deg"):
        return key[:-4], math.radians(value)
    raise ValueError(f"scenario key {key!r} has no unit suffix (_mm or _deg)")


def puma560_nominal(scenario: Mapping | None = None) -> dict[str, float]:
    """Nominal values (SI: m, rad) keyed by the paper's names, from a scenario dict."""
    sc = scenario if scenario is not None else load_scenario_json()
    table = dict(to_si(k, v) for k, v in sc["model"]["nominal"].items())
    missing = [n for n in _NOMINAL_NAMES if n not in table]
    if missing:
        raise ValueError(f"scenario nominal table lacks {missing}")
    return table


def puma560_params(data: str = "position") -> tuple[str, ...]:
    """Error parameter names identifiable from ``data``: ``"pose"`` (30), ``"position"`` (27),
    ``"flange"`` (24)."""
    check_choice("data", data, DATA_TYPES)
    return tuple(PUMA560_ERROR_NAMES[: DATA_TYPES[data]])


def puma560(
    *,
    eq25: str = "z",
    nominal: Mapping[str, float] | None = None,
    tool: Sequence[float] | str | None = None,
    base: Sequence[float] | None = None,
    scenario: Mapping | None = None,
) -> Chain:
    """The paper's PUMA-560 identification model (eqs. 20-26) as a :class:`Chain`.

    Args:
        eq25: ``"z"`` (default) or ``"y"``: the axis of the ``pz5`` translation in eq. 25
            (see the module docstring).
        nominal: overrides of nominal values, SI (m, rad), keyed by the paper's names
            (``"px2"``, ``"a1"``, ``"q1_offset"``, ...).
        tool: tool point ``(px6, py6, pz6)`` in m in the flange-side frame of eq. 26, or
            ``"flange"`` for a target on the flange centre (``px6 = py6 = 0``, ``pz6`` = the
            flange offset, 56.25 mm); default the scenario's tool point.
        base: world->base ``(pxb, pyb, pzb, ab, bb, gb)`` in m and rad; default the scenario's.
        scenario: a scenario dict (default the shipped standard scenario).

    Returns:
        A chain with 6 joints and the 30 error parameters of :data:`PUMA560_ERROR_NAMES`,
        joint limits from the scenario.
    """
    check_choice("eq25", eq25, ("z", "y"))
    sc = scenario if scenario is not None else load_scenario_json()
    n = puma560_nominal(sc)
    if nominal:
        unknown = [k for k in nominal if k not in n]
        if unknown:
            raise UnknownParameterError(f"nominal: unknown name(s) {unknown}; valid names are {_NOMINAL_NAMES}")
        n.update({k: float(v) for k, v in nominal.items()})
    if isinstance(tool, str):
        if tool != "flange":
            raise ValueError(f"tool must be a 3-sequence in m or 'flange', got {tool!r}")
        tool = (0.0, 0.0, 0.05625)
    if tool is not None:
        if len(tool) != 3:
            raise ValueError(f"tool must be (px6, py6, pz6) in m, got {tool!r}")
        n["px6"], n["py6"], n["pz6"] = map(float, tool)
    if base is not None:
        if len(base) != 6:
            raise ValueError(f"base must be (pxb, pyb, pzb, ab, bb, gb) in m and rad, got {base!r}")
        n["pxb"], n["pyb"], n["pzb"], n["ab"], n["bb"], n["gb"] = map(float, base)

    E = Elementary
    links = (
        Link("eq20 world->base", (
            E("tx", n["pxb"], error="dpxb"), E("ty", n["pyb"], error="dpyb"), E("tz", n["pzb"], error="dpzb"),
            E("rx", n["ab"], error="dab"), E("ry", n["bb"], error="dbb"), E("rz", n["gb"], error="dgb"),
        )),
        Link("eq21 A_b1", (
            E("rz", n["q1_offset"], joint=0), E("tz", n["pz1"]),
            E("tx", n["px1"], error="dpx1"), E("rx", n["a1"], error="da1"),
        )),
        Link("eq22 A_12", (
            E("rz", 0.0, joint=1, error="dq2"), E("tx", n["px2"], error="dpx2"),
            E("rx", n["a2"], error="da2"), E("ry", n["b2"], error="db2"),
        )),
        Link("eq23 A_23", (
            E("rz", 0.0, joint=2, error="dq3"), E("tz", n["pz3"], error="dpz3"),
            E("tx", n["px3"], error="dpx3"), E("rx", n["a3"], error="da3"),
        )),
        Link("eq24 A_34", (
            E("rz", 0.0, joint=3, error="dq4"), E("tz", n["pz4"], error="dpz4"),
            E("tx", n["px4"], error="dpx4"), E("rx", n["a4"], error="da4"),
        )),
        Link(f"eq25 A_45 (T{eq25.upper()} reading)", (
            E("rz", 0.0, joint=4, error="dq5"), E("t" + eq25, n["pz5"], error="dpz5"),
            E("tx", n["px5"], error="dpx5"), E("rx", n["a5"], error="da5"),
        )),
        Link("eq26 A_56 + tool", (
            E("rz", 0.0, joint=5), E("tx", n["px6"], error="dpx6"), E("ty", n["py6"], error="dpyt"),
            E("tz", n["pz6"], error="dpzt"), E("rz", n["gt"], error="dgt"), E("ry", n["bt"], error="dbt"),
            E("rx", n["at"], error="dat"),
        )),
    )
    limits = tuple((math.radians(lo), math.radians(hi)) for lo, hi in sc["model"]["joint_limits_deg"])
    return Chain(links=links, joint_limits=limits, name=f"puma560_paper_eq25{eq25}")


def true_errors_si(scenario: Mapping | None = None) -> dict[str, float]:
    """The scenario's "true robot" geometric errors in SI (m, rad), keyed by parameter name."""
    sc = scenario if scenario is not None else load_scenario_json()
    return dict(to_si(k, v) for k, v in sc["true_robot"]["errors"].items())


__all__.append("true_errors_si")
