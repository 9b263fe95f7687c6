"""The robot zoo of tests/test_zoo.py: public serial robots simulated against an independent truth.

Each case is one serial chain of a public URDF (example-robot-data) or DH table, a marker point
given in its tip frame (what the user passes as ``--marker-mm``) and a seed. For a case:

1. **truth, independent of torchcal**: a perturbed copy of the URDF is written (every joint origin on
   the chain from the base to the tip moved by N(0, 0.5 mm) per axis and N(0, 0.05 deg) per rpy
   angle), the joint zeros are off by N(0, 0.05 deg) (prismatic N(0, 0.5 mm)): ``q_reported =
   q_true - offset``, and the marker sits N(0, 0.5 mm) per axis away from the given point. The
   truth is computed by :class:`PlainFK`, a float64 forward kinematics of the URDF's XML written
   here (nothing of torchcal), cross-checked against pytorch-kinematics on the nominal URDF. A DH
   robot's truth is its table with a random small rigid transform after every link.
2. **simulate**: 64 training and 200 held-out poses uniform inside the joint limits, an instrument
   2-3 m away turned by 30-120 deg, Gaussian noise of 0.01 mm per axis on the training points.
3. **calibrate** through the API (``calibrate(chain, data, "geometric", setup=...)``) and the CLI
   (``torchcal calibrate ... --urdf-out --predict``).
4. **held-out error** of the calibrated model against the noise-free truth at the held-out
   readings, and the **noise floor**: the same procedure with the true (perturbed) URDF as the
   nominal model, the true readings and the true marker, on the same noisy training points.
5. **URDF round trip**: the calibrated URDF read back by :class:`PlainFK` (and pytorch-kinematics)
   reproduces the calibrated model's predictions.

``python -m tests.zoo_support [--cli] [--poses N] [NAMES...]`` prints the table (one row per robot).
"""

from __future__ import annotations

import contextlib
import glob
import io
import json
import math
import os
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import torch

DT = torch.float64
MM = 1e-3
DEG = math.pi / 180.0

# the simulated errors
ORIGIN_XYZ_STD = 0.5 * MM
ORIGIN_RPY_STD = 0.05 * DEG
OFFSET_STD = 0.05 * DEG
OFFSET_STD_PRISMATIC = 0.5 * MM
TOOL_STD = 0.5 * MM
NOISE_STD = 0.01 * MM
N_TRAIN = 64
N_HELD_OUT = 200
TARGET = 1.3  # held-out mean error <= TARGET x the noise floor


# ----------------------------------------------------------------------------------------------
# where example-robot-data lives
# ----------------------------------------------------------------------------------------------
_ERD = None


def erd_robots() -> Path | None:
    """example-robot-data's ``robots`` folder under ``sys.prefix`` (cmeel or a plain install), or None."""
    global _ERD
    if _ERD is None:
        pats = [os.path.join(sys.prefix, "lib", "python*", "site-packages", "cmeel.prefix", "share",
                             "example-robot-data", "robots"),
                os.path.join(sys.prefix, "share", "example-robot-data", "robots")]
        hits = [h for p in pats for h in glob.glob(p)]
        if not hits:  # the slow way, as tests/test_builders.py does
            hits = [os.path.dirname(os.path.dirname(os.path.dirname(p))) for p in
                    glob.glob(os.path.join(sys.prefix, "**", "ur5_robot.urdf"), recursive=True)
                    if "example-robot-data" in p]
        _ERD = Path(hits[0]) if hits else False
    return _ERD or None


# ----------------------------------------------------------------------------------------------
# the independent forward kinematics: plain float64 over the URDF's XML
# ----------------------------------------------------------------------------------------------
def _nums(text, n):
    vals = [float(v) for v in (text or " ".join(["0"] * n)).split()]
    assert len(vals) == n, text
    return vals


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=DT)


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=DT)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=DT)


def origin_matrix(xyz, rpy) -> torch.Tensor:
    """The URDF origin ``Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)``, ``(4, 4)``."""
    T = torch.eye(4, dtype=DT)
    T[:3, :3] = rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])
    T[:3, 3] = torch.tensor(xyz, dtype=DT)
    return T


