"""Scenarios (the simulated world) and campaign configurations, as frozen, validated dataclasses.

A :class:`Scenario` is what the standard scenario file holds: the robot model (eq. 25 reading,
nominal overrides, tool), the "true" robot's geometric errors, the noise defaults, and the
named measurement and evaluation boxes with their volume factors. A :class:`CampaignConfig`
is one simulated calibration plan on it: which box and volume to measure in, how many points
and repeats, the instrument repeatability, which identification models, how many trials and
the seed. Everything is SI (m, rad); the JSON file keeps its own units in its key names.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from .errors import UnknownParameterError, check_choice
from .kinematics import Chain
from .plan import Box
from .robots import PUMA560_ERROR_NAMES, load_scenario_json, puma560, puma560_params

__all__ = ["Scenario", "CampaignConfig", "load_scenario", "parse_model", "derive_seed"]

_MODEL_BASES = {"30": "pose", "27": "position", "24": "flange"}


def derive_seed(*parts) -> int:
    """A 63-bit seed from any JSON-able parts (config, trial index, purpose): order-independent of
    execution, so parallel and serial runs draw the same numbers."""
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


@dataclass(frozen=True)
class Scenario:
    """The simulated world (module docstring). Load the standard one with :func:`load_scenario`."""

    name: str
    raw: Mapping = field(repr=False, compare=False)
    eq25: str = "z"
    tool: tuple[float, float, float] | None = None
    true_errors: Mapping[str, float] = field(default_factory=dict)
    joint_noise_std: tuple[float, ...] = tuple(math.radians(v) for v in (0.007, 0.007, 0.007, 0.002, 0.002, 0.002))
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
        unknown = [k for k in self.true_errors if k not in PUMA560_ERROR_NAMES]
        if unknown:
            raise UnknownParameterError(f"Scenario.true_errors: unknown parameter(s) {unknown}; "
                                        f"valid names are {PUMA560_ERROR_NAMES}")
        if len(self.joint_noise_std) != 6 or any(not (s >= 0) for s in self.joint_noise_std):
            raise ValueError(f"Scenario.joint_noise_std must be 6 values >= 0 (rad), got {self.joint_noise_std}")
        if not self.repeatability >= 0:
            raise ValueError(f"Scenario.repeatability must be >= 0 (m), got {self.repeatability}")
        for name, f in {**self.measurement_volumes, **self.evaluation_volumes}.items():
            if not f > 0:
                raise ValueError(f"Scenario volume {name!r} must have an edge factor > 0, got {f}")

    def chain(self, target: str = "tcp") -> Chain:
        """The model: ``target="tcp"`` (the scenario's tool point) or ``"flange"``."""
        check_choice("target", target, ("tcp", "flange"))
        tool = "flange" if target == "flange" else self.tool
        return puma560(eq25=self.eq25, tool=tool, scenario=self.raw)

    def true_error_vector(self, chain: Chain, dtype=torch.float64) -> torch.Tensor:
        """The true robot's errors as ``(n_params,)``, SI."""
        return chain.errors_from_dict(dict(self.true_errors), dtype=dtype)

    def measurement_box(self, region: str, volume: str | None = None) -> Box:
        """Box ``region`` (e.g. "S2"), scaled by ``volume`` ("V1".."V4") about its centre."""
        if region not in self.measurement_regions:
            raise ValueError(f"unknown measurement region {region!r}; the scenario has {sorted(self.measurement_regions)}")
        box = self.measurement_regions[region]
        if volume is None:
            return box
        if volume not in self.measurement_volumes:
            raise ValueError(f"unknown measurement volume {volume!r}; the scenario has {sorted(self.measurement_volumes)}")
        return box.scaled(self.measurement_volumes[volume], f"{region}{volume}")

    def evaluation_box(self, region: str, volume: str | None = None) -> Box:
        """Evaluation box ``region`` ("E1".."E3"), or an evaluation volume ("EV1".."EV4", E2's centre)."""
        if region in self.evaluation_volumes:
            return self.evaluation_regions["E2"].scaled(self.evaluation_volumes[region], region)
        if region not in self.evaluation_regions:
            raise ValueError(f"unknown evaluation region {region!r}; the scenario has "
                             f"{sorted(self.evaluation_regions) + sorted(self.evaluation_volumes)}")
        box = self.evaluation_regions[region]
        return box if volume is None else box.scaled(self.evaluation_volumes[volume], f"{region}{volume}")

    def with_(self, **changes) -> Scenario:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, sc: Mapping, eq25: str | None = None) -> Scenario:
        from .robots import _to_si

        def boxes(d):
            return {k: Box.from_mm(v, k) for k, v in d.items() if k != "about"}

        def factors(d):
            return {k: float(v) for k, v in d.items() if k != "about"}

        noise = sc.get("noise", {})
        regions = sc.get("regions", {})
        plan = sc.get("plan", {})
        n = sc["model"]["nominal"]
        tool = (n["px6_mm"] * 1e-3, n["py6_mm"] * 1e-3, n["pz6_mm"] * 1e-3)
        return cls(
            name=sc.get("name", "scenario"),
            raw=sc,
            eq25=eq25 or "z",
            tool=tool,
            true_errors=dict(_to_si(k, v) for k, v in sc.get("true_robot", {}).get("errors", {}).items()),
            joint_noise_std=tuple(math.radians(v) for v in noise.get("joint_std_deg", [0.007] * 3 + [0.002] * 3)),
            repeatability=noise.get("measurement_repeatability_mm", 0.05) * 1e-3,
            measurement_regions=boxes(regions.get("measurement", {})),
            measurement_volumes=factors(regions.get("S2_volumes", {})),
            evaluation_regions=boxes(regions.get("evaluation", {})),
            evaluation_volumes=factors(regions.get("evaluation_volumes", {})),
            layers=int(plan.get("layers", 4)),
            scaling_poses=20000,
        )


