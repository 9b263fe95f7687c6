"""Running the paper's analyses: conditions, caching, parallel execution and the report.

An *experiment* (one script in ``experiments/``) is a list of *conditions* -- simulated campaigns
or identifiability analyses -- a figure and the paper's claims it checks. This module runs
conditions (in parallel through joblib, or on a Dask cluster), caches every experiment's
results by a hash of its configuration, writes ``results.csv`` (long format), ``config.json``
and a PNG per experiment, and assembles ``REPORT.md``.

Seeds come from each condition's configuration, never from the order of execution, so any
``n_jobs`` and any backend give the same tables. Results are written to a temporary folder and
renamed into place, so an interrupted run never leaves a half-written result behind.

The cache key covers the experiment's name, its conditions, torchcal's version and a code
fingerprint (:func:`code_fingerprint`: the source of the library, its data files and the
experiment's script), so an edit to any of them recomputes. Timing columns (``wall_time_s``,
``fit_s``, ``seconds``, any name ending in ``_s``) are kept out of ``results.csv``, which then
depends on the code and the conditions only, and go to ``timings.csv`` (one row per condition).
``REPORT.md`` is rebuilt from what the output folder holds -- every experiment folder with a
valid ``config.json`` and ``results.csv`` -- and written atomically; it is removed before a result
folder is replaced, so an interrupted run never leaves a report of results no longer there.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import torch

from . import __version__
from .builders import dh_chain, load_robot
from .calibrate import build_model, calibrate, register
from .campaign import (DEFAULT_TRUE_ERROR_STD, Identification, campaign_plans, run_campaign, run_model_campaign,
                       run_nongeometric_campaign, run_robot_campaign)
from .design import design_blocks, draw_candidates, position_rows, select_from_blocks
from .disk_cache import platform_key
from .errors import check_choice
from .evaluate import evaluate
from .fleet import calibrate_fleet
from .identifiability import identifiability, identifiable_parameters
from .kinematics import random_configurations
from .measurement_setup import MeasurementSetup
from .measurements import joint_readings
from .model import CalibrationModel, as_model
from .plan import plan_poses
from .readers import read_measurements
from .readers.mukca import placements, select_placements
from .robots import puma560_params
from .scenario import CampaignConfig, load_scenario
from .thermal import ThermalGrowth
from .util import derive_seed

__all__ = ["Mode", "DesignCondition", "FixedPointCondition", "RealCalibrationCondition", "repository_root", "CampaignCondition", "RobotCampaignCondition", "NonGeometricCondition",
           "IdentifiabilityCondition", "Claim", "Experiment", "run_experiments",
           "load_experiments", "default_experiments_dir", "standard_scenario", "mean_of", "mean_value",
           "increasing", "code_fingerprint", "write_report", "OutputFolderError", "OutputNotAFolderError",
           "OutputNotWritableError"]

TIMING_COLUMNS = ("wall_time_s", "fit_s", "seconds")  # and any column whose name ends in "_s"


class OutputFolderError(ValueError):
    """The output folder (``out``, ``--out``) cannot hold the results."""


class OutputNotAFolderError(OutputFolderError, NotADirectoryError):
    """``out`` (or a folder above it) is a file."""


class OutputNotWritableError(OutputFolderError, PermissionError):
    """``out`` cannot be created or written to."""


@dataclass(frozen=True)
class Mode:
    """Quick or full: trials per condition and whether sweeps are thinned."""

    quick: bool = True
    trials: int | None = None

    @property
    def n_trials(self) -> int:
        return self.trials if self.trials is not None else (10 if self.quick else 100)


@dataclass(frozen=True)
class CampaignCondition:
    """One simulated campaign; ``labels`` become columns of the result rows."""

    labels: dict
    config: object  # CampaignConfig
    eq25: str = "z"

    def to_dict(self):
        return {"kind": "campaign", "labels": self.labels, "eq25": self.eq25, "config": self.config.to_dict()}

    def run(self):

        res = run_campaign(standard_scenario(self.eq25), self.config, progress=False)
        df = res.frame
        for k, v in {**self.labels, "eq25": self.eq25}.items():
            df[k] = v
        pred = res.prediction
        for k, v in {**self.labels, "eq25": self.eq25}.items():
            pred[k] = v
        df["wall_time_s"] = res.wall_time_s
        df["model_params"] = df.model.map({k: " ".join(v) for k, v in res.model_params.items()})
        return df, pred


@dataclass(frozen=True)
class RobotCampaignCondition:
    """A simulated campaign of any robot (:func:`torchcal.campaign.run_robot_campaign`), the
    robot given as a DH table so the condition stays plain data."""

    labels: dict
    dh_rows: tuple
    tool: tuple = (0.0, 0.0, 0.0)
    n_points: tuple = (32,)
    trials: int = 20
    repeatability: float = 5e-5
    seed: int = 0

    def to_dict(self):
        return {"kind": "robot_campaign", **{k: getattr(self, k) for k in
                                             ("labels", "dh_rows", "tool", "n_points", "trials", "repeatability", "seed")}}

    def run(self):

        chain = dh_chain([list(r) for r in self.dh_rows], tool=self.tool, name=self.labels.get("robot", "dh"))
        res = run_robot_campaign(chain, n_points=self.n_points, trials=self.trials, repeatability=self.repeatability,
                                 seed=self.seed)
        df = res.frame
        for k, v in self.labels.items():
            df[k] = v
        df["n_params"] = len(res.params)
        df["wall_time_s"] = res.wall_time_s
        return df, None


@dataclass(frozen=True)
class NonGeometricCondition:
    """Geometric + non-geometric truth, four identification models (see
    :func:`torchcal.campaign.run_nongeometric_campaign`)."""

    labels: dict
    n_points: tuple = (32, 56)
    trials: int = 10
    meas_region: str = "S2"
    eval_region: str = "E2"
    seed: int = 0

    def to_dict(self):
        return {"kind": "nongeometric", **{k: getattr(self, k) for k in
                                           ("labels", "n_points", "trials", "meas_region", "eval_region", "seed")}}

    def run(self):

        df = run_nongeometric_campaign(standard_scenario(), n_points=self.n_points, trials=self.trials,
                                       meas_region=self.meas_region, eval_region=self.eval_region, seed=self.seed)
        for k, v in self.labels.items():
            df[k] = v
        return df, None


@dataclass(frozen=True)
class ThermalCondition:
    """A robot warming up while it is measured (a configuration of :func:`torchcal.campaign.run_model_campaign`):
    the actual robot's links grow with the temperature (:class:`~torchcal.thermal.ThermalGrowth`, ``alpha`` 1/K),
    the measured poses follow a warm-up ``T_i = T_0 + dT (1 - exp(-3 i / (n - 1)))`` deg C, the evaluation poses
    sit at temperatures spread evenly over ``[T_0, T_0 + dT]``; the identification models are the identifiable
    geometric set without and with the thermal term. The robot is a DH table (plain data); its geometric errors
    are drawn once per condition from ``N(0, 0.5 mm / 0.05 deg)``."""

    labels: dict
    dh_rows: tuple
    tool: tuple = (0.0, 0.0, 0.0)
    delta_t: float = 5.0
    alpha: float = 23e-6
    n_points: int = 60
    eval_points: int = 64
    trials: int = 10
    repeatability: float = 5e-5
    joint_noise_deg: float = 0.002
    t0: float = 20.0
    seed: int = 0

    def to_dict(self):
        return {"kind": "thermal", **{k: getattr(self, k) for k in
                                      ("labels", "dh_rows", "tool", "delta_t", "alpha", "n_points", "eval_points",
                                       "trials", "repeatability", "joint_noise_deg", "t0", "seed")}}

    def run(self):
        chain = dh_chain([list(r) for r in self.dh_rows], tool=self.tool, name=self.labels.get("robot", "dh"))
        model = CalibrationModel(chain, MeasurementSetup("point"), (ThermalGrowth(chain, reference=self.t0),))
        g = torch.Generator().manual_seed(derive_seed(self.seed, "thermal truth"))
        std = torch.where(torch.tensor(chain.param_is_rotation, device="cpu"), DEFAULT_TRUE_ERROR_STD["angle"],
                          DEFAULT_TRUE_ERROR_STD["length"])
        geometry = torch.randn(chain.n_params, generator=g, dtype=torch.float64, device="cpu") * std
        x_true = model.vector({**dict(zip(chain.error_names, geometry.tolist())), "thermal.alpha": self.alpha})
        q = random_configurations(chain, self.n_points, torch.Generator().manual_seed(derive_seed(self.seed, "plan")))
        q_eval = random_configurations(chain, self.eval_points,
                                       torch.Generator().manual_seed(derive_seed(self.seed, "eval")))
        i = torch.arange(self.n_points, dtype=torch.float64, device="cpu")
        warm_up = self.t0 + self.delta_t * (1 - torch.exp(-3 * i / max(self.n_points - 1, 1)))
        spread = torch.linspace(self.t0, self.t0 + self.delta_t, self.eval_points, dtype=torch.float64, device="cpu")
        geometric = identifiable_parameters(chain, "position").kept
        res = run_model_campaign(
            model, x_true, q, q_eval, (Identification("geometric", geometric),
                                       Identification("geometric+thermal", geometric + ("thermal.alpha",))),
            trials=self.trials, joint_std=torch.full((chain.n_joints,), math.radians(self.joint_noise_deg),
                                                     dtype=torch.float64, device="cpu"),
            repeatability=self.repeatability, seed=self.seed, parts=("thermal", self.delta_t),
            context={"temperature": warm_up}, eval_context={"temperature": spread})
        return res.frame(model, **self.labels, delta_t_K=self.delta_t, alpha_true_per_K=self.alpha,
                         n_points=self.n_points), None


@dataclass(frozen=True)
class IdentifiabilityCondition:
    """The SVD analysis of one measurement plan at the nominal model."""

    labels: dict
    eq25: str = "z"
    data: str = "position"
    region: str = "S2"
    volume: str | None = "V1"
    n_points: int = 32
    seed: int = 0

    def to_dict(self):
        return {"kind": "identifiability", **{k: getattr(self, k) for k in
                                               ("labels", "eq25", "data", "region", "volume", "n_points", "seed")}}

    def run(self):
        import pandas as pd

        sc = standard_scenario(self.eq25)
        target = "flange" if self.data == "flange" else "tcp"
        cfg = CampaignConfig(meas_region=self.region, meas_volume=self.volume, n_points=self.n_points, seed=self.seed,
                             eval_regions=("E2",), models=("24",), target=target)
        plan, _ = campaign_plans(sc, cfg)
        rep = identifiability(sc.chain(target), plan.q, puma560_params(self.data),
                              data="pose" if self.data == "pose" else "position")
        d = rep.to_dict()
        row = {**self.labels, "eq25": self.eq25, "data": self.data, "region": self.region, "volume": self.volume or "",
               "n_points": self.n_points, "n_params": d["n_params"], "rank": d["rank"],
               "cond_unscaled": d["cond_unscaled"], "cond_scaled": d["cond_scaled"] if d["cond_scaled"] is not None else float("inf"),
               "cond_scaled_over_rank": d["cond_scaled_over_rank"],
               "weakest": " ".join(f"{w['name']}:{w['weight']:.3f}" for w in d["weakest"][:4]),
               "dependencies": "; ".join(" ~ ".join(g) for g in d["dependencies"]),
               "pruning": " ".join(f"-{s['removed']}({s['cond_scaled_after']:.3g})" for s in d["pruning"]),
               "kept": len(d["kept"]), **{k: v for k, v in d["indices"].items() if k != "L"}}
        return pd.DataFrame([row]), None


@dataclass(frozen=True)
class RealCalibrationCondition:
    """Calibrations of a real robot from a data file of the repository (``data/real``), each named
    model of :data:`torchcal.calibrate.MODELS`, scored on held-out data only.

    ``train`` is ``FORMAT:PATH`` relative to the repository root. With ``split`` a seeded random
    fraction of it trains (``n_train`` of those samples when given) and the rest is held out;
    ``evaluate`` names other files (``(spec, reregister)``), judged with no refit (or with the
    instrument frame re-registered). ``points`` keeps only those marker points of a marker body.
    Rows: ``model, n_params, n_train, seed, eval, reregistered, metric, value, unit`` (the unit also ends the
    metric's name: ``position_mean_mm``, ``rotation_max_deg``) and ``fit_s``.
    """

    labels: dict
    robot: str
    train: str
    models: tuple = ("registration", "offsets", "geometric", "physical")
    tip: str | None = None
    split: float | None = None
    n_train: int | None = None
    seed: int = 0
    evaluate: tuple = ()
    regularization: object = 0.0
    validation: str | None = None
    points: tuple | None = None

    def to_dict(self):
        return {"kind": "real_calibration", **{k: getattr(self, k) for k in (
            "labels", "robot", "train", "models", "tip", "split", "n_train", "seed", "evaluate", "regularization",
            "validation", "points")}}

    def _read(self, spec):

        fmt, _, path = spec.partition(":")
        data = _read_cached(f"{fmt}:{repository_root() / path}")
        if self.points is not None:
            pts = data.points[:, list(self.points)]
            data = replace(data, points=pts, kind="point" if pts.shape[1] == 1 else "markers",
                           point_std=None if data.point_std is None else data.point_std[:, list(self.points)])
        return data

    def run(self):
        import pandas as pd

        kind, _, path = self.robot.partition(":")
        chain = _robot_cached(f"{kind}:{repository_root() / path}", self.tip)
        data = self._read(self.train)
        held = {}
        if self.split is not None:
            perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(self.seed), device="cpu")
            cut = int(round(self.split * len(data)))
            train_idx = perm[:cut] if self.n_train is None else perm[:cut][:self.n_train]
            held["held-out"] = (data.subset(perm[cut:]), False)
            train = data.subset(train_idx)
        else:
            train = data if self.n_train is None else data.subset(list(range(self.n_train)))
        for spec, rereg in self.evaluate:
            key = f"{Path(spec.partition(':')[2]).parent.name}/{Path(spec).name}{'@register' if rereg else ''}"
            held[key] = (self._read(spec), rereg)
        validation = self._read(self.validation) if self.validation else None
        rows = []
        t0 = time.perf_counter()
        setup = register(chain, train)  # the closed-form registration every model starts from (deterministic)
        register_s = time.perf_counter() - t0
        for model in self.models:
            t0 = time.perf_counter()
            cal = calibrate(chain, train, model, regularization=self.regularization, validation=validation,
                            setup=setup)
            fit_s = time.perf_counter() - t0 + register_s  # as if the model registered on its own
            base = {**self.labels, "model": model, "n_params": len(cal.params), "n_train": len(train),
                    "seed": self.seed, "regularization_used": cal.regularization, "fit_s": fit_s,
                    "success": bool(cal.success)}
            for name, (d, rereg) in [("training", (train, False))] + list(held.items()):
                ev = evaluate(cal, d, reregister=rereg)
                summ = {k: v for k, v in ev.summary().items() if k.endswith(("_mm", "_deg"))}
                if d.kind == "markers":
                    summ["point1_rms_mm"] = float(ev.position_error[:, 0].pow(2).mean().sqrt()) * 1e3
                for metric, value in summ.items():
                    rows.append({**base, "eval": name, "reregistered": rereg, "metric": metric, "value": value,
                                 "unit": metric.rpartition("_")[2]})
        return pd.DataFrame(rows), None


@dataclass(frozen=True)
class FixedPointCondition:
    """Calibrations from data with no instrument (``mukca:`` unit folders of the repository: a ball in two
    sockets, :mod:`torchcal.fixed_points`), judged on placements not used for the fit.

    ``protocol``: ``"leave_one_out"`` (each placement held out in turn, trained on the others) or
    ``"train_on"`` (trained on the placements ``train_on``, judged on each of the others). ``exclude``
    drops placements before anything; ``robust`` is :func:`~torchcal.calibrate.calibrate`'s. With ``fleet``
    (more ``mukca:`` unit folders of the same robot) the first unit is calibrated in one batch with them
    (:func:`torchcal.fleet.calibrate_fleet`), with the shared prior when ``prior``. Rows: ``robot_unit, model,
    protocol, train, eval, stage`` (``nominal`` / ``calibrated``), ``n_params``, ``fit_s``, then ``metric``
    (``consistency_rms_mm``, ``distance_error_mm``, ``mean_abs_error_mm``), ``value``, ``unit`` (mm).
    """

    labels: dict
    robot: str
    tip: str
    unit: str
    models: tuple = ("offsets", "geometric", "physical")
    protocol: str = "leave_one_out"
    train_on: tuple = ()
    exclude: tuple = ()
    fleet: tuple = ()
    prior: bool = False
    robust: str | None = None

    def to_dict(self):
        return {"kind": "fixed_point", **{k: getattr(self, k) for k in (
            "labels", "robot", "tip", "unit", "models", "protocol", "train_on", "exclude", "fleet", "prior",
            "robust")}}

    def _read(self, spec):

        fmt, _, path = spec.partition(":")
        data = _read_cached(f"{fmt}:{repository_root() / path}")
        return select_placements(data, self.exclude, exclude=True) if self.exclude else data

    def _splits(self, data):

        names = placements(data)
        if self.protocol == "leave_one_out":
            return [(f"all but {p}", select_placements(data, p, exclude=True), [(p, select_placements(data, p))])
                    for p in names]
        held = [p for p in names if p not in self.train_on]
        return [("+".join(self.train_on), select_placements(data, self.train_on),
                 [(p, select_placements(data, p)) for p in held])]

    def _fit(self, chain, train, model, others):

        if not self.fleet:
            return calibrate(chain, train, model, check_readings=False, robust=self.robust)
        return calibrate_fleet(chain, [train, *others], model, prior=self.prior).units[0]

    def run(self):
        import pandas as pd

        kind, _, path = self.robot.partition(":")
        chain = _robot_cached(f"{kind}:{repository_root() / path}", self.tip)
        data = self._read(self.unit)
        others = [_read_cached(f"{f.partition(':')[0]}:{repository_root() / f.partition(':')[2]}") for f in self.fleet]
        rows = []
        unit = Path(self.unit.partition(":")[2]).name
        splits = self._splits(data)
        for model in self.models:
            t0 = time.perf_counter()
            if not self.fleet and self.robust is None:  # every split's fit in one batch (each its own reduction)
                cals = calibrate_fleet(chain, [train for _, train, _ in splits], model).units
            else:
                cals = [self._fit(chain, train, model, others) for _, train, _ in splits]
            fit_s = (time.perf_counter() - t0) / len(splits)
            for (train_name, train, held), cal in zip(splits, cals):
                base = {**self.labels, "robot_unit": unit, "model": model, "protocol": self.protocol, "train": train_name,
                        "fleet": "+".join(Path(f.partition(":")[2]).name for f in self.fleet), "prior": self.prior,
                        "robust": self.robust or "none", "n_params": len(cal.params), "fit_s": fit_s,
                        "success": bool(cal.success)}
                nominal = replace(cal, x=torch.zeros_like(cal.x))
                for eval_name, d in held:
                    for stage, c in (("nominal", nominal), ("calibrated", cal)):
                        summ = evaluate(c, d).summary()
                        for metric, key in (("consistency_rms_mm", "consistency_rms_mm"),
                                            ("distance_error_mm", "distance_error_mm"),
                                            ("mean_abs_error_mm", "position_mean_mm")):
                            rows.append({**base, "eval": eval_name, "stage": stage, "metric": metric,
                                         "value": summ[key], "unit": "mm"})
        return pd.DataFrame(rows), None


@dataclass(frozen=True)
class DesignCondition:
    """Designed vs random pose selections, scored on held-out poses (plain data, picklable).

    ``study="puma"``: the standard simulated PUMA: ``n_candidates`` poses uniform inside the
    ``region`` box (reached by the pose policy), ``eval_points`` held-out poses on the ``eval_region``
    box; every design (each criterion, and ``n_random`` random subsets) is an identification of one
    :func:`~torchcal.campaign.run_model_campaign` per K: measured ``trials`` times (the scenario's joint
    noise, R = ``repeatability``; the same draws for every design) and identified in one batch
    (27-parameter identifiable set, ``scaling="jac"``). ``"test"`` designs for the held-out poses.

    ``study="real"``: candidates = the joint readings of a seeded random half of ``data`` (the
    repository's file), designed on the nominal model only (instrument frame = identity, the file's
    nominal probe frame: no measurement is used), calibrated (:func:`~torchcal.calibrate.calibrate`,
    ``model``) on exactly the selected measured rows and evaluated on the other half. ``"test"`` uses
    the candidate half as test poses; ``design_models`` lists the models designed for.

    Rows: ``study, design (criterion or "random"), design_model, k, rep, trial, metric, value, unit``
    (+ ``criterion_value``, ``select_s``, ``fit_s``); metrics ``mean_mm`` / ``max_mm`` of the
    held-out position error.
    """

    labels: dict
    study: str = "puma"
    ks: tuple = (15, 20, 30, 45, 60)
    criteria: tuple = ("d", "o4", "cond", "test")
    n_random: int = 5
    trials: int = 10
    n_candidates: int = 500
    region: str = "S2"
    eval_region: str = "E2"
    eval_points: int = 64
    repeatability: float = 5e-5
    seed: int = 0
    robot: str = "dh:data/real/ipa_ur10/ur10_cb3_dh.json"
    data: str = "ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv"
    model: str = "geometric"
    design_models: tuple = ("geometric",)

    def to_dict(self):
        return {"kind": "design", **{k: getattr(self, k) for k in (
            "labels", "study", "ks", "criteria", "n_random", "trials", "n_candidates", "region", "eval_region",
            "eval_points", "repeatability", "seed", "robot", "data", "model", "design_models")}}

    def run(self):
        check_choice("study", self.study, ("puma", "real"))
        df = self._run_puma() if self.study == "puma" else self._run_real()
        for k, v in self.labels.items():
            df[k] = v
        return df, None

    # -- simulated PUMA ----------------------------------------------------------------------
    def _run_puma(self):
        import pandas as pd

        sc = load_scenario()
        chain = sc.chain()
        truth = sc.true_error_vector(chain)
        js = torch.tensor(sc.joint_noise_std, dtype=torch.float64, device="cpu")
        cand = draw_candidates(chain, self.n_candidates, derive_seed(self.seed, "design", "candidates"),
                               sc.measurement_box(self.region), inside=True)
        qe = plan_poses(chain, sc.evaluation_box(self.eval_region), self.eval_points,
                        seed=derive_seed(self.seed, "design", "eval")).q
        params = identifiable_parameters(chain).kept
        Js, _, scale = design_blocks(chain, cand, params)
        Tb = design_blocks(chain, qe, params, scale=scale)[0]
        model = as_model(chain)  # the chain's end point, measured in its base frame
        rows = []
        for k in self.ks:
            designs = []  # (name, rep, indices, value, seconds)
            for c in self.criteria:
                d = select_from_blocks(Js, k, criterion=c, test_blocks=Tb if c == "test" else None, params=params,
                                       seed=self.seed, n_random=8)
                designs.append((c, 0, list(d.indices), d.value, d.seconds))
            g = torch.Generator().manual_seed(derive_seed(self.seed, "design", "random", k))
            for r in range(self.n_random):
                chosen = torch.randperm(cand.shape[0], generator=g, device="cpu")[:k].tolist()
                designs.append(("random", r, chosen, float("nan"), 0.0))
            # every design measured with the same draws per trial (common random numbers), identified in one batch
            res = run_model_campaign(model, truth, cand, qe,
                                     [Identification(f"{name}:{rep}", params, poses=tuple(idx))
                                      for name, rep, idx, _, _ in designs],
                                     trials=self.trials, joint_std=js, repeatability=self.repeatability,
                                     seed=self.seed, parts=("design", k))
            status = res.status.tolist()
            for j, (name, rep, _, val, sec) in enumerate(designs):
                for t in range(self.trials):
                    base = {"study": "puma", "design": name, "design_model": str(len(params)), "k": k, "rep": rep,
                            "trial": t, "criterion_value": val, "select_s": sec, "fit_s": res.fit_s,
                            "status": status[t][j]}
                    rows.append({**base, "metric": "mean_mm", "value": float(res.after[t, j].mean()), "unit": "mm"})
                    rows.append({**base, "metric": "max_mm", "value": float(res.after[t, j].max()), "unit": "mm"})
        return pd.DataFrame(rows)

    # -- real data ---------------------------------------------------------------------------
    def _run_real(self):
        import pandas as pd

        root = repository_root()
        kind, _, path = self.robot.partition(":")
        chain = load_robot(f"{kind}:{root / path}", with_tool=False)
        fmt, _, dpath = self.data.partition(":")
        data = read_measurements(f"{fmt}:{root / dpath}")
        perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(self.seed), device="cpu")
        half = len(data) // 2
        cand, held = data.subset(perm[:half]), data.subset(perm[half:])
        qc = joint_readings(chain, cand)
        # nominal setup: no measurement used (rotation weight from the file's noise figures, as register does)
        reg = register(chain, cand, qc)
        if cand.kind == "pose":
            tool = cand.tool_nominal if cand.tool_nominal is not None else torch.eye(4, dtype=torch.float64,
                                                                                     device="cpu")
            setup = MeasurementSetup("pose", torch.eye(4, dtype=torch.float64, device="cpu"), tool,
                                     rotation_weight=reg.rotation_weight)
        else:
            setup = reg
        rows = []
        for dm in self.design_models:
            m = build_model(chain, setup, dm)
            params = identifiable_parameters(m).kept
            Js, _, _ = design_blocks(m, qc, params)
            Tb = position_rows(m, Js)
            for k in self.ks:
                for c in self.criteria:
                    d = select_from_blocks(Js, k, criterion=c, test_blocks=Tb if c == "test" else None,
                                           params=params, seed=self.seed, n_random=8)
                    rows += self._score(chain, cand, held, list(d.indices), c, dm, k, 0, d.value, d.seconds)
        for k in self.ks:
            for r in range(self.n_random):
                idx = torch.randperm(half, generator=torch.Generator().manual_seed(r), device="cpu")[:k].tolist()
                rows += self._score(chain, cand, held, idx, "random", "-", k, r, float("nan"), 0.0)
        return pd.DataFrame(rows)

    def _score(self, chain, cand, held, idx, name, dm, k, rep, val, sec):
        t0 = time.perf_counter()
        cal = calibrate(chain, cand.subset(idx), self.model)
        fit_s = time.perf_counter() - t0
        s = evaluate(cal, held).summary()
        base = {"study": "real", "design": name, "design_model": dm, "k": k, "rep": rep, "trial": 0,
                "criterion_value": val, "select_s": sec, "fit_s": fit_s, "status": int(cal.success),
                "n_params": len(cal.params)}
        return [{**base, "metric": "mean_mm", "value": s["position_mean_mm"], "unit": "mm"},
                {**base, "metric": "max_mm", "value": s["position_max_mm"], "unit": "mm"}]


def _file_stamp(spec: str) -> tuple:
    """``(size, mtime_ns)`` of the file a ``FORMAT:PATH`` spec names -- of every file below it for a folder
    (a ``mukca:`` unit), whose own mtime does not change when a file inside is edited -- (``()`` when it cannot
    be read): part of the per-process caches' keys, so an edited file is read again."""
    path = Path(spec.partition(":")[2])
    try:
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
        return tuple((str(f), st.st_size, st.st_mtime_ns) for f, st in ((f, os.stat(f)) for f in files))
    except OSError:
        return ()


@lru_cache(maxsize=32)
def _read_stamped(spec: str, stamp: tuple):

    return read_measurements(spec)


def _read_cached(spec: str):
    """:func:`~torchcal.readers.read_measurements` of ``spec`` (absolute ``FORMAT:PATH``), read once per
    process and file version: the conditions of an experiment read the same files again and again.
    The :class:`~torchcal.measurements.Measurements` is frozen; nothing downstream writes into its tensors."""
    return _read_stamped(spec, _file_stamp(spec))


@lru_cache(maxsize=16)
def _robot_stamped(spec: str, tip: str | None, stamp: tuple):

    return load_robot(spec, tip=tip, with_tool=False)


def _robot_cached(spec: str, tip: str | None):
    """``load_robot(spec, tip=tip, with_tool=False)``, built once per process and file version (a URDF
    parse costs seconds); the chain is shared by the conditions, which only read it."""
    return _robot_stamped(spec, tip, _file_stamp(spec))


def repository_root() -> Path:
    """The repository checkout (the folder holding ``experiments/`` and ``data/``)."""
    return default_experiments_dir().parent


@dataclass(frozen=True)
class Claim:
    """One line of the report: the paper's statement, torchcal's figure, and the verdict."""

    claim: str
    paper: str
    torchcal: str
    agrees: bool | None  # None: not comparable
    reason: str = ""


@dataclass(frozen=True)
class Experiment:
    """An analysis of the paper: ``conditions(mode)``, ``figure(frame)`` and ``claims(frame)``."""

    name: str
    title: str
    conditions: Callable[[Mode], Sequence]
    figure: Callable | None = None
    claims: Callable | None = None
    notes: str = ""


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


@lru_cache(maxsize=None)
def _library_fingerprint() -> str:
    """sha256 over the source of every ``torchcal/*.py`` and every file of ``torchcal/data/``
    (names and bytes, in sorted order); computed once per process."""
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256()
    files = sorted(pkg.glob("*.py")) + sorted(f for f in (pkg / "data").glob("*") if f.is_file())
    for f in files:
        h.update(f.relative_to(pkg).as_posix().encode() + b"\0")
        h.update(f.read_bytes() + b"\0")
    return h.hexdigest()


@lru_cache(maxsize=256)
def _digest(path: str, stamp: tuple) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return "missing"


def _file_digest(path: str) -> str:
    """sha256 of one source file, read again only when its size or mtime changes (an edited
    script in a long session recomputes); ``"missing"`` if it cannot be read."""
    try:
        st = os.stat(path)
    except OSError:
        return "missing"
    return _digest(path, (st.st_size, st.st_mtime_ns))


def _source_file(f) -> str | None:
    """Absolute path of the file defining function ``f``, or None (a builtin, no source)."""
    try:
        src = inspect.getsourcefile(f) if f is not None else None
    except TypeError:
        src = None
    return str(Path(src).resolve()) if src else None


def _experiment_sources(experiment: Experiment) -> list[str]:
    """The source files defining ``experiment``'s conditions, figure and claims (its script)."""
    files = {_source_file(f) for f in (experiment.conditions, experiment.figure, experiment.claims)}
    return sorted(f for f in files if f)


def code_fingerprint(experiment: Experiment) -> str:
    """sha256 (hex) over torchcal's sources and data files and ``experiment``'s script: part of the
    cache key, so an edit to the library, the scenario file or the script recomputes."""
    h = hashlib.sha256(_library_fingerprint().encode())
    for f in _experiment_sources(experiment):
        h.update(f.encode() + b"\0" + _file_digest(f).encode())
    return h.hexdigest()


def _timing_columns(frame) -> list[str]:
    """Columns of ``frame`` that hold run times (differ on every run)."""
    return [c for c in frame.columns if isinstance(c, str) and (c in TIMING_COLUMNS or c.endswith("_s"))]


def _check_out(out) -> Path:
    """``out`` as a Path, created if missing; :class:`OutputFolderError` (a ValueError) unless it
    is a folder this process can write to."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputNotAFolderError(f"out (--out) {str(out)!r}: is a file; give a folder for the results")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as err:
        raise OutputNotAFolderError(f"out (--out) {str(out)!r}: a part of the path is a file, not a folder "
                                    f"({err.filename}); give a folder for the results") from err
    except OSError as err:
        raise OutputNotWritableError(f"out (--out) {str(out)!r}: cannot create the folder ({err.strerror}); "
                                     "give a folder you can write to") from err
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise OutputNotWritableError(f"out (--out) {str(out)!r}: the folder is not writable ({err.strerror}); "
                                     "give a folder you can write to") from err
    return out


def default_experiments_dir() -> Path:
    """``experiments/`` of the repository checkout (next to the ``torchcal`` package), or of the cwd."""
    here = Path(__file__).resolve().parents[1] / "experiments"
    return here if here.is_dir() else Path.cwd() / "experiments"


def load_experiments(directory: str | Path | None = None, only: Sequence[str] | None = None) -> list[Experiment]:
    """Import every ``experiments/*.py`` that defines ``EXPERIMENT``; ``only`` filters by name."""
    d = Path(directory) if directory is not None else default_experiments_dir()
    if not d.is_dir():
        raise FileNotFoundError(f"no experiments folder at {d}; run from the repository checkout or pass --experiments")
    exps = []
    for f in sorted(d.glob("*.py")):
        if f.name.startswith("_"):
            continue
        spec = importlib.util.spec_from_file_location(f"torchcal_experiment_{f.stem}", f)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        if hasattr(mod, "EXPERIMENT"):
            exps.append(mod.EXPERIMENT)
    names = [e.name for e in exps]
    if only:
        unknown = [o for o in only if o not in names]
        if unknown:
            raise ValueError(f"unknown experiment(s) {unknown}; available: {names}")
        exps = [e for e in exps if e.name in only]
    return exps


def _run_condition(cond):
    """``(frame, prediction or None, seconds)`` of one condition."""
    t0 = time.perf_counter()
    frame, pred = cond.run()
    return frame, pred, time.perf_counter() - t0


@lru_cache(maxsize=4)
def standard_scenario(eq25: str = "z"):
    """The shipped standard scenario, one object per process and reading (its plan and scaling
    caches then serve every condition that runs in this process)."""

    return load_scenario(eq25=eq25)


def increasing(values, min_rank_correlation: float = 0.8) -> bool:
    """A trend test for a sweep: the last value exceeds the first and the Spearman rank correlation
    with the sweep order is at least ``min_rank_correlation`` (robust to Monte Carlo jitter
    between neighbours, unlike a strict monotonicity check)."""
    v = list(values)
    n = len(v)
    if n < 2:
        return False
    ranks = [sorted(v).index(x) for x in v]
    mean = (n - 1) / 2
    num = sum((i - mean) * (r - mean) for i, r in enumerate(ranks))
    den = sum((i - mean) ** 2 for i in range(n))
    return v[-1] > v[0] and num / den >= min_rank_correlation


def _rows_where(frame, metric: str, where: dict):
    d = frame[frame.metric == metric]
    for k, v in where.items():
        d = d[d[k] == v]
    if d.empty:
        raise ValueError(f"no rows for metric={metric!r} and {where}")
    return d


def mean_value(frame, metric: str = "position_mean_mm", **where) -> float:
    """Mean of ``value`` over the rows with ``metric`` and the given column values (real-data frames,
    whose units are in the metric names)."""
    return float(_rows_where(frame, metric, where).value.mean())


def mean_of(frame, metric: str = "after_mean", **where) -> float:
    """:func:`mean_value` with a campaign's default metric (``after_mean``, mm)."""
    return mean_value(frame, metric, **where)


def _stream(conditions, n_jobs, backend, scheduler):
    """The outputs of :func:`_run_condition` for ``conditions``, in their order, as they finish: one
    process (``n_jobs == 1``), a loky pool of ``n_jobs`` workers (``-1``: every core), or a Dask cluster
    (which returns all at the end)."""
    from joblib import Parallel, delayed, parallel_backend

    if not conditions:
        return
    if backend == "dask":
        from distributed import Client

        client = Client(scheduler) if scheduler else Client(processes=False, dashboard_address=None)
        try:
            with parallel_backend("dask"):
                out = Parallel(n_jobs=-1)(delayed(_run_condition)(c) for c in conditions)
        finally:
            client.close()
        yield from out
        return
    if n_jobs == 1 or len(conditions) == 1 or (os.cpu_count() or 1) == 1:  # a pool would only cost its start
        for c in conditions:
            yield _run_condition(c)
        return
    yield from Parallel(n_jobs=n_jobs, return_as="generator")(delayed(_run_condition)(c) for c in conditions)


def _read_results(path: Path):
    """``results.csv`` as written by :func:`run_experiments`."""
    import pandas as pd

    return pd.read_csv(path, dtype={"model": str, "meas_volume": str}, keep_default_na=False, na_values=[""])


def _timings_table(conds, outs, timing_cols):
    """``timings.csv``: one row per condition -- index, labels, result rows, run time (s) and the
    sum of each timing column over the condition's rows."""
    import pandas as pd

    rows = []
    for i, (c, (f, _, sec)) in enumerate(zip(conds, outs)):
        row = {"condition": i, "labels": json.dumps(getattr(c, "labels", {}), sort_keys=True, default=str),
               "rows": len(f), "condition_s": sec}
        for col in timing_cols:
            row[col] = float(f[col].sum()) if col in f.columns else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def _with_timings(frame, folder: Path, columns):
    """A cached ``results.csv`` frame with its timing columns restored from ``timings.csv``: per
    condition, the column's sum over the condition's rows divided by their number (exact for a
    per-condition value such as ``wall_time_s``, the mean for per-row ones such as ``fit_s``).
    Unchanged where ``timings.csv`` is missing or does not match."""
    import numpy as np
    import pandas as pd

    try:
        t = pd.read_csv(folder / "timings.csv")
    except (OSError, ValueError):
        return frame
    cols = [c for c in t.columns if c not in ("condition", "labels", "rows", "condition_s")]
    if "rows" not in t.columns or int(t.rows.sum()) != len(frame) or not cols:
        return frame
    frame = frame.copy()
    n = t.rows.to_numpy()
    for c in cols:
        frame[c] = np.repeat(t[c].to_numpy() / np.maximum(n, 1), n)
    if columns and set(columns) == set(frame.columns):
        frame = frame[list(columns)]
    return frame


def _replace_folder(tmp: Path, final: Path, report: Path) -> None:
    """Move the finished ``tmp`` folder to ``final``; ``REPORT.md`` goes first, so no report of
    the old results outlives them."""
    report.unlink(missing_ok=True)
    old = None
    if final.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{final.name}-old-", dir=final.parent))
        os.replace(final, old / final.name)
    try:
        os.replace(tmp, final)
    except BaseException:
        if old is not None and not final.exists():  # put the old results back
            os.replace(old / final.name, final)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def run_experiments(experiments: Sequence[Experiment], out: str | Path = "results", *, mode: Mode = Mode(),
                    n_jobs: int = 1, backend: str = "loky", scheduler: str | None = None, force: bool = False,
                    progress: bool | None = None) -> dict:
    """Run (or load from cache) every experiment; write results, figures and ``REPORT.md``.

    ``out`` must be a folder (created if missing) this process can write to; otherwise
    :class:`OutputFolderError` (a ValueError) is raised before anything is computed. Each
    experiment's folder holds ``results.csv`` (without timing columns), ``timings.csv``,
    ``config.json`` and, where it has one, ``figure.png``; ``REPORT.md`` covers every experiment
    folder in ``out``, not only those of this call.

    Returns ``{name: {"frame": DataFrame, "claims": [Claim], "seconds": float, "cached": bool}}``;
    ``frame`` keeps the timing columns (on a cache hit restored from ``timings.csv``, see
    :func:`_with_timings`).
    """
    import sys

    import pandas as pd
    from tqdm.auto import tqdm


    check_choice("backend", backend, ("loky", "dask"))
    out = _check_out(out)
    report = out / "REPORT.md"
    plans = []
    for e in experiments:
        conds = list(e.conditions(mode))
        key = _hash({"experiment": e.name, "version": __version__, "code": code_fingerprint(e),
                     "platform": platform_key(),  # another CPU capability moves the last digits: recompute
                     "conditions": [c.to_dict() for c in conds]})
        cached = False
        if (out / e.name / "config.json").is_file() and (out / e.name / "results.csv").is_file():
            try:
                cached = json.loads((out / e.name / "config.json").read_text()).get("hash") == key
            except (OSError, ValueError, AttributeError):
                cached = False
        plans.append((e, conds, key, cached and not force))
    # progress: on a terminal one tqdm line per experiment (its conditions, the time so far); elsewhere
    # (a log, CI) one plain line per finished experiment on stderr; progress=False: silent
    tty = sys.stderr.isatty() if progress is None else bool(progress)
    lines = progress is None and not tty
    results = {}
    t_start = time.perf_counter()
    # every condition still to run, of every experiment, in one stream: with n_jobs > 1 the pool works
    # ahead on the next experiments while this process writes an experiment's tables and figure
    stream = _stream([c for _, conds, _, skip in plans if not skip for c in conds], n_jobs, backend, scheduler)
    for i, (e, conds, key, skip) in enumerate(plans):
        t0 = time.perf_counter()
        tag = f"[{i + 1}/{len(plans)}] {e.name}"
        bar = tqdm(total=0 if skip else len(conds), desc=tag, disable=not tty, leave=True)
        if lines and not skip:
            print(f"{tag}: running {len(conds)} condition(s)", file=sys.stderr, flush=True)
        if skip:
            cfg = json.loads((out / e.name / "config.json").read_text())
            frame = _with_timings(_read_results(out / e.name / "results.csv"), out / e.name, cfg.get("columns"))
            pred_path = out / e.name / "prediction.csv"
            pred = pd.read_csv(pred_path) if pred_path.is_file() else None
        else:
            outs = []
            for _ in conds:
                outs.append(next(stream))
                bar.update(1)
            frame = pd.concat([f for f, _, _ in outs], ignore_index=True)
            preds = [p for _, p, _ in outs if p is not None]
            pred = pd.concat(preds, ignore_index=True) if preds else None
            timing = _timing_columns(frame)
            tmp = Path(tempfile.mkdtemp(prefix=f".{e.name}-", dir=out))
            try:
                frame.drop(columns=timing).to_csv(tmp / "results.csv", index=False)
                _timings_table(conds, outs, timing).to_csv(tmp / "timings.csv", index=False)
                if pred is not None:
                    pred.drop(columns=_timing_columns(pred)).to_csv(tmp / "prediction.csv", index=False)
                if e.figure is not None:
                    fig = e.figure(frame)
                    fig.savefig(tmp / "figure.png", dpi=130)
                    import matplotlib.pyplot as plt

                    plt.close(fig)
                (tmp / "config.json").write_text(json.dumps(
                    {"hash": key, "experiment": e.name, "title": e.title,
                     "mode": {"quick": mode.quick, "trials": mode.n_trials}, "torchcal": __version__,
                     "code": code_fingerprint(e), "script": _source_file(e.conditions),
                     "columns": list(frame.columns), "conditions": [c.to_dict() for c in conds],
                     "seconds": time.perf_counter() - t0}, indent=1, default=str))
                _replace_folder(tmp, out / e.name, report)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        bar.close()
        if lines:
            what = "cached" if skip else f"{len(conds)} condition(s)"
            print(f"{tag}: {what} in {time.perf_counter() - t0:.1f} s ({time.perf_counter() - t_start:.1f} s so far)",
                  file=sys.stderr, flush=True)
        claims = list(e.claims(frame)) if e.claims is not None else []
        results[e.name] = {"frame": frame, "prediction": pred, "claims": claims,
                           "seconds": time.perf_counter() - t0, "cached": skip, "title": e.title, "notes": e.notes}
    write_report(out, experiments, results)
    return results


def _load_experiment(script, name: str) -> tuple[Experiment | None, str]:
    """The ``EXPERIMENT`` named ``name`` of the script at path ``script``, or None and why not."""
    if not script or not Path(script).is_file():
        return None, f"its script {script!r} is not there"
    try:
        spec = importlib.util.spec_from_file_location(f"torchcal_experiment_{Path(script).stem}", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except Exception as err:  # any error of a foreign script: report it, keep the other experiments
        return None, f"its script {script} failed to load ({type(err).__name__}: {err})"
    exp = getattr(mod, "EXPERIMENT", None)
    if not isinstance(exp, Experiment) or exp.name != name:
        return None, f"its script {script} defines no EXPERIMENT named {name!r}"
    return exp, ""


def _scan(out: Path, known: dict, ran: dict) -> list[dict]:
    """The experiment folders of ``out`` with a valid ``config.json`` and ``results.csv``, sorted
    by name, each with its claims (from this run, or recomputed from ``results.csv``)."""
    entries = []
    for d in sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            cfg = json.loads((d / "config.json").read_text())
            frame = _read_results(d / "results.csv")
        except (OSError, ValueError):  # missing or unreadable: not a result folder
            continue
        if not isinstance(cfg, dict) or cfg.get("experiment") != d.name or not isinstance(cfg.get("mode"), dict):
            continue
        entry = {"name": d.name, "title": cfg.get("title", d.name), "mode": cfg["mode"], "rows": len(frame),
                 "seconds": cfg.get("seconds"), "claims": [], "why_no_claims": "", "notes": ""}
        if d.name in ran:
            r = ran[d.name]
            entry.update(claims=r["claims"], notes=r["notes"], cached=r["cached"], seconds=r["seconds"])
        else:
            exp = known.get(d.name)
            why = ""
            if exp is None:
                exp, why = _load_experiment(cfg.get("script"), d.name)
            if exp is not None:
                entry["notes"] = exp.notes
                if exp.claims is not None:
                    try:
                        entry["claims"] = list(exp.claims(frame))
                    except Exception as err:  # a claims function of a foreign or older folder
                        why = f"its claims could not be computed from results.csv ({type(err).__name__}: {err})"
            entry["why_no_claims"] = why
        entries.append(entry)
    return entries


def _mode_text(m: dict) -> str:
    return f"{'quick' if m.get('quick', True) else 'full'}, {m.get('trials', '?')} Monte Carlo trials per condition"


def write_report(out: str | Path, experiments: Sequence[Experiment] = (), ran: dict | None = None) -> Path:
    """Write ``out/REPORT.md`` atomically from what ``out`` holds: every claim of the paper against
    torchcal's figure, then each experiment with its own mode and trial count.

    Args:
        out: the output folder of :func:`run_experiments`.
        experiments: experiments whose claims functions recompute the claims of their folders
            (others are loaded from the script recorded in their ``config.json``).
        ran: the result dict of :func:`run_experiments` for the experiments of this run (their
            claims and run times are taken from it).

    Returns:
        The path of ``REPORT.md``.
    """
    out = Path(out)
    ran = ran or {}
    entries = _scan(out, {e.name: e for e in experiments}, ran)
    modes = {json.dumps(e["mode"], sort_keys=True) for e in entries}
    mode_line = (f"Mode: {_mode_text(entries[0]['mode'])}." if len(modes) == 1
                 else "Mode: differs between experiments (see each).")
    lines = ["# torchcal reproduction of Motta & McMaster", "",
             f"{mode_line} Accuracy is the mean TCP position error over the evaluation points (mm), "
             "averaged over trials.", "",
             "| claim | paper | torchcal | verdict | why |", "|---|---|---|---|---|"]
    for en in entries:
        for c in en["claims"]:
            verdict = "agrees" if c.agrees else ("differs" if c.agrees is not None else "n/a")
            lines.append(f"| {c.claim} | {c.paper} | {c.torchcal} | {verdict} | {c.reason} |")
    lines += [""]
    for en in entries:
        name = en["name"]
        if name in ran:
            how = "from cache" if en["cached"] else f"ran in {en['seconds']:.1f} s"
        else:
            sec = en["seconds"]
            how = "from an earlier run" + (f" ({sec:.1f} s)" if isinstance(sec, (int, float)) else "")
        figure = f"![{name}]({name}/figure.png)" if (out / name / "figure.png").is_file() else ""
        lines += [f"## {en['title']} (`{name}`)", "", f"Mode: {_mode_text(en['mode'])}.", "", figure, "",
                  en["notes"], ""]
        if en["why_no_claims"]:
            lines += [f"Claims not recomputed: {en['why_no_claims']}.", ""]
        lines += [f"Results: `{name}/results.csv` ({en['rows']} rows), {how}.", ""]
    path = out / "REPORT.md"
    fd, tmp = tempfile.mkstemp(prefix=".REPORT-", suffix=".md", dir=out)
    try:
        with os.fdopen(fd, "w") as f:
            f.write("\n".join(lines) + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