def axis_rotation(axis: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rodrigues: rotations by ``q (N,)`` about the unit ``axis (3,)``, ``(N, 3, 3)``."""
    k = axis
    K = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=DT)
    s, c = q.sin()[:, None, None], q.cos()[:, None, None]
    return torch.eye(3, dtype=DT) + s * K + (1 - c) * (K @ K)


@dataclass
class Joint:
    name: str
    type: str
    xyz: list
    rpy: list
    axis: list
    lower: float
    upper: float
    parent: str
    child: str

    @property
    def movable(self):
        return self.type in ("revolute", "continuous", "prismatic")


def urdf_path(root: ET.Element, tip: str, base: str | None = None) -> tuple[str, list[Joint]]:
    """``(root link, joints from it to tip)`` of a URDF tree, parsed in float64."""
    by_child = {}
    for j in root.findall("joint"):
        o, a, lim = j.find("origin"), j.find("axis"), j.find("limit")
        jtype = j.get("type")
        axis = _nums(a.get("xyz") if a is not None else "1 0 0", 3)
        nrm = math.sqrt(sum(v * v for v in axis)) or 1.0
        if jtype == "continuous" or lim is None:
            lo, hi = (-math.pi, math.pi) if jtype != "prismatic" else (-1.0, 1.0)
        else:
            lo, hi = float(lim.get("lower", -math.pi)), float(lim.get("upper", math.pi))
        by_child[j.find("child").get("link")] = Joint(
            j.get("name"), jtype, _nums(o.get("xyz") if o is not None else None, 3),
            _nums(o.get("rpy") if o is not None else None, 3), [v / nrm for v in axis], lo, hi,
            j.find("parent").get("link"), j.find("child").get("link"))
    assert tip in {l.get("name") for l in root.findall("link")}, f"no link {tip!r}"
    path, link = [], tip
    while link in by_child and link != base:
        path.append(by_child[link])
        link = by_child[link].parent
    assert base is None or link == base, (tip, base, link)
    return link, path[::-1]


class PlainFK:
    """Forward kinematics of the chain root -> ``tip`` of a URDF text, float64, nothing of torchcal.

    ``T(q)``: ``(N, 4, 4)`` tip frames in the root link, ``q (N, n_movable)`` in path order (or a dict
    joint name -> ``(N,)``); each joint is ``origin(xyz, rpy) @ motion(axis, q)``.
    """

    def __init__(self, text: str, tip: str, base: str | None = None):
        self.root_link, self.joints = urdf_path(ET.fromstring(text.encode()), tip, base)
        self.movable = [j.name for j in self.joints if j.movable]
        self.prismatic = [j.name for j in self.joints if j.type == "prismatic"]
        self.limits = torch.tensor([[j.lower, j.upper] for j in self.joints if j.movable], dtype=DT).reshape(-1, 2)
        self._origins = [origin_matrix(j.xyz, j.rpy) for j in self.joints]

    def T(self, q) -> torch.Tensor:
        if isinstance(q, dict):
            N = len(next(iter(q.values()))) if q else 1
            cols = q
        else:
            N = q.shape[0]
            cols = {n: q[:, i] for i, n in enumerate(self.movable)}
        T = torch.eye(4, dtype=DT).expand(N, 4, 4).clone()
        for j, O in zip(self.joints, self._origins):
            T = T @ O
            if j.movable:
                v = cols[j.name].to(DT)
                M = torch.eye(4, dtype=DT).expand(N, 4, 4).clone()
                a = torch.tensor(j.axis, dtype=DT)
                if j.type == "prismatic":
                    M[:, :3, 3] = v[:, None] * a
                else:
                    M[:, :3, :3] = axis_rotation(a, v)
                T = T @ M
        return T


def point(T: torch.Tensor, p) -> torch.Tensor:
    """``T @ [p; 1]`` for frames ``(N, 4, 4)`` (or ``(1, 4, 4)``) and points ``(3,)`` or ``(N, 3)``: ``(N, 3)``."""
    p = torch.as_tensor(p, dtype=DT)
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]


def _quiet_pk(build, *args, **kw):
    import pytorch_kinematics as pk

    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        return getattr(pk, build)(*args, **kw).to(dtype=DT)


def pk_serial(text: str, tip: str, base: str | None = None):
    """pytorch-kinematics' serial chain ``base -> tip`` in float64 (its numbers parsed in float32)."""
    return _quiet_pk("build_serial_chain_from_urdf", text.encode(), tip, root_link_name=base or "")


def pk_fk(text: str, tip: str, base: str | None, q: torch.Tensor) -> torch.Tensor:
    """pytorch-kinematics' tip frames ``(N, 4, 4)``, ``q`` in its joint order (:func:`pk_serial`)."""
    return pk_serial(text, tip, base).forward_kinematics(q).get_matrix()


def pk_link_frames(text: str, q: dict, links) -> dict:
    """pytorch-kinematics' frames ``(N, 4, 4)`` of ``links`` in the URDF's root link, the whole tree,
    joints by name (the others at zero)."""
    ch = _quiet_pk("build_chain_from_urdf", text.encode())
    N = len(next(iter(q.values())))
    names = ch.get_joint_parameter_names()
    th = torch.zeros(N, len(names), dtype=DT)
    for k, n in enumerate(names):
        if n in q:
            th[:, k] = q[n]
    out = ch.forward_kinematics(th)
    return {l: out[l].get_matrix() for l in links}


# ----------------------------------------------------------------------------------------------
# DH tables: the nominal table as torchcal reads it, the truth with a small rigid error per link
# ----------------------------------------------------------------------------------------------
def dh_link(theta, d, a, alpha) -> torch.Tensor:
    """Standard DH ``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` for ``theta, d (N,)``, ``(N, 4, 4)``."""
    N = theta.shape[0]
    ct, st, ca, sa = theta.cos(), theta.sin(), math.cos(alpha), math.sin(alpha)
    T = torch.zeros(N, 4, 4, dtype=DT)
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2], T[:, 0, 3] = ct, -st * ca, st * sa, a * ct
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2], T[:, 1, 3] = st, ct * ca, -ct * sa, a * st
    T[:, 2, 1], T[:, 2, 2], T[:, 2, 3] = sa, ca, d
    T[:, 3, 3] = 1.0
    return T


