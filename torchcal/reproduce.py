"""Running the paper's analyses: conditions, caching, parallel execution and the report.

An *experiment* (one script in ``experiments/``) is a list of *conditions* -- simulated campaigns
or identifiability analyses -- a figure and the paper's claims it checks. This module runs
conditions (in parallel through joblib, or on a Dask cluster), caches every experiment's
results by a hash of its configuration, writes ``results.csv`` (long format), ``config.json``
and a PNG per experiment, and assembles ``REPORT.md``.

Seeds come from each condition's configuration, never from the order of execution, so any
``n_jobs`` and any backend give the same tables. Results are written to a temporary folder and
renamed into place, so an interrupted run never leaves a half-written result behind.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from .errors import check_choice

__all__ = ["Mode", "CampaignCondition", "RobotCampaignCondition", "NonGeometricCondition",
           "IdentifiabilityCondition", "Claim", "Experiment", "run_experiments",
           "load_experiments", "default_experiments_dir", "standard_scenario", "mean_of",
           "increasing"]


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
        from .campaign import run_campaign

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
        from .builders import dh_chain
        from .campaign import run_robot_campaign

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
        from .campaign import run_nongeometric_campaign

        df = run_nongeometric_campaign(standard_scenario(), n_points=self.n_points, trials=self.trials,
                                       meas_region=self.meas_region, eval_region=self.eval_region, seed=self.seed)
        for k, v in self.labels.items():
            df[k] = v
        return df, None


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

        from .campaign import campaign_plans
        from .identifiability import identifiability
        from .robots import puma560_params
        from .scenario import CampaignConfig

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
               "cond_unscaled": d["cond_unscaled"], "cond_scaled": d["cond_scaled"],
               "weakest": " ".join(f"{w['name']}:{w['weight']:.3f}" for w in d["weakest"][:4]),
               "dependencies": "; ".join(" ~ ".join(g) for g in d["dependencies"]),
               "pruning": " ".join(f"-{s['removed']}({s['cond_scaled_after']:.3g})" for s in d["pruning"]),
               "kept": len(d["kept"]), **{k: v for k, v in d["indices"].items() if k != "L"}}
        return pd.DataFrame([row]), None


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
    return cond.run()


@lru_cache(maxsize=4)
def standard_scenario(eq25: str = "z"):
    """The shipped standard scenario, one object per process and reading (its plan and scaling
    caches then serve every condition that runs in this process)."""
    from .scenario import load_scenario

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


def mean_of(frame, metric: str = "after_mean", **where) -> float:
    """Mean of ``value_mm`` over the rows with ``metric`` and the given column values."""
    d = frame[frame.metric == metric]
    for k, v in where.items():
        d = d[d[k] == v]
    if d.empty:
        raise ValueError(f"no rows for metric={metric!r} and {where}")
    return float(d.value_mm.mean())


def _map(conditions, n_jobs, backend, scheduler, callback):
    from joblib import Parallel, delayed, parallel_backend

    if backend == "dask":
        from distributed import Client

        client = Client(scheduler) if scheduler else Client(processes=False, dashboard_address=None)
        try:
            with parallel_backend("dask"):
                out = Parallel(n_jobs=-1)(delayed(_run_condition)(c) for c in conditions)
        finally:
            client.close()
        for _ in out:
            callback()
        return out
    if n_jobs == 1:
        out = []
        for c in conditions:
            out.append(_run_condition(c))
            callback()
        return out
    out = []
    for r in Parallel(n_jobs=n_jobs, return_as="generator")(delayed(_run_condition)(c) for c in conditions):
        out.append(r)
        callback()
    return out


def run_experiments(experiments: Sequence[Experiment], out: str | Path = "results", *, mode: Mode = Mode(),
                    n_jobs: int = 1, backend: str = "loky", scheduler: str | None = None, force: bool = False,
                    progress: bool | None = None) -> dict:
    """Run (or load from cache) every experiment; write results, figures and ``REPORT.md``.

    Returns ``{name: {"frame": DataFrame, "claims": [Claim], "seconds": float, "cached": bool}}``.
    """
    import sys

    import pandas as pd
    from tqdm.auto import tqdm

    from . import __version__

    check_choice("backend", backend, ("loky", "dask"))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plans = []
    for e in experiments:
        conds = list(e.conditions(mode))
        key = _hash({"experiment": e.name, "version": __version__, "conditions": [c.to_dict() for c in conds]})
        cached = (out / e.name / "config.json").is_file() and (out / e.name / "results.csv").is_file() and \
            json.loads((out / e.name / "config.json").read_text()).get("hash") == key
        plans.append((e, conds, key, cached and not force))
    todo = sum(len(c) for _, c, _, skip in plans if not skip)
    bar = tqdm(total=todo, desc="reproduce", disable=(not sys.stderr.isatty()) if progress is None else not progress)
    results = {}
    for e, conds, key, skip in plans:
        t0 = time.perf_counter()
        if skip:
            frame = pd.read_csv(out / e.name / "results.csv", dtype={"model": str, "meas_volume": str},
                                keep_default_na=False, na_values=[""])
            pred_path = out / e.name / "prediction.csv"
            pred = pd.read_csv(pred_path) if pred_path.is_file() else None
        else:
            outs = _map(conds, n_jobs, backend, scheduler, lambda: bar.update(1))
            frame = pd.concat([f for f, _ in outs], ignore_index=True)
            preds = [p for _, p in outs if p is not None]
            pred = pd.concat(preds, ignore_index=True) if preds else None
            tmp = Path(tempfile.mkdtemp(prefix=f".{e.name}-", dir=out))
            frame.to_csv(tmp / "results.csv", index=False)
            if pred is not None:
                pred.to_csv(tmp / "prediction.csv", index=False)
            if e.figure is not None:
                fig = e.figure(frame)
                fig.savefig(tmp / "figure.png", dpi=130)
                import matplotlib.pyplot as plt

                plt.close(fig)
            (tmp / "config.json").write_text(json.dumps(
                {"hash": key, "experiment": e.name, "title": e.title, "mode": {"quick": mode.quick, "trials": mode.n_trials},
                 "torchcal": __version__, "conditions": [c.to_dict() for c in conds],
                 "seconds": time.perf_counter() - t0}, indent=1, default=str))
            final = out / e.name
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        claims = list(e.claims(frame)) if e.claims is not None else []
        results[e.name] = {"frame": frame, "prediction": pred, "claims": claims,
                           "seconds": time.perf_counter() - t0, "cached": skip, "title": e.title, "notes": e.notes}
    bar.close()
    write_report(results, out / "REPORT.md", mode)
    return results


def write_report(results: dict, path: Path, mode: Mode) -> None:
    """``REPORT.md``: every claim of the paper against torchcal's figure, then each experiment."""
    lines = ["# torchcal reproduction of Motta & McMaster", "",
             f"Mode: {'quick' if mode.quick else 'full'}, {mode.n_trials} Monte Carlo trials per condition. "
             "Accuracy is the mean TCP position error over the evaluation points (mm), averaged over trials.", "",
             "| claim | paper | torchcal | verdict | why |", "|---|---|---|---|---|"]
    for name, r in results.items():
        for c in r["claims"]:
            verdict = "agrees" if c.agrees else ("differs" if c.agrees is not None else "n/a")
            lines.append(f"| {c.claim} | {c.paper} | {c.torchcal} | {verdict} | {c.reason} |")
    lines += [""]
    for name, r in results.items():
        ran = "from cache" if r["cached"] else f"ran in {r['seconds']:.1f} s"
        figure = f"![{name}]({name}/figure.png)" if (path.parent / name / "figure.png").is_file() else ""
        lines += [f"## {r['title']} (`{name}`)", "", figure, "", r["notes"], "",
                  f"Results: `{name}/results.csv` ({len(r['frame'])} rows), {ran}.", ""]
    path.write_text("\n".join(lines) + "\n")