def load_scenario(path: str | Path | None = None, *, eq25: str = "z") -> Scenario:
    """Load a scenario file (default: the shipped standard scenario ``puma560_paper.json``)."""
    return Scenario.from_dict(load_scenario_json(path), eq25=eq25)


def parse_model(spec: str, chain: Chain | None = None) -> tuple[str, ...] | None:
    """Parameter names of a model spec: ``"27"``, ``"30"``, ``"24"``, ``"27-dpz3"``, ``"27-dpz5-dab"``;
    ``"pruned"`` returns None (decided per plan by the SVD rule)."""
    spec = spec.strip()
    if spec == "pruned":
        return None
    base, *minus = spec.split("-")
    if base not in _MODEL_BASES:
        raise ValueError(f"model spec {spec!r}: must be 'pruned' or start with one of {sorted(_MODEL_BASES)} "
                         "(optionally minus parameter names, e.g. '27-dpz3')")
    names = list(puma560_params(_MODEL_BASES[base]))
    unknown = [m for m in minus if m not in names]
    if unknown:
        raise UnknownParameterError(f"model spec {spec!r}: {unknown} not among the {base} parameters {names}")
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
        models: identification model specs (:func:`parse_model`).
        trials, seed: Monte Carlo trials and the master seed.
        eval_points: points per evaluation box.
        true_errors: ``"fixed"`` (the scenario's) or ``"random"`` (drawn per trial with
            ``true_error_std``: ``{"length": m, "angle": rad}``).
        target: ``"tcp"`` or ``"flange"``.
        threshold: condition number for the ``"pruned"`` model.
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

    def __post_init__(self):
        if self.n_points < 1 or self.repeats < 1 or self.trials < 1 or self.eval_points < 1:
            raise ValueError(f"CampaignConfig: n_points, repeats, trials and eval_points must be >= 1, got "
                             f"{self.n_points}, {self.repeats}, {self.trials}, {self.eval_points}")
        if self.repeatability is not None and not self.repeatability >= 0:
            raise ValueError(f"CampaignConfig.repeatability must be >= 0 (m), got {self.repeatability}")
        if self.joint_noise_std is not None and (len(self.joint_noise_std) != 6 or
                                                 any(not (s >= 0) for s in self.joint_noise_std)):
            raise ValueError(f"CampaignConfig.joint_noise_std must be 6 values >= 0 (rad), got {self.joint_noise_std}")
        check_choice("CampaignConfig.true_errors", self.true_errors, ("fixed", "random"))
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

    def to_dict(self) -> dict:
        d = asdict(self)
        d["true_error_std"] = dict(self.true_error_std)
        return d

    def key(self) -> int:
        """Seed base of this configuration (excluding ``trials``, so more trials extend a run)."""
        d = self.to_dict()
        d.pop("trials")
        return derive_seed(d)
