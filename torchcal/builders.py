"""Calibration models of any serial robot: DH and modified-DH tables, URDF, and the reduction of a
complete error model to the parameters that can be identified from a given kind of data.

Error models
------------
* ``dh_chain`` (standard or modified DH): per link the four DH errors ``dtheta_i dd_i da_i
  dalpha_i``; where two consecutive joint axes are parallel (or within ``parallel_tol`` of it)
  DH is discontinuous, so the link gets Hayati's ``beta_i`` (a rotation about y) and, for a revolute
  joint, loses ``dd_i`` (standard DH; the paper's eq. 22 does the same for the PUMA's joint 2; a
  prismatic joint keeps ``dd_i``, its offset). A base frame
  with 6 errors and a tool point with 3 (+3 orientation) errors close the chain.
* ``urdf_chain``: the *complete* model -- every movable joint's origin carries all six errors,
  translations ``<joint>.x .y .z`` and small rotations ``<joint>.rx .ry .rz`` about the origin's
  own axes after its nominal ``rpy`` (rpy errors themselves lock at pitch = +-90 deg, which UR
  URDFs use), and every joint an offset ``<joint>.q``; the tool (marker) point carries
  ``tool.x .y .z`` (and ``tool.yaw .pitch .roll``).

Both are deliberately redundant; :func:`torchcal.identifiability.identifiable_parameters`
reduces them. ``tool=None`` builds the chain without a tool link, for a
:class:`~torchcal.measurement_setup.MeasurementSetup` that holds the tool (a marker body, a 6D
probe).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from .errors import ShapeError, check_choice
from .kinematics import Chain, Elementary, Link
from .robots import puma560
from .urdf import chain_to_urdf, matrix_to_xyz_rpy
from . import _kernels as kernels

__all__ = ["dh_chain", "urdf_chain", "export_urdf", "CalibratedURDF", "load_robot", "URDFError"]


class URDFError(ValueError):
    """A URDF that cannot be used as a serial calibration chain."""


def _tool_elementaries(tool, pose: bool, named="tool"):
    x, y, z = tool
    els = [Elementary("tx", x, error=f"{named}.x"), Elementary("ty", y, error=f"{named}.y"),
           Elementary("tz", z, error=f"{named}.z")]
    if pose:
        els += [Elementary("rz", 0.0, error=f"{named}.yaw"), Elementary("ry", 0.0, error=f"{named}.pitch"),
                Elementary("rx", 0.0, error=f"{named}.roll")]
    return els


def _base_elementaries(base, named="base"):
    x, y, z, roll, pitch, yaw = base
    return [Elementary("tx", x, error=f"{named}.x"), Elementary("ty", y, error=f"{named}.y"),
            Elementary("tz", z, error=f"{named}.z"), Elementary("rz", yaw, error=f"{named}.yaw"),
            Elementary("ry", pitch, error=f"{named}.pitch"), Elementary("rx", roll, error=f"{named}.roll")]


def dh_chain(rows: Sequence[Sequence[float]], *, convention: str = "standard", joint_types: str | None = None,
             base: Sequence[float] = (0, 0, 0, 0, 0, 0), tool: Sequence[float] = (0, 0, 0), tool_orientation: bool = False,
             limits: Sequence[Sequence[float]] | None = None, parallel_tol: float = math.radians(1.0),
             name: str = "dh") -> Chain:
    """A calibration chain from a DH table (SI: m, rad).

    Args:
        rows: per joint ``(theta_offset, d, a, alpha)``; standard DH uses
            ``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` for link i, modified (Craig) DH
            ``Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)`` with row i holding
            ``(theta_offset_i, d_i, a_{i-1}, alpha_{i-1})``.
        convention: ``"standard"`` or ``"modified"``.
        joint_types: a string of ``R``/``P`` per joint (default all revolute); a prismatic joint's
            variable adds to ``d``.
        base: ``(x, y, z, roll, pitch, yaw)`` of the base frame in the world, m and rad.
        tool: tool point in the last frame, m. tool_orientation: add tool orientation errors.
        limits: per joint ``(lower, upper)``, rad or m (default +-pi for revolute, +-1 m prismatic).
        parallel_tol: consecutive axes closer than this to parallel get Hayati's beta.
    """
    check_choice("convention", convention, ("standard", "modified"))
    n = len(rows)
    types = joint_types or "R" * n
    if len(types) != n or set(types) - {"R", "P"}:
        raise ValueError(f"joint_types must be {n} characters of R/P, got {types!r}")
    E = Elementary
    links = [Link("base", tuple(_base_elementaries(base)))]
    for i, row in enumerate(rows):
        if len(row) != 4:
            raise ShapeError(f"DH row {i + 1} must be (theta_offset, d, a, alpha), got {row}")
        th, d, a, al = map(float, row)
        j = i + 1
        revolute = types[i] == "R"
        joint = E("rz", th, joint=i, error=f"dtheta{j}") if revolute else E("rz", th, error=f"dtheta{j}")
        slide = E("tz", d, error=f"dd{j}") if revolute else E("tz", d, joint=i, error=f"dd{j}")
        if convention == "standard":
            parallel = abs(math.sin(al)) < math.sin(parallel_tol) and i < n - 1
            if parallel and revolute:  # Hayati: beta about y replaces the ill-defined d error
                els = (joint, E("tz", d), E("tx", a, error=f"da{j}"), E("rx", al, error=f"dalpha{j}"),
                       E("ry", 0.0, error=f"dbeta{j}"))
            elif parallel:  # a prismatic joint's d error is its offset: it stays, and beta adds the tilt
                els = (joint, slide, E("tx", a, error=f"da{j}"), E("rx", al, error=f"dalpha{j}"),
                       E("ry", 0.0, error=f"dbeta{j}"))
            else:
                els = (joint, slide, E("tx", a, error=f"da{j}"), E("rx", al, error=f"dalpha{j}"))
        else:
            els = (E("rx", al, error=f"dalpha{j - 1}"), E("tx", a, error=f"da{j - 1}"), joint, slide)
        links.append(Link(f"link{j}", els))
    if tool is not None:
        links.append(Link("tool", tuple(_tool_elementaries(tool, tool_orientation))))
    lim = tuple(tuple(map(float, l)) for l in limits) if limits is not None else \
        tuple((-math.pi, math.pi) if t == "R" else (-1.0, 1.0) for t in types)
    limited = (limits is not None,) * n  # the defaults are no robot's limits: readings are not checked against them
    return Chain(tuple(links), lim, name=name, meta={"kind": "dh", "convention": convention, "limited": limited})


# ----------------------------------------------------------------------------------------------
# URDF
# ----------------------------------------------------------------------------------------------
def _floats(text, n, what):
    vals = [float(v) for v in (text or " ".join(["0"] * n)).split()]
    if len(vals) != n:
        raise URDFError(f"{what}: expected {n} numbers, got {text!r}")
    return vals


def _urdf_path(root: ET.Element, tip: str, base: str | None):
    links = {l.get("name") for l in root.findall("link")}
    if tip not in links:
        raise URDFError(f"tip link {tip!r} is not in the URDF; its links are {sorted(links)}")
    parent_joint = {}
    for j in root.findall("joint"):
        child = j.find("child").get("link")
        if child in parent_joint:
            raise URDFError(f"link {child!r} has two parent joints: the URDF is not a tree (a loop?)")
        parent_joint[child] = j
    path, link, seen = [], tip, set()
    while link in parent_joint and link != base:
        if link in seen:
            raise URDFError(f"the joints from {tip!r} loop back through {link!r}")
        seen.add(link)
        j = parent_joint[link]
        path.append(j)
        link = j.find("parent").get("link")
    if base is not None and link != base:
        raise URDFError(f"base link {base!r} is not above tip {tip!r}; the chain from {tip!r} ends at {link!r}")
    return link, path[::-1]


def urdf_chain(urdf: str | Path, tip: str, *, base: str | None = None, tool: Sequence[float] = (0.0, 0.0, 0.0),
               tool_orientation: bool = False, name: str | None = None) -> Chain:
    """The complete calibration model of the serial chain from ``base`` to ``tip`` in a URDF.

    The structure is read with pytorch-kinematics (which also validates the file) and every
    number again from the XML in float64 (pytorch-kinematics keeps float32).

    Args:
        urdf: URDF text or a path to it.
        tip: the last link (the tool point is given in its frame). base: the first link
            (default the root of the tree).
        tool: tool / marker point in the tip frame, m. tool_orientation: add its orientation errors.
    """
    text = Path(urdf).read_text() if not str(urdf).lstrip().startswith("<") else str(urdf)
    try:
        root = ET.fromstring(text.encode())
    except ET.ParseError as exc:
        raise URDFError(f"not valid XML: {exc}") from None
    root_link, path = _urdf_path(root, tip, base)
    for j in path:
        if j.get("type") in ("floating", "planar"):
            raise URDFError(f"joint {j.get('name')!r} is {j.get('type')}: only revolute, continuous, prismatic and "
                            "fixed joints can be part of a serial calibration chain")
    try:
        import pytorch_kinematics as pk

        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            pk.build_serial_chain_from_urdf(text.encode(), tip, root_link_name=root_link)
    except ImportError:  # pragma: no cover - pytorch-kinematics is a dependency
        pass
    except Exception as exc:
        raise URDFError(f"pytorch-kinematics cannot read the chain {root_link!r} -> {tip!r}: {exc}") from None
    E = Elementary
    links, limits, joint_names, limited = [], [], [], []
    for j in path:
        jname, jtype = j.get("name"), j.get("type")
        o = j.find("origin")
        xyz = _floats(o.get("xyz") if o is not None else None, 3, f"joint {jname!r} origin xyz")
        rpy = _floats(o.get("rpy") if o is not None else None, 3, f"joint {jname!r} origin rpy")
        movable = jtype in ("revolute", "continuous", "prismatic")
        # nominal origin Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll), then small rotation errors about the
        # origin's own axes: no gimbal lock at pitch = +-90 deg (as in UR URDFs), unlike rpy errors
        els = [E("tx", xyz[0], error=f"{jname}.x"), E("ty", xyz[1], error=f"{jname}.y"),
               E("tz", xyz[2], error=f"{jname}.z"), E("rz", rpy[2]), E("ry", rpy[1]), E("rx", rpy[0]),
               E("rx", 0.0, error=f"{jname}.rx"), E("ry", 0.0, error=f"{jname}.ry"), E("rz", 0.0, error=f"{jname}.rz")]
        if not movable:
            els = [E(e.kind, e.nominal) for e in els]  # a fixed joint is rigid: its errors go to neighbours
        else:
            ax = j.find("axis")
            axis = _floats(ax.get("xyz") if ax is not None else "1 0 0", 3, f"joint {jname!r} axis")
            norm = math.sqrt(sum(a * a for a in axis))
            axis = [a / norm for a in axis]
            kind = "r" if jtype != "prismatic" else "t"
            k = len(joint_names)
            principal = [i for i, a in enumerate(axis) if abs(a) > 1 - 1e-12]
            if principal:
                i = principal[0]
                els.append(E(kind + "xyz"[i], 0.0, joint=k, error=f"{jname}.q", direction=1 if axis[i] > 0 else -1))
            else:  # a general axis: turn z onto it, move along/about z, turn back
                yaw, pitch = math.atan2(axis[1], axis[0]), math.acos(max(-1.0, min(1.0, axis[2])))
                els += [E("rz", yaw), E("ry", pitch), E(kind + "z", 0.0, joint=k, error=f"{jname}.q"),
                        E("ry", -pitch), E("rz", -yaw)]
            lim = j.find("limit")
            if jtype == "continuous" or lim is None:
                limits.append((-math.pi, math.pi) if kind == "r" else (-1.0, 1.0))
                limited.append(False)
            else:
                limits.append((float(lim.get("lower", -math.pi)), float(lim.get("upper", math.pi))))
                limited.append(lim.get("lower") is not None and lim.get("upper") is not None)
            joint_names.append(jname)
        links.append(Link(jname, tuple(els)))
    if not joint_names:
        raise URDFError(f"no movable joint between {root_link!r} and {tip!r}")
    if tool is not None:
        links.append(Link("tool", tuple(_tool_elementaries(tool, tool_orientation))))
    return Chain(tuple(links), tuple(limits), name=name or f"urdf:{tip}",
                 meta={"kind": "urdf", "urdf": text, "tip": tip, "base": root_link, "joints": joint_names,
                       "limited": tuple(limited),
                       "path": [j.get("name") for j in path], "fixed": [j.get("name") for j in path
                                                                        if j.get("type") == "fixed"],
                       "tool": None if tool is None else tuple(tool)})


# ----------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------
def _origin_of(chain: Chain, link: Link, errors: torch.Tensor):
    """The corrected URDF origin of a link built by :func:`urdf_chain`: every elementary of the link
    at joint value zero, errors folded in (a joint offset becomes a turn about the joint axis)."""
    R, p = kernels.identity(torch.Size(), torch.float64, errors.device)
    for el in link.elementaries:
        v = torch.tensor(el.nominal, dtype=torch.float64, device=errors.device)
        if el.error is not None:
            v = v + errors[chain.error_names.index(el.error)]
        R, p = kernels.apply(R, p, el, v)
    return R, p


def _as4(R, p):
    T = torch.eye(4, dtype=torch.float64, device=R.device)
    T[:3, :3], T[:3, 3] = R, p
    return T


@dataclass(frozen=True)
class CalibratedURDF:
    """A calibrated URDF and where to read the calibrated model in it (:func:`export_urdf`).

    Attributes:
        text: the URDF: the source file (its comments kept) with every joint origin of the chain
            corrected, and the fixed links below.
        tool_links: one link per measured point whose frame origin *is* the calibrated measured point
            (``<tip>_tool`` for a point or a 6D probe -- its frame is the probe frame --,
            ``<tip>_marker1 ...`` for a marker body), each on a fixed joint below the tip; the tip itself
            when the chain's own end point is what is measured.
        instrument_link: a fixed link below ``base_link`` whose frame is the calibrated instrument frame
            (a point ``p`` of the base is measured at ``inv(T_base_instrument) p``), or None when the
            instrument reports in the base frame.
        base_link: the chain's first link.
        not_exported: the error terms a URDF cannot hold (joint-space, learned), by class name; the
            URDF's predictions leave them out.
    """

    text: str
    tool_links: tuple[str, ...]
    instrument_link: str | None
    base_link: str
    not_exported: tuple[str, ...] = ()


def _unique(name: str, taken: set) -> str:
    out, k = name, 1
    while out in taken:
        k += 1
        out = f"{name}{k}"
    taken.add(out)
    return out


def _add_fixed(root: ET.Element, taken_links: set, taken_joints: set, parent: str, name: str,
               T: torch.Tensor) -> str:
    """A link ``name`` (made unique) on a fixed joint below ``parent`` at the frame ``T (4, 4)``."""
    link = _unique(name, taken_links)
    ET.SubElement(root, "link", {"name": link})
    j = ET.SubElement(root, "joint", {"name": _unique(f"{link}_joint", taken_joints), "type": "fixed"})
    ET.SubElement(j, "parent", {"link": parent})
    ET.SubElement(j, "child", {"link": link})
    _set_origin(j, T)
    return link


def _set_origin(joint: ET.Element, T: torch.Tensor) -> None:
    """The joint's ``<origin>`` (created if missing) at the frame ``T (4, 4)``, 17 significant digits."""
    xyz, rpy = matrix_to_xyz_rpy(T[:3, :3], T[:3, 3])
    o = joint.find("origin")
    if o is None:
        o = ET.SubElement(joint, "origin")
    o.set("xyz", " ".join(f"{v:.17g}" for v in xyz))
    o.set("rpy", " ".join(f"{v:.17g}" for v in rpy))


def _correct_origins(root: ET.Element, chain: Chain, wrapped: Chain, e: torch.Tensor) -> set:
    """Write the corrected origin of every joint of ``chain`` (a :func:`urdf_chain`) into ``root``; returns
    the names of the links (URDF joints) written."""
    joints = {j.get("name"): j for j in root.findall("joint")}
    robot = {link.name for link in chain.links if link.name in joints}
    for link in wrapped.links:
        if link.name in robot:
            _set_origin(joints[link.name], _as4(*_origin_of(wrapped, link, e)))
    return robot


def export_urdf(model, errors: torch.Tensor) -> CalibratedURDF:
    """The calibrated URDF of ``model`` at ``errors`` (SI), holding everything geometric the model holds.

    ``model`` is a :class:`~torchcal.model.CalibrationModel` (``errors`` its parameter vector) or a chain
    (its own ``tool`` link, if any, is the measured point). A chain built by :func:`urdf_chain` keeps its
    URDF (comments included) and every joint origin gets its identified errors; any other chain (a DH
    table, the PUMA) is written as a URDF of its own (``base`` -> joints -> ``flange``,
    :func:`torchcal.urdf.chain_to_urdf`) with its errors in the origins; a joint offset error is
    folded into the origin as a rotation (translation) about (along) the joint axis. The measured
    point(s) -- or the probe frame -- and the instrument frame become fixed links
    (:class:`CalibratedURDF`), so the URDF read by any URDF reader predicts exactly what the model
    predicts, without a tool point to remember. Joint-space and learned error terms cannot be written
    in a URDF: they are named in ``not_exported``.
    """
    e_in = errors.detach().to(torch.float64).reshape(-1)
    if hasattr(model, "wrapped"):  # a CalibrationModel
        chain, wrapped, kind = model.chain, model.wrapped, model.kind
        e_all = model.chain_errors(e_in)
        e = e_all[0] if e_all.ndim > 1 else e_all
        markers = None
        if kind == "markers":
            markers = model.marker_points(e_in)  # (K, 3): the calibrated marker points in the tip frame
        terms = tuple(t.label for t in model.terms if not t.exportable)
    else:
        chain = wrapped = model
        e, markers, terms, kind = e_in, None, (), "point"
    if chain.meta.get("kind") != "urdf":  # a DH table or the PUMA: its calibrated geometry as a URDF of its own
        ec = e[[wrapped.error_names.index(n) for n in chain.error_names]]
        root = ET.fromstring(chain_to_urdf(chain, ec, base_link="base", tip_link="flange").encode())
        names = chain.meta.get("joints") or ()
        for k, j in enumerate(root.findall("joint")):
            if j.get("type") != "fixed" and k < len(names):
                j.set("name", names[k])
        tip, base = "flange", "base"
        held = {link.name for link in chain.links}  # the whole chain, its own tool link included
    else:
        root = ET.fromstring(chain.meta["urdf"].encode(), parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
        tip, base = chain.meta["tip"], chain.meta["base"]
        held = _correct_origins(root, chain, wrapped, e)
    taken_links = {l.get("name") for l in root.findall("link")}
    taken_joints = {j.get("name") for j in root.findall("joint")}
    # the instrument and tool frames the written robot does not hold yet: the setup's (or a URDF chain's tool)
    extra = {link.name: _as4(*_origin_of(wrapped, link, e)) for link in wrapped.links
             if link.name in ("instrument", "tool") and link.name not in held}
    if markers is not None:
        tool_links = []
        for k, p in enumerate(markers):
            T = torch.eye(4, dtype=torch.float64, device="cpu")
            T[:3, 3] = p
            tool_links.append(_add_fixed(root, taken_links, taken_joints, tip, f"{tip}_marker{k + 1}", T))
        tool_links = tuple(tool_links)
    elif "tool" in extra:
        tool_links = (_add_fixed(root, taken_links, taken_joints, tip, f"{tip}_tool", extra["tool"]),)
    else:
        tool_links = (tip,)
    instrument = None
    if "instrument" in extra:
        instrument = _add_fixed(root, taken_links, taken_joints, base, "instrument",
                                torch.linalg.inv(extra["instrument"]))
    return CalibratedURDF(text=ET.tostring(root, encoding="unicode"), tool_links=tool_links,
                          instrument_link=instrument, base_link=base, not_exported=terms)


def load_robot(spec: str, *, tip: str | None = None, tool: Sequence[float] | None = None, with_tool: bool = True):
    """A chain from a CLI-style spec: ``puma560``, ``dh:FILE.json`` or ``urdf:FILE.urdf`` (with ``tip``).

    A DH JSON holds ``{"convention": "standard", "rows": [[theta_offset, d, a, alpha], ...]}`` in
    m and rad, optionally ``joint_types``, ``joint_names``, ``base``, ``tool``, ``limits``.
    ``with_tool=False`` builds DH and URDF chains without a tool link (the measurement setup then
    holds the tool).
    """
    if spec == "puma560":
        return puma560(tool=tool)
    kind, _, path = spec.partition(":")
    if kind == "dh":
        cfg = json.loads(Path(path).read_text())
        ch = dh_chain(cfg["rows"], convention=cfg.get("convention", "standard"), joint_types=cfg.get("joint_types"),
                      base=cfg.get("base", (0, 0, 0, 0, 0, 0)),
                      tool=None if not with_tool else (tool if tool is not None else cfg.get("tool", (0, 0, 0))),
                      limits=cfg.get("limits"), name=Path(path).stem)
        if cfg.get("joint_names"):
            ch.meta["joints"] = list(cfg["joint_names"])
        return ch
    if kind == "urdf":
        if not tip:
            raise ValueError("a URDF robot needs --tip LINK (the link the tool point is given in)")
        return urdf_chain(path, tip, tool=None if not with_tool else (tool if tool is not None else (0.0, 0.0, 0.0)))
    raise ValueError(f"robot must be 'puma560', 'dh:FILE.json' or 'urdf:FILE.urdf', got {spec!r}")