class PlainDH:
    """Forward kinematics of a standard DH table, float64, each link followed by an optional
    small rigid transform ``after[i] (4, 4)`` (the truth's error)."""

    def __init__(self, cfg: dict, after=None):
        self.rows = [tuple(map(float, r)) for r in cfg["rows"]]
        self.types = cfg.get("joint_types") or "R" * len(self.rows)
        self.movable = list(cfg.get("joint_names") or [f"q{i + 1}" for i in range(len(self.rows))])
        self.prismatic = [n for n, t in zip(self.movable, self.types) if t == "P"]
        lim = cfg.get("limits") or [(-math.pi, math.pi) if t == "R" else (-1.0, 1.0) for t in self.types]
        self.limits = torch.tensor(lim, dtype=DT)
        self.after = after

    def T(self, q: torch.Tensor) -> torch.Tensor:
        N = q.shape[0]
        T = torch.eye(4, dtype=DT).expand(N, 4, 4).clone()
        for i, ((th, d, a, al), t) in enumerate(zip(self.rows, self.types)):
            theta = th + (q[:, i] if t == "R" else torch.zeros(N, dtype=DT))
            dd = d + (q[:, i] if t == "P" else torch.zeros(N, dtype=DT))
            T = T @ dh_link(theta, dd, a, al)
            if self.after is not None:
                T = T @ self.after[i]
        return T


# ----------------------------------------------------------------------------------------------
# the cases
# ----------------------------------------------------------------------------------------------
UR10_DH = {"convention": "standard", "joint_names": [f"q{i}" for i in range(1, 7)],
           "rows": [[0.0, 0.1273, 0.0, math.pi / 2], [0.0, 0.0, -0.612, 0.0], [0.0, 0.0, -0.5723, 0.0],
                    [0.0, 0.163941, 0.0, math.pi / 2], [0.0, 0.1157, 0.0, -math.pi / 2], [0.0, 0.0922, 0.0, 0.0]]}
# the Stanford arm (RRPRRR; Corke's table), the prismatic joint 0.3-1.27 m
STANFORD_DH = {"convention": "standard", "joint_types": "RRPRRR", "joint_names": [f"s{i}" for i in range(1, 7)],
               "rows": [[0.0, 0.412, 0.0, -math.pi / 2], [0.0, 0.154, 0.0, math.pi / 2],
                        [-math.pi / 2, 0.0, 0.0203, 0.0],
                        [0.0, 0.0, 0.0, -math.pi / 2], [0.0, 0.0, 0.0, math.pi / 2], [0.0, 0.263, 0.0, 0.0]],
               "limits": [[-2.7, 2.7], [-1.7, 1.7], [0.3048, 1.27], [-2.7, 2.7], [-1.7, 1.7], [-2.7, 2.7]]}
DH_TABLES = {"ur10_dh": UR10_DH, "stanford_dh": STANFORD_DH}


@dataclass(frozen=True)
class Case:
    """One zoo robot: ``urdf`` relative to example-robot-data's robots folder (or ``dh:NAME`` of
    :data:`DH_TABLES`), the chain ``base -> tip``, the given marker point in the tip frame (mm)."""

    name: str
    urdf: str
    tip: str | None
    marker_mm: tuple
    covers: str
    base: str | None = None
    seed: int = 0
    cli: bool = True  # also run through the CLI in the default (CI) variant
    strip: tuple = ()  # top-level elements removed from the URDF before use (none is kinematic)

    @property
    def is_dh(self):
        return self.urdf.startswith("dh:")


CASES = (
    Case("ur3", "ur_description/urdf/ur3_robot.urdf", "tool0", (40.0, 0.0, 60.0), "6R, parallel axes (UR)", seed=1),
    Case("ur5", "ur_description/urdf/ur5_robot.urdf", "tool0", (60.0, 0.0, 50.0), "6R, parallel axes", seed=2),
    Case("ur10_far_tool", "ur_description/urdf/ur10_robot.urdf", "tool0", (50.0, 30.0, 450.0),
         "6R, a tool 0.45 m out", seed=3),
    Case("ur5_near_axis", "ur_description/urdf/ur5_robot.urdf", "tool0", (0.6, 0.0, 120.0),
         "6R, marker 0.6 mm off the last axis", seed=4),
    Case("panda", "panda_description/urdf/panda.urdf", "panda_link8", (50.0, 0.0, 100.0), "7R", seed=5),
    Case("xarm7", "xarm_description/urdf/xarm7.urdf", "link_eef", (0.0, 60.0, 50.0),
         "7R, rounded angles (rpy 1.5708)", seed=6),
    Case("baxter_left", "baxter_description/urdf/baxter.urdf", "left_hand_link", (40.0, 20.0, 80.0),
         "7R, rounded angles (rpy 0.7854)", seed=7),
    Case("kinova_j2s6s200", "kinova_description/robots/kinova.urdf", "j2s6s200_end_effector", (30.0, 40.0, 60.0),
         "6R, continuous joints, rpy of pi", seed=8),
    Case("z1", "z1_description/urdf/z1.urdf", "gripperStator", (80.0, 30.0, 20.0),
         "6R, three parallel axes", seed=9),
    Case("talos_left_arm", "talos_data/robots/talos_left_arm.urdf", "wrist_left_ft_tool_link", (30.0, 40.0, -80.0),
         "6R (of the arm file), intersecting axes", seed=10),
    Case("tiago_arm", "tiago_description/robots/tiago.urdf", "arm_tool_link", (40.0, 0.0, 80.0),
         "prismatic torso + 7R", seed=11),
    Case("pr2_left_arm", "pr2_description/urdf/pr2.urdf", "l_gripper_palm_link", (150.0, 30.0, 20.0),
         "prismatic torso + 7R, continuous rolls", seed=12,
         strip=("transmission",)),  # pytorch-kinematics 0.10 cannot parse PR2's <transmission> (no <type>)
    Case("so101", "so_arm_description/urdf/so101.urdf", "gripper_frame_link", (20.0, 30.0, 40.0),
         "5R, rounded angles (3.14159)", seed=13),
    Case("ur10_dh", "dh:ur10_dh", None, (60.0, 0.0, 50.0), "DH table, 6R, parallel axes (Hayati)", seed=14),
    Case("stanford_dh", "dh:stanford_dh", None, (40.0, 30.0, 60.0), "DH table, RRPRRR", seed=15),
)
CASE_BY_NAME = {c.name: c for c in CASES}


