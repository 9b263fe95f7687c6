"""Scenarios (the simulated world) and campaign configurations, as frozen, validated dataclasses.

A :class:`Scenario` is data: the robot (the paper's PUMA-560 with its eq. 25 reading and nominal
overrides, or any DH / URDF robot), the tool (marker) point, the "true" robot's errors (given,
or drawn per trial from a standard deviation), the noise defaults, and the named measurement and
evaluation boxes with their volume factors. One reader, :func:`load_scenario`, takes both file
layouts: the paper's standard scenario (``model`` / ``true_robot`` / ``regions``) and a robot
scenario (``robot`` / ``tool_mm`` / ``true_robot`` / ``noise`` / ``regions``), see
``torchcal/data/ur10_marker.json``. The region ``"random"`` (configurations uniform inside the
joint limits) exists in every scenario.

A :class:`CampaignConfig` is one simulated calibration plan on it: which box and volume to measure
in, how many points and repeats, the instrument repeatability, which identification models, how
many trials and the seed. Everything is SI (m, rad); JSON files keep their units in key names.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from .errors import UnknownParameterError, check_choice
from .kinematics import Chain
from .plan import Box
from .builders import dh_chain, urdf_chain
from .identifiability import check_threshold
from .robots import load_scenario_json, puma560, puma560_params, scenario_path, to_si
from .util import derive_seed

__all__ = ["Scenario", "CampaignConfig", "load_scenario", "parse_model", "derive_seed"]

_MODEL_BASES = {"30": "pose", "27": "position", "24": "flange"}
RANDOM = "random"  # the region of configurations uniform inside the joint limits
_PUMA_JOINT_STD = tuple(math.radians(v) for v in (0.007, 0.007, 0.007, 0.002, 0.002, 0.002))


@dataclass(frozen=True)
class Scenario:
    """The simulated world (module docstring). Load one with :func:`load_scenario`.

    Attributes:
        robot: ``{"kind": "puma560"}``, ``{"kind": "dh", "rows": [[theta, d, a, alpha], ...] (m, rad),
            "convention", "joint_types", "limits", "base"}`` or ``{"kind": "urdf", "path", "tip"}``.
        eq25: the PUMA's reading of eq. 25. tool: tool / marker point in the tip frame, m.
        true_errors: the true robot's errors by name (SI); ``true_error_std`` ``{"length": m,
            "angle": rad}`` for errors drawn per trial instead (``CampaignConfig.true_errors``).
        joint_noise_std: rad per joint (None: 0.002 deg on every joint).
    """

    name: str
    raw: Mapping = field(repr=False, compare=False)
    robot: Mapping = field(default_factory=lambda: {"kind": "puma560"})
    eq25: str = "z"
    tool: tuple[float, float, float] | None = None
    true_errors: Mapping[str, float] = field(default_factory=dict)
    true_error_std: Mapping[str, float] | None = None
    joint_noise_std: tuple[float, ...] | None = None
    repeatability: float = 5e-5
    measurement_regions: Mapping[str, Box] = field(default_factory=dict)
    measurement_volumes: Mapping[str, float] = field(default_factory=dict)
    volume_region: str = "S2"
    evaluation_regions: Mapping[str, Box] = field(default_factory=dict)
    evaluation_volumes: Mapping[str, float] = field(default_factory=dict)
    layers: int = 4
    scaling_poses: int = 20000
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        check_choice("Scenario.eq25", self.eq25, ("z", "y"))
        check_choice("Scenario.robot kind", dict(self.robot).get("kind"), ("puma560", "dh", "urdf", "chain"))
        chain = self.chain()
        unknown = [k for k in self.true_errors if k not in chain.error_names]
        if unknown:
            raise UnknownParameterError(f"Scenario {self.name!r}: true_errors has unknown parameter(s) {unknown}; "
                                        f"valid names are {list(chain.error_names)}")
        if self.joint_noise_std is None:
            object.__setattr__(self, "joint_noise_std", _PUMA_JOINT_STD if self.is_puma else
                               (math.radians(0.002),) * chain.n_joints)
        object.__setattr__(self, "joint_noise_std", tuple(float(v) for v in self.joint_noise_std))
        if len(self.joint_noise_std) != chain.n_joints or any(not (s >= 0) for s in self.joint_noise_std):
            raise ValueError(f"Scenario.joint_noise_std must be {chain.n_joints} values >= 0 (rad), got "
                             f"{self.joint_noise_std}")
        if not self.repeatability >= 0:
            raise ValueError(f"Scenario.repeatability must be >= 0 (m), got {self.repeatability}")
        for name, f in {**self.measurement_volumes, **self.evaluation_volumes}.items():
            if not f > 0:
                raise ValueError(f"Scenario volume {name!r} must have an edge factor > 0, got {f}")
        if self.true_error_std is not None:
            bad = {k: v for k, v in self.true_error_std.items() if k not in ("length", "angle") or not v >= 0}
            if bad or set(self.true_error_std) != {"length", "angle"}:
                raise ValueError(f"Scenario.true_error_std needs {{'length': m, 'angle': rad}} >= 0, got "
                                 f"{dict(self.true_error_std)}")

    def memo(self, key: tuple, compute):
        """``compute()``, once per scenario object and ``key``: what campaigns derive from the scenario alone
        (plans, column scales, reductions) is worked out once for all the configurations run on it."""
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    def memo_many(self, keys: list, compute) -> list:
        """:meth:`memo` of many keys at once: ``compute(missing)`` gives the values of the keys not yet held, in one
        batch (each key once, in the order asked)."""
        missing = [k for k in dict.fromkeys(keys) if k not in self._cache]
        if missing:
            self._cache.update(zip(missing, compute(missing)))
        return [self._cache[k] for k in keys]

    @property
    def is_puma(self) -> bool:
        return dict(self.robot).get("kind") == "puma560"

    def chain(self, target: str = "tcp") -> Chain:
        """The model: ``target="tcp"`` (the scenario's tool point) or ``"flange"`` (the PUMA's flange)."""
        check_choice("target", target, ("tcp", "flange"))
        return self.memo(("chain", target), lambda: self._build_chain(target))

    def _build_chain(self, target: str) -> Chain:
        spec = dict(self.robot)
        if spec["kind"] == "chain":  # a chain object given in Python (not a file)
            ch = spec["chain"]
        elif spec["kind"] == "puma560":
            ch = puma560(eq25=self.eq25, tool="flange" if target == "flange" else self.tool, scenario=self.raw)
        else:
            if target == "flange":
                raise ValueError(f"Scenario {self.name!r}: target 'flange' is the paper's PUMA; give the tool point")
            tool = self.tool if self.tool is not None else (0.0, 0.0, 0.0)
            if spec["kind"] == "dh":
                ch = dh_chain(spec["rows"], convention=spec.get("convention", "standard"),
                              joint_types=spec.get("joint_types"), base=spec.get("base", (0, 0, 0, 0, 0, 0)), tool=tool,
                              limits=spec.get("limits"), name=spec.get("name", self.name))
            else:
                ch = urdf_chain(spec["path"], spec["tip"], tool=tool, name=spec.get("name"))
        return ch

    def true_error_vector(self, chain: Chain, dtype=torch.float64) -> torch.Tensor:
        """The true robot's errors as ``(n_params,)``, SI."""
        return chain.errors_from_dict(dict(self.true_errors), dtype=dtype)

    def region_names(self) -> tuple[str, ...]:
        return tuple(self.measurement_regions) + (RANDOM,)

    def measurement_box(self, region: str, volume: str | None = None) -> Box | None:
        """Box ``region`` (e.g. "S2"), scaled by ``volume`` ("V1".."V4") about its centre; None for
        ``"random"`` (configurations uniform inside the joint limits)."""
        if region == RANDOM:
            return None
        if region not in self.measurement_regions:
            raise ValueError(f"unknown measurement region {region!r}; the scenario has "
                             f"{sorted(self.measurement_regions) + [RANDOM]}")
        box = self.measurement_regions[region]
        if volume is None:
            return box
        if volume not in self.measurement_volumes:
            raise ValueError(f"unknown measurement volume {volume!r}; the scenario has {sorted(self.measurement_volumes)}")
        return box.scaled(self.measurement_volumes[volume], f"{region}{volume}")

    def evaluation_box(self, region: str, volume: str | None = None) -> Box | None:
        """Evaluation box ``region`` ("E1".."E3"), an evaluation volume ("EV1".."EV4", E2's centre), or
        None for ``"random"``."""
        if region == RANDOM:
            return None
        if region in self.evaluation_volumes:
            return self.evaluation_regions["E2"].scaled(self.evaluation_volumes[region], region)
        if region not in self.evaluation_regions:
            raise ValueError(f"unknown evaluation region {region!r}; the scenario has "
                             f"{sorted(self.evaluation_regions) + sorted(self.evaluation_volumes) + [RANDOM]}")
        box = self.evaluation_regions[region]
        return box if volume is None else box.scaled(self.evaluation_volumes[volume], f"{region}{volume}")

    def default_models(self) -> tuple[str, ...]:
        return ("27", "pruned") if self.is_puma else ("identifiable",)

    def with_(self, **changes) -> Scenario:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, sc: Mapping, eq25: str | None = None, *, base_dir: str | Path | None = None) -> Scenario:
        """From either file layout (module docstring); relative URDF paths resolve against ``base_dir``."""
        def boxes(d):
            return {k: Box.from_mm(v, k) for k, v in d.items() if k != "about"}

        def factors(d):
            return {k: float(v) for k, v in d.items() if k != "about"}

        if not isinstance(sc, Mapping):
            raise ValueError(f"a scenario must be a JSON object, got {type(sc).__name__}")
        noise = sc.get("noise", {})
        regions = sc.get("regions", {})
        plan = sc.get("plan", {})
        truth = sc.get("true_robot", {})
        std = truth.get("error_std")
        if std is not None:
            if not isinstance(std, Mapping):
                raise ValueError(f"true_robot.error_std must be an object {{\"length_mm\": ..., \"angle_deg\": ...}}, "
                                 f"got {std!r}")
            for key, unit in (("length_mm", "mm"), ("angle_deg", "deg")):
                v = std.get(key)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or not math.isfinite(v):
                    raise ValueError(f"true_robot.error_std.{key} must be a number >= 0 ({unit}), got {v!r}")
        common = dict(
            name=sc.get("name", "scenario"), raw=sc,
            true_errors=dict(to_si(k, v) for k, v in truth.get("errors", {}).items()),
            true_error_std=None if std is None else {"length": std["length_mm"] * 1e-3,
                                                      "angle": math.radians(std["angle_deg"])},
            repeatability=noise.get("measurement_repeatability_mm", 0.05) * 1e-3,
            measurement_regions=boxes(regions.get("measurement", {})),
            measurement_volumes=factors(regions.get("S2_volumes", regions.get("measurement_volumes", {}))),
            evaluation_regions=boxes(regions.get("evaluation", {})),
            evaluation_volumes=factors(regions.get("evaluation_volumes", {})),
            layers=int(plan.get("layers", 4)), scaling_poses=int(plan.get("scaling_poses", 20000)),
        )
        js = noise.get("joint_std_deg")
        if "robot" in sc:  # a robot scenario
            robot = dict(sc["robot"])
            if robot.get("kind") == "urdf" and base_dir is not None and not Path(robot["path"]).is_absolute():
                robot["path"] = str(Path(base_dir) / robot["path"])
            n = None if js is None else ([js] if isinstance(js, (int, float)) else list(js))
            tool = sc.get("tool_mm")
            return cls(robot=robot, tool=None if tool is None else tuple(v * 1e-3 for v in tool),
                       joint_noise_std=None if n is None else tuple(math.radians(v) for v in n) *
                       (1 if len(n) > 1 else len(robot.get("rows", [])) or 1), **common)
        n = sc["model"]["nominal"]
        tool = (n["px6_mm"] * 1e-3, n["py6_mm"] * 1e-3, n["pz6_mm"] * 1e-3)
        return cls(eq25=eq25 or "z", tool=tool,
                   joint_noise_std=tuple(math.radians(v) for v in (js or [0.007] * 3 + [0.002] * 3)), **common)