def case_text(case: Case) -> str:
    text = (erd_robots() / case.urdf).read_text()
    if not case.strip:
        return text
    root = ET.fromstring(text.encode())
    for tag in case.strip:
        for el in root.findall(tag):
            root.remove(el)
    return ET.tostring(root, encoding="unicode")


# ----------------------------------------------------------------------------------------------
# the truth and the simulation
# ----------------------------------------------------------------------------------------------
NON_KINEMATIC = ("visual", "collision", "inertial")  # link children the truth's file leaves out


def perturb_urdf(text: str, tip: str, base: str | None, g: torch.Generator) -> str:
    """The URDF with every joint origin on the chain ``base -> tip`` (fixed joints too) moved by
    N(0, 0.5 mm) per axis and N(0, 0.05 deg) per rpy angle (written with 17 significant digits);
    meshes, inertias, gazebo and transmission elements left out (the floor's file loads faster)."""
    root = ET.fromstring(text.encode())
    for el in list(root):
        if el.tag in ("gazebo", "transmission"):
            root.remove(el)
        elif el.tag == "link":
            for sub in list(el):
                if sub.tag in NON_KINEMATIC:
                    el.remove(sub)
    _, path = urdf_path(root, tip, base)
    on_path = {j.name: j for j in path}
    for j in root.findall("joint"):
        jj = on_path.get(j.get("name"))
        if jj is None:
            continue
        dx = (ORIGIN_XYZ_STD * torch.randn(3, generator=g, dtype=DT)).tolist()
        dr = (ORIGIN_RPY_STD * torch.randn(3, generator=g, dtype=DT)).tolist()
        o = j.find("origin")
        if o is None:
            o = ET.SubElement(j, "origin")
        o.set("xyz", " ".join(repr(a + b) for a, b in zip(jj.xyz, dx)))
        o.set("rpy", " ".join(repr(a + b) for a, b in zip(jj.rpy, dr)))
    return ET.tostring(root, encoding="unicode")


def small_transform(g: torch.Generator) -> torch.Tensor:
    d = (ORIGIN_XYZ_STD * torch.randn(3, generator=g, dtype=DT)).tolist()
    r = (ORIGIN_RPY_STD * torch.randn(3, generator=g, dtype=DT)).tolist()
    return origin_matrix(d, r)


def instrument_frame(g: torch.Generator) -> torch.Tensor:
    """The instrument's pose in the robot base (4, 4): 2-3 m away, turned 30-120 deg about a random axis."""
    axis = torch.randn(3, generator=g, dtype=DT)
    axis = axis / axis.norm()
    angle = math.radians(30 + 90 * float(torch.rand(1, generator=g, dtype=DT)))
    T = torch.eye(4, dtype=DT)
    T[:3, :3] = axis_rotation(axis, torch.tensor([angle], dtype=DT))[0]
    direction = torch.randn(3, generator=g, dtype=DT)
    T[:3, 3] = (2 + float(torch.rand(1, generator=g, dtype=DT))) * direction / direction.norm()
    return T