def load_scenario(path: str | Path | None = None, *, eq25: str = "z") -> Scenario:
    """Load a scenario file (default: the shipped standard scenario ``puma560_paper.json``); a
    name without a path (``"ur10_marker"``) is a scenario shipped in the package data."""
    if path is not None and not str(path).endswith(".json") and not Path(path).exists():
        path = scenario_path(str(path))
    p = Path(path) if path is not None else scenario_path()
    try:
        raw = load_scenario_json(p)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}): {exc.msg}") from None
    try:
        return Scenario.from_dict(raw, eq25=eq25, base_dir=p.parent)
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        what = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
        raise ValueError(f"scenario {p}: {what}") from None


PRUNING_SPECS = {"pruned": None, "pruned1": 1}  # SVD rule until cond < threshold; exactly one step whatever the cond (27 -> 26)


def parse_model(spec: str, base: tuple[str, ...] | None = None) -> tuple[str, ...] | None:
    """Parameter names of a model spec.

    ``"27"``, ``"30"``, ``"24"`` (the paper's PUMA sets), ``"identifiable"`` (``base``: the
    identifiable set of any robot), each optionally minus names (``"27-dpz3"``,
    ``"identifiable-base.z"``); ``"pruned"`` and ``"pruned1"`` return None (decided per plan by
    the SVD rule: until the condition number is below the threshold, or exactly one step -- the
    paper's optimised 26-parameter model from 27).
    """
    if not isinstance(spec, str):
        raise TypeError(f"model spec must be a string such as '27' or 'pruned', got {spec!r}")
    spec = spec.strip()
    if spec in PRUNING_SPECS:
        return None
    head, *minus = spec.split("-")
    if head == "identifiable":
        if base is None:
            return None if not minus else tuple(minus)  # validated against the robot at run time
        names = list(base)
    elif head in _MODEL_BASES:
        names = list(puma560_params(_MODEL_BASES[head]))
    else:
        raise ValueError(f"model spec {spec!r}: must be 'pruned', 'pruned1', 'identifiable' or start with one of "
                         f"{sorted(_MODEL_BASES)} (optionally minus parameter names, e.g. '27-dpz3')")
    unknown = [m for m in minus if m not in names]
    if unknown:
        raise UnknownParameterError(f"model spec {spec!r}: {unknown} not among the {head} parameters {names}")
    return tuple(n for n in names if n not in minus)