@dataclass
class Sim:
    """One simulated case (SI throughout); ``K`` measured points (1: a marker point, > 1: a marker body)."""

    case: Case
    text: str | None            # nominal URDF (None for DH)
    true_text: str | None       # the perturbed URDF: the truth
    dh_cfg: dict | None
    truth: object               # PlainFK / PlainDH of the true robot
    nominal_fk: object          # PlainFK / PlainDH of the nominal robot
    joint_names: list
    prismatic: list
    marker: torch.Tensor        # the given marker point(s) in the tip frame (K, 3)
    marker_true: torch.Tensor   # where they really are (K, 3)
    offsets: torch.Tensor       # q_reported = q_true - offsets
    T_base_instr: torch.Tensor  # the instrument's pose in the base
    q_train_true: torch.Tensor
    q_held_true: torch.Tensor
    noise: torch.Tensor         # (N_train, K, 3)
    files: dict = field(default_factory=dict)

    @property
    def kind(self):
        return "point" if self.marker.shape[0] == 1 else "markers"

    @property
    def q_train(self):
        return self.q_train_true - self.offsets

    @property
    def q_held(self):
        return self.q_held_true - self.offsets

    def measure(self, q_true: torch.Tensor) -> torch.Tensor:
        """Noise-free truth in the instrument frame, ``(N, K, 3)`` m."""
        T = self.truth.T(q_true)
        p = (T[:, None, :3, :3] @ self.marker_true[None, :, :, None])[..., 0] + T[:, None, :3, 3]
        Ti = torch.linalg.inv(self.T_base_instr)
        return p @ Ti[:3, :3].T + Ti[:3, 3]

    def measurements(self, q_readings: torch.Tensor, points: torch.Tensor, source="simulated"):
        from torchcal.measurements import Measurements

        return Measurements(joint_names=tuple(self.joint_names), q=q_readings, kind=self.kind, points=points,
                            source=source, meta={"prismatic": tuple(self.prismatic)})

    def __post_init__(self):
        self._train_points = self.measure(self.q_train_true) + self.noise
        self._held_truth = self.measure(self.q_held_true)

    @property
    def held_truth(self):
        return self._held_truth

    @property
    def train(self):
        return self.measurements(self.q_train, self._train_points)

    @property
    def train_floor(self):
        """The same noisy points with the true readings (the floor's data)."""
        return self.measurements(self.q_train_true, self._train_points)


def simulate(case: Case, n_train: int = N_TRAIN, n_held: int = N_HELD_OUT, *, marker_mm=None, marker_true=None,
             noise_seed: int | None = None) -> Sim:
    """The case's truth and data (module docstring). ``marker_mm``: the given marker point(s) ``(K, 3)``
    mm (default the case's); ``marker_true``: where they really are, m (default given + N(0, 0.5 mm));
    ``noise_seed``: another draw of the measurement noise only."""
    g = torch.Generator().manual_seed(1000 + case.seed)
    if case.is_dh:
        cfg = DH_TABLES[case.urdf[3:]]
        n = len(cfg["rows"])
        after = [small_transform(g) for _ in range(n)]
        truth, nominal = PlainDH(cfg, after), PlainDH(cfg)
        text = true_text = None
    else:
        text = case_text(case)
        true_text = perturb_urdf(text, case.tip, case.base, g)
        truth, nominal = PlainFK(true_text, case.tip, case.base), PlainFK(text, case.tip, case.base)
        cfg = None
    names, pris = list(nominal.movable), list(nominal.prismatic)
    n = len(names)
    is_p = torch.tensor([nm in pris for nm in names], dtype=torch.bool)
    offsets = torch.where(is_p, OFFSET_STD_PRISMATIC, OFFSET_STD) * torch.randn(n, generator=g, dtype=DT)
    marker = torch.tensor(case.marker_mm if marker_mm is None else marker_mm, dtype=DT).reshape(-1, 3) * MM
    dtool = TOOL_STD * torch.randn(marker.shape, generator=g, dtype=DT)
    mt = marker + dtool if marker_true is None else torch.as_tensor(marker_true, dtype=DT).reshape(-1, 3)
    T_bi = instrument_frame(g)
    lim = nominal.limits

    def draw(k):
        return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(k, n, generator=g, dtype=DT)

    q_train, q_held = draw(n_train), draw(n_held)
    gn = g if noise_seed is None else torch.Generator().manual_seed(noise_seed)
    noise = NOISE_STD * torch.randn(n_train, marker.shape[0], 3, generator=gn, dtype=DT)
    return Sim(case, text, true_text, cfg, truth, nominal, names, pris, marker, mt, offsets, T_bi, q_train, q_held,
               noise)


# ----------------------------------------------------------------------------------------------
# calibrating, API and CLI
# ----------------------------------------------------------------------------------------------
def write_inputs(sim: Sim, folder: Path) -> dict:
    """The robot file(s), the training CSV (torchcal's format) and the held-out poses for the CLI."""
    from torchcal.readers.csv import write_csv

    folder.mkdir(parents=True, exist_ok=True)
    f = {}
    if sim.case.is_dh:
        f["robot"] = folder / f"{sim.case.name}.json"
        f["robot"].write_text(json.dumps(sim.dh_cfg))
        f["robot_true"] = None
    else:
        f["robot"] = folder / "nominal.urdf"
        f["robot"].write_text(sim.text)
        f["robot_true"] = folder / "true.urdf"
        f["robot_true"].write_text(sim.true_text)
    f["train"] = write_csv(sim.train, folder / "train.csv")
    # --predict: q<j>_deg per joint (before issue 20 a prismatic joint's metres went there as if they
    # were radians), and <joint>_mm for a prismatic joint (after: q<j>_mm or <joint>_mm, which wins)
    pris = [j for j, n in enumerate(sim.joint_names) if n in sim.prismatic]
    lines = [",".join([f"q{j + 1}_deg" for j in range(len(sim.joint_names))] +
                      [f"{sim.joint_names[j]}_mm" for j in pris])]
    lines += [",".join(repr(v) for v in deg + [row[j] / MM for j in pris])
              for deg, row in zip(torch.rad2deg(sim.q_held).tolist(), sim.q_held.tolist())]
    f["held"] = folder / "held_out_poses.csv"
    f["held"].write_text("\n".join(lines) + "\n")
    sim.files = f
    return f


def robot_spec(sim: Sim, true: bool = False) -> str:
    if sim.case.is_dh:
        return f"dh:{sim.files['robot']}"
    return f"urdf:{sim.files['robot_true' if true else 'robot']}"


def load_chain(sim: Sim, true: bool = False):
    """The nominal chain as the CLI loads it (``load_robot``); ``true``: the truth's chain (the floor's)."""
    from torchcal.builders import load_robot

    if sim.case.is_dh:
        return dh_floor_chain(sim) if true else load_robot(robot_spec(sim), with_tool=False)
    return load_robot(robot_spec(sim, true), tip=sim.case.tip, with_tool=False)


def takes_tool() -> bool:
    """Whether ``calibrate`` takes the user's tool (``tool=``, issue 20); before, the CLI passed a setup
    registered from the given marker."""
    import inspect

    from torchcal.calibrate import calibrate

    return "tool" in inspect.signature(calibrate).parameters


def api_calibrate(chain, data, marker, model="geometric"):
    """``calibrate`` with the given marker point(s) ``(K, 3)`` m, as the CLI's ``--marker-mm``."""
    import warnings

    from torchcal.calibrate import calibrate, register

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # readings past +-2 pi: the UR limits are +-2 pi, drawn up to them
        if takes_tool():
            return calibrate(chain, data, model, tool=marker)
        return calibrate(chain, data, model, setup=register(chain, data, tool0=marker))


def predict(cal, q) -> torch.Tensor:
    """``cal``'s prediction, instrument frame, ``(N, K, 3)`` m."""
    return cal.model.predict(q, cal.x)


def held_out_error(sim: Sim, cal, q=None) -> torch.Tensor:
    """Per pose and point, the position error of ``cal``'s prediction at the held-out readings against
    the noise-free truth, m, ``(N_held, K)``."""
    q = sim.q_held if q is None else q
    return (predict(cal, q) - sim.held_truth).norm(dim=-1)


def dh_floor_chain(sim: Sim):
    """The DH robot's truth as a torchcal chain (the floor's nominal model): the table's complete
    error model with every link's small rigid error as a fixed link after it."""
    from torchcal.builders import dh_chain
    from torchcal.kinematics import Chain, Elementary, Link
    from torchcal.measurement_setup import rpy_of

    cfg = sim.dh_cfg
    ch = dh_chain(cfg["rows"], joint_types=cfg.get("joint_types"), tool=None, limits=cfg.get("limits"))
    links = []
    for L in ch.links:
        links.append(L)
        if L.name.startswith("link"):
            i = int(L.name[4:]) - 1
            A = sim.truth.after[i]
            roll, pitch, yaw = rpy_of(A[:3, :3])
            x, y, z = A[:3, 3].tolist()
            links.append(Link(f"err{i + 1}", tuple(Elementary(k, v) for k, v in
                                                    (("tx", x), ("ty", y), ("tz", z), ("rz", yaw), ("ry", pitch),
                                                     ("rx", roll)))))
    out = Chain(tuple(links), ch.joint_limits, name="dh_true", meta=dict(ch.meta))
    out.meta["joints"] = list(cfg["joint_names"])
    return out


def expected_parameters(sim: Sim) -> int:
    """The identifiable count of a complete model: ``4 R + 2 P + 6`` for pose data; ``K`` points
    measured in place of the tool frame's 6: ``4 R + 2 P + 3 K`` (a single point: 3 fewer)."""
    R = len(sim.joint_names) - len(sim.prismatic)
    return 4 * R + 2 * len(sim.prismatic) + 3 * sim.marker.shape[0]


def linear_floor(sim: Sim, floor) -> torch.Tensor:
    """The noise floor without a reduction or a solver: one Gauss-Newton step of the floor's model (the
    true robot) from its start over *all* its parameters, the minimum-norm least-squares step of the
    column-normalised Jacobian (singular values below 1e-10 of the largest dropped) -- predictions do not
    depend on which identifiable basis a fit uses. Per pose and point held-out error, m, ``(N_held, K)``."""
    from torchcal.identifiability import sample_jacobian

    m = floor.model
    x0 = m.zeros()
    qt, qh = sim.q_train_true, sim.q_held_true
    Jt = sample_jacobian(m, qt, None, x=x0).reshape(-1, m.n_params)
    Jh = sample_jacobian(m, qh, None, x=x0).reshape(-1, m.n_params)
    r0 = (m.predict(qt, x0) - sim.train_floor.points).reshape(-1)
    n = Jt.norm(dim=0).clamp_min(torch.finfo(DT).tiny)
    U, s, Vh = torch.linalg.svd(Jt / n, full_matrices=False)
    k = s > 1e-10 * s[0]
    dx = -(Vh[k].T @ ((U[:, k].T @ r0) / s[k])) / n
    pred = m.predict(qh, x0).reshape(-1) + Jh @ dx
    return (pred.reshape(sim.held_truth.shape) - sim.held_truth).norm(dim=-1)