@dataclass(frozen=True)
class CampaignConfig:
    """One simulated calibration plan, repeated over ``trials`` Monte Carlo trials.

    Attributes:
        meas_region, meas_volume: where to measure (e.g. "S2", "V1"; volume None = the region).
        eval_regions: evaluation boxes ("E1", "E2", "E3", or "EV1".."EV4").
        n_points, repeats: measurement points and repeats per point (averaged).
        repeatability: instrument repeatability R, m (None: the scenario's); sigma = R / sqrt(3).
        joint_noise_std: rad per joint (None: the scenario's).
        models: identification model specs (:func:`parse_model`); the paper's PUMA sets ("27", ...)
            need the PUMA scenario, ``"identifiable"`` works for every robot.
        trials, seed: Monte Carlo trials and the master seed.
        eval_points: points per evaluation box.
        true_errors: ``"fixed"`` (the scenario's truth: its given errors, or errors drawn per trial
            from the scenario's own ``true_error_std``) or ``"random"`` (drawn per trial with this
            config's ``true_error_std``: ``{"length": m, "angle": rad}``).
        target: ``"tcp"`` or ``"flange"``.
        threshold: condition number for the ``"pruned"`` model.
        dtype: ``"float64"`` (default) or ``"float32"``: the identification's arithmetic; the draws, the
            truth and the evaluation stay float64, so a float32 campaign measures what float32 costs.
    """

    meas_region: str = "S2"
    meas_volume: str | None = "V1"
    eval_regions: tuple[str, ...] = ("E1", "E2", "E3")
    n_points: int = 32
    repeats: int = 1
    repeatability: float | None = None
    joint_noise_std: tuple[float, ...] | None = None
    models: tuple[str, ...] = ("27", "pruned")
    trials: int = 100
    seed: int = 0
    eval_points: int = 32
    true_errors: str = "fixed"
    true_error_std: Mapping[str, float] = field(default_factory=lambda: {"length": 1e-3, "angle": math.radians(0.05)})
    target: str = "tcp"
    threshold: float = 100.0
    dtype: str = "float64"

    def __post_init__(self):
        if isinstance(self.models, str) or not all(isinstance(m, str) for m in self.models):
            raise TypeError(f"CampaignConfig.models must be a tuple of model spec strings, got {self.models!r}")
        for name in ("n_points", "repeats", "trials", "seed", "eval_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"CampaignConfig.{name} must be an integer, got {v!r} ({type(v).__name__})")
        for name in ("meas_region", "true_errors", "target"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"CampaignConfig.{name} must be a string, got {getattr(self, name)!r}")
        check_threshold(self.threshold)
        if self.n_points < 1 or self.repeats < 1 or self.trials < 1 or self.eval_points < 1:
            raise ValueError(f"CampaignConfig: n_points, repeats, trials and eval_points must be >= 1, got "
                             f"{self.n_points}, {self.repeats}, {self.trials}, {self.eval_points}")
        if self.repeatability is not None and not self.repeatability >= 0:
            raise ValueError(f"CampaignConfig.repeatability must be >= 0 (m), got {self.repeatability}")
        if self.joint_noise_std is not None and any(not (s >= 0) for s in self.joint_noise_std):
            raise ValueError(f"CampaignConfig.joint_noise_std must be values >= 0 (rad), got {self.joint_noise_std}")
        check_choice("CampaignConfig.true_errors", self.true_errors, ("fixed", "random"))
        check_choice("CampaignConfig.dtype", self.dtype, ("float64", "float32"))
        if not isinstance(self.true_error_std, Mapping) or set(self.true_error_std) != {"length", "angle"}:
            raise ValueError("CampaignConfig.true_error_std needs the keys ['angle', 'length'] (rad, m), got "
                             f"{dict(self.true_error_std) if isinstance(self.true_error_std, Mapping) else self.true_error_std!r}")
        for key, unit in (("length", "m"), ("angle", "rad")):
            v = self.true_error_std[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CampaignConfig.true_error_std[{key!r}] must be a number >= 0 ({unit}), got {v!r}")
        if not self.eval_regions:
            raise ValueError("CampaignConfig.eval_regions must name at least one evaluation region")
        if not self.models:
            raise ValueError("CampaignConfig.models must name at least one model")
        for m in self.models:
            names = parse_model(m)
            if names is not None and 3 * self.n_points < len(names):
                raise ValueError(f"CampaignConfig: model {m!r} has {len(names)} parameters but {self.n_points} points give "
                                 f"{3 * self.n_points} equations; use at least {-(-len(names) // 3)} points")
            if m.startswith("30"):
                raise ValueError("CampaignConfig: model '30' needs pose (orientation) data; campaigns simulate "
                                 "position measurements -- use 27 or 24")
        if isinstance(self.eval_regions, str):
            object.__setattr__(self, "eval_regions", (self.eval_regions,))
        object.__setattr__(self, "models", tuple(self.models))

    def validate(self, scenario: Scenario) -> None:
        """Check this configuration against ``scenario`` (regions, volumes, models, noise), before any
        computation; raises ValueError naming what is wrong and what the scenario has."""
        scenario.measurement_box(self.meas_region, self.meas_volume if self.meas_region != RANDOM else None)
        for r in self.eval_regions:
            scenario.evaluation_box(r)
        chain = scenario.chain(self.target)
        if self.joint_noise_std is not None and len(self.joint_noise_std) != chain.n_joints:
            raise ValueError(f"CampaignConfig.joint_noise_std has {len(self.joint_noise_std)} values for a robot with "
                             f"{chain.n_joints} joints")
        for m in self.models:
            head = m.split("-")[0]
            if head in _MODEL_BASES and not scenario.is_puma:
                raise ValueError(f"CampaignConfig: model {m!r} is one of the paper's PUMA sets; for "
                                 f"{scenario.name!r} use 'identifiable', 'pruned' or 'pruned1'")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["true_error_std"] = dict(self.true_error_std)
        return d

    def key(self) -> int:
        """Seed base of this configuration (excluding ``trials``, so more trials extend a run)."""
        d = self.to_dict()
        d.pop("trials")
        d.pop("dtype")  # how the identification computes, not what is drawn
        return derive_seed(d)

    def simulation_key(self, scenario: Scenario) -> int:
        """Seed base of the simulated measurements: what they depend on -- where and how often one
        measures, the noise (resolved against ``scenario``, so a default spelled out gives the same
        draws), the truth and the seed -- but not ``trials`` (more trials extend a run), nor the
        identification ``models`` or the pruning ``threshold`` (adding a model to a comparison never
        redraws the others' data)."""
        d = self.to_dict()
        for k in ("trials", "models", "threshold", "dtype"):
            d.pop(k)
        d["repeatability"] = scenario.repeatability if self.repeatability is None else self.repeatability
        d["joint_noise_std"] = list(self.joint_noise_std or scenario.joint_noise_std)
        return derive_seed(d)