@dataclass
class Row:
    name: str
    covers: str
    joints: str
    kept: int = 0
    rank: int = 0
    cond: float = float("nan")
    before_mean: float = float("nan")
    before_max: float = float("nan")
    after_mean: float = float("nan")
    after_max: float = float("nan")
    floor_mean: float = float("nan")
    floor_max: float = float("nan")
    floor_lin_mean: float = float("nan")
    cli_after_mean: float = float("nan")
    predict_out: float = float("nan")
    urdf_plain: float = float("nan")
    urdf_pk: float = float("nan")
    cli_urdf: float = float("nan")
    iterations: int = 0
    status: str = ""
    seconds: float = 0.0
    kept_names: tuple = ()
    notes: list = field(default_factory=list)

    @property
    def ratio(self):
        return self.after_mean / self.floor_mean


def joint_string(sim: Sim) -> str:
    return "".join("P" if n in sim.prismatic else "R" for n in sim.joint_names)


def run_api(sim: Sim) -> tuple[Row, dict]:
    """Before (registration only), after (geometric) and floor through the API; ``(row, details)``."""
    t0 = time.perf_counter()
    chain = load_chain(sim)
    data = sim.train
    before = api_calibrate(chain, data, sim.marker, "registration")
    cal = api_calibrate(chain, data, sim.marker, "geometric")
    floor = api_calibrate(load_chain(sim, true=True), sim.train_floor, sim.marker_true, "geometric")
    e_before, e_after = held_out_error(sim, before), held_out_error(sim, cal)
    e_floor = held_out_error(sim, floor, sim.q_held_true)
    red = cal.reduction
    row = Row(sim.case.name, sim.case.covers, joint_string(sim), kept=len(cal.params), rank=red.rank, cond=red.cond,
              before_mean=float(e_before.mean()) / MM, before_max=float(e_before.max()) / MM,
              after_mean=float(e_after.mean()) / MM, after_max=float(e_after.max()) / MM,
              floor_mean=float(e_floor.mean()) / MM, floor_max=float(e_floor.max()) / MM,
              floor_lin_mean=float(linear_floor(sim, floor).mean()) / MM,
              iterations=int(cal.fit.solver.n_iter[0]), status=str(cal.fit.solver.messages[0]),
              kept_names=tuple(cal.params))
    row.seconds = time.perf_counter() - t0
    return row, {"chain": chain, "cal": cal, "before": before, "floor": floor}


def run_cli(sim: Sim, folder: Path) -> dict:
    """``torchcal calibrate`` on the written files (:func:`write_inputs`); returns the exit code, its
    stderr, RESULT.json, the ``--predict-out`` points ``(N_held, 3)`` m and the ``--urdf-out`` text."""
    from torchcal.cli import main

    f = sim.files
    out, pred, urdf = folder / "result.json", folder / "pred.csv", folder / "calibrated.urdf"
    args = ["calibrate", "--robot", robot_spec(sim)]
    if sim.case.tip:
        args += ["--tip", sim.case.tip]
    args += ["--marker-mm", ",".join(repr(float(v)) for v in (sim.marker[0] / MM).tolist()),
             "--data", f"csv:{f['train']}", "--out", str(out), "--predict", str(f["held"]), "--predict-out", str(pred)]
    args += ["--urdf-out", str(urdf)]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(args)
    result = json.loads(out.read_text()) if out.exists() else None
    P = None
    if pred.exists():
        import pandas as pd

        P = torch.tensor(pd.read_csv(pred)[["x_mm", "y_mm", "z_mm"]].to_numpy(), dtype=DT) * MM
    return {"rc": rc, "stderr": err.getvalue(), "result": result, "pred": P,
            "urdf": urdf.read_text() if urdf.exists() else None, "args": args}


def export_info(model, x):
    """``torchcal.builders.export_urdf``'s result as ``(text, info)`` with the contract of issue 20: an
    object with ``text, tool_links, instrument_link, base_link, not_exported``. Today's ``(text, tip)``
    (before "Exact calibrated URDF") comes back with ``info["legacy"]``."""
    from torchcal.builders import export_urdf

    out = export_urdf(model, x)
    if isinstance(out, tuple):
        return out[0], {"tool_links": [out[1]], "instrument_link": None, "base_link": None, "not_exported": None,
                        "legacy": True}
    return out.text, {"tool_links": list(out.tool_links), "instrument_link": out.instrument_link,
                      "base_link": out.base_link, "not_exported": list(out.not_exported)}


def urdf_points(text: str, info: dict, q: torch.Tensor, joint_names, with_pk: bool = False) -> torch.Tensor:
    """``inv(FK(instrument_link)) FK(tool_link)[:3, 3]`` of a calibrated URDF at readings ``q``, one
    column per tool link, ``(N, K, 3)`` m: by :class:`PlainFK`, or by pytorch-kinematics (``with_pk``)."""
    base, inst = info.get("base_link"), info.get("instrument_link")
    qd = {n: q[:, i] for i, n in enumerate(joint_names)}
    if with_pk:
        F = pk_link_frames(text, qd, list(info["tool_links"]) + ([inst] if inst else []))
        Ti = torch.linalg.inv(F[inst][0]) if inst else torch.eye(4, dtype=DT)
        tools = [F[t] for t in info["tool_links"]]
    else:
        Ti = torch.linalg.inv(PlainFK(text, inst, base).T({})[0]) if inst else torch.eye(4, dtype=DT)
        tools = []
        for t in info["tool_links"]:
            fk = PlainFK(text, t, base)
            tools.append(fk.T({n: qd[n] for n in fk.movable}))
    p = torch.stack([T[:, :3, 3] for T in tools], 1)  # (N, K, 3) in the root link
    return p @ Ti[:3, :3].T + Ti[:3, 3]


def run_case(case: Case, folder: Path, cli: bool = True, **sim_kw) -> tuple[Row, dict]:
    """One zoo case end to end (module docstring): the row of the table and the details."""
    sim = simulate(case, **sim_kw)
    write_inputs(sim, folder)
    row, det = run_api(sim)
    det["sim"] = sim
    cal = det["cal"]
    api_pred = predict(cal, sim.q_held)
    try:
        text, info = export_info(cal.model, cal.x)
        det["export"] = (text, info)
        if not info.get("legacy"):
            row.urdf_plain = float((urdf_points(text, info, sim.q_held, sim.joint_names) - api_pred)
                                   .norm(dim=-1).max()) / MM
            row.urdf_pk = float((urdf_points(text, info, sim.q_held, sim.joint_names, with_pk=True) - api_pred)
                                .norm(dim=-1).max()) / MM
        else:
            row.notes.append("export_urdf returns (text, tip): no instrument frame, no round trip")
    except Exception as exc:  # noqa: BLE001 - reported in the table, asserted in the test
        det["export_error"] = exc
        row.notes.append(f"export: {type(exc).__name__}: {exc}")
    if cli and sim.kind == "point":
        t0 = time.perf_counter()
        c = run_cli(sim, folder)
        det["cli"] = c
        row.seconds += time.perf_counter() - t0
        if c["pred"] is not None:
            row.cli_after_mean = float((c["pred"] - sim.held_truth[:, 0]).norm(dim=-1).mean()) / MM
            row.predict_out = float((c["pred"] - api_pred[:, 0]).abs().max()) / MM
        info = (c["result"] or {}).get("urdf")
        if c["urdf"] is not None and isinstance(info, dict) and "tool_links" in info:
            row.cli_urdf = float((urdf_points(c["urdf"], info, sim.q_held, sim.joint_names) - api_pred)
                                 .norm(dim=-1).max()) / MM
        if c["rc"] != 0:
            row.notes.append(f"cli rc {c['rc']}: {c['stderr'].strip()[-300:]}")
    return row, det


HEADER = ("robot", "joints", "kept", "rank", "cond", "before mean / max mm", "after mean / max mm",
          "floor mean / max mm", "linear floor mm", "after / floor", "CLI after mm", "predict-out mm",
          "URDF plain / pk / CLI mm",
          "iter", "status", "s")


def format_row(r: Row) -> str:
    def f(v, d=4):
        return "-" if v != v else f"{v:.{d}f}"

    def e(v):
        return "-" if v != v else f"{v:.0e}"

    return "| " + " | ".join([
        r.name, r.joints, str(r.kept), str(r.rank), f"{r.cond:.3g}", f"{f(r.before_mean, 3)} / {f(r.before_max, 3)}",
        f"{f(r.after_mean)} / {f(r.after_max)}", f"{f(r.floor_mean)} / {f(r.floor_max)}", f(r.floor_lin_mean),
        f(r.ratio, 2),
        f(r.cli_after_mean), e(r.predict_out), f"{e(r.urdf_plain)} / {e(r.urdf_pk)} / {e(r.cli_urdf)}",
        str(r.iterations), r.status.split(":")[0], f"{r.seconds:.1f}"]) + " |"


def format_table(rows) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += [format_row(r) for r in rows]
    for r in rows:
        for n in r.notes:
            lines.append(f"  {r.name}: {n}")
    return "\n".join(lines)


if __name__ == "__main__":  # python -m tests.zoo_support [--cli] [--poses N] [NAMES...]
    import argparse
    import tempfile

    ap = argparse.ArgumentParser()
    ap.add_argument("names", nargs="*")
    ap.add_argument("--cli", action="store_true", help="also through the CLI")
    ap.add_argument("--poses", type=int, default=N_TRAIN)
    a = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in CASES:
            if a.names and c.name not in a.names:
                continue
            if not c.is_dh and erd_robots() is None:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            r, _ = run_case(c, Path(tmp) / c.name, cli=a.cli, n_train=a.poses)
            rows.append(r)
            print(format_row(r), f"wall {time.perf_counter() - t0:.1f} s, cpu {time.process_time() - c0:.1f} s",
                  flush=True)
    print(format_table(rows))
