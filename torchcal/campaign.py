"""Simulated calibration campaigns: T Monte Carlo trials x K identification models in one batch.

For a :class:`~torchcal.scenario.CampaignConfig` on a :class:`~torchcal.scenario.Scenario`:

1. plan the measurement poses in the measurement box and the evaluation poses in every
   evaluation box (:func:`torchcal.plan.plan_poses`; seeds derived from the config, so a sweep
   over R or repeats keeps the same plan);
2. simulate ``T`` measurement campaigns of the true robot (:mod:`torchcal.simulate`), each trial
   with its own generator seeded from ``(config, trial)`` -- the same trial gives the same
   numbers whatever else is in the batch or in which process it runs;
3. identify every trial with every model at once (``B = T K`` problems, models as masks);
4. evaluate on the evaluation poses with fresh joint noise: the error of the calibrated model's
   prediction against the actual robot, ``|tcp_true(q + dq) - tcp_hat(q)|``; *before* uses the
   nominal model, the *floor* the true parameters (joint noise only);
5. compare the first-order prediction (parameter SDs, RMS error) with the Monte Carlo spread.

Every campaign of this module runs on the same steps: one seed rule (:func:`torchcal.simulate.draw_trials`),
one simulator (:func:`torchcal.simulate.measure`), one batched identification (:func:`_identify_trials`) and
one scoring (:func:`_score`); :func:`run_model_campaign` exposes them for any model with error terms (the
non-geometric study, the pose-design study and the thermal study are configurations of it). Results are
long-format pandas DataFrames in one schema: the condition columns, then ``metric, value, unit``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .identifiability import condition_numbers, extreme_scaling, identifiable_parameters, prune, sample_jacobian
from .kinematics import random_configurations
from .learned import fit_hybrid, identify_with_terms, select
from .measurement_setup import MeasurementSetup
from .model import as_model
from .nongeometric import DEFAULT_NONGEOMETRIC, puma560_terms
from . import _kernels as kernels
from .plan import Plan, plan_many, plan_poses
from .progress import progress_bar
from .robots import puma560_params
from .scenario import PRUNING_SPECS, RANDOM, CampaignConfig, Scenario, parse_model
from .util import derive_seed, one_thread
from .simulate import (draw_trials, instrument_sigma, measure, noise_covariance, predicted_covariance, predicted_errors,
                       trial_generators)

__all__ = ["CampaignResult", "run_campaign", "summarize", "campaign_plans", "RobotCampaignResult", "run_robot_campaign",
           "NONGEOMETRIC_MODELS", "run_nongeometric_campaign", "Identification", "ModelTrials", "run_model_campaign"]

# the true robot's errors a generic campaign draws per trial, N(0, std): 0.5 mm and 0.05 deg
DEFAULT_TRUE_ERROR_STD = {"length": 5e-4, "angle": math.radians(0.05)}

METRICS = ("after_mean", "after_max", "after_rms", "before_mean", "before_max", "floor_mean", "floor_max")


@dataclass(frozen=True)
class CampaignResult:
    """Outcome of :func:`run_campaign`.

    Attributes:
        config: the configuration run.
        frame: long format, one row per trial x model x evaluation region x metric, columns
            ``trial, seed, model, n_params, meas_region, meas_volume, eval_region, n_points,
            repeats, R_mm, cond_scaled, status, n_iter, metric, value, unit`` (the one long schema of every
            campaign; the errors in mm).
        estimates: identified parameters, SI, ``(T, K, P)`` over :attr:`params` (fixed ones 0).
        params: the union of the models' parameter names (columns of ``estimates``).
        model_params: ``{spec: names}`` (the pruned model resolved).
        prediction: long format, first-order prediction vs Monte Carlo, per model: parameter SDs
            (``kind="param_sd"``, SI) and RMS accuracy per evaluation region (``kind="rms_mm"``).
        plan: the measurement plan. eval_plans: ``{region: Plan}``.
        cond_plan: ``{spec: scaled condition number of the plan at the nominal model}``.
        truth: true errors per trial, ``(T, n_params)``.
        wall_time_s: time of simulation + identification + evaluation (planning excluded).
    """

    config: CampaignConfig
    frame: object
    estimates: torch.Tensor
    params: tuple[str, ...]
    model_params: dict
    prediction: object
    plan: Plan
    eval_plans: dict
    cond_plan: dict
    truth: torch.Tensor
    wall_time_s: float

    def summary(self):
        """Per model and evaluation region (see :func:`summarize`)."""
        return summarize(self.frame)


def summarize(frame):
    """One schema for every campaign: the mean over trials per ``model, n_points, eval_region``:
    ``after_mean_mm`` (mean of the per-trial mean error), ``after_sd_mm`` (its spread over
    trials), ``after_max_mm`` (mean of the per-trial maximum), ``floor_mm``, ``before_mm``,
    ``cond_scaled`` (median) and ``failed`` (trials whose solver did not succeed)."""
    import pandas as pd

    keys = ["model", "n_params", "n_points", "eval_region"]
    wide = frame.pivot_table(index=keys + ["trial"], columns="metric", values="value")
    wide = wide.join(frame.drop_duplicates(keys + ["trial"]).set_index(keys + ["trial"])[["cond_scaled", "status"]])
    rows = []
    for (model, n_params, n_points, region), g in wide.groupby(level=keys, sort=False):
        rows.append({
            "model": model, "n_points": int(n_points), "eval_region": region, "n_params": int(n_params),
            "after_mean_mm": float(g["after_mean"].mean()), "after_sd_mm": float(g["after_mean"].std(ddof=1))
            if len(g) > 1 else 0.0, "after_max_mm": float(g["after_max"].mean()),
            "floor_mm": float(g["floor_mean"].mean()), "before_mm": float(g["before_mean"].mean()),
            "cond_scaled": float(g["cond_scaled"].median()), "failed": int((g["status"] <= 0).sum()),
        })
    return pd.DataFrame(rows)


def _scale(scenario: Scenario, chain, params):
    def compute():
        with one_thread():  # thousands of poses, but per-pose arithmetic: the same numbers, no thread stalls
            return extreme_scaling(chain, params, n_poses=scenario.scaling_poses, seed=0)

    return scenario.memo(("scale", chain.name, tuple(params)), compute)


def campaign_plans(scenario: Scenario, config: CampaignConfig, chain=None):
    """The measurement plan and the evaluation plans of a configuration (cached per scenario): the
    plans a user inspects are the plans :func:`run_campaign` uses. Box regions are planned by
    :func:`torchcal.plan.plan_many` (the PUMA's pose policy, all boxes in one batch; the generic
    IK for other robots); the region ``"random"`` draws configurations uniform inside the joint
    limits."""
    chain = chain if chain is not None else scenario.chain(config.target)
    volume = config.meas_volume if config.meas_region != RANDOM else None
    box = scenario.measurement_box(config.meas_region, volume)
    name = box.name if box is not None else RANDOM
    wanted = [(box, name, config.n_points, derive_seed(config.seed, "plan", name, config.n_points))]
    wanted += [(scenario.evaluation_box(r), r, config.eval_points, derive_seed(config.seed, "eval", r, config.eval_points))
               for r in config.eval_regions]
    plans = _cached_plans(scenario, chain, wanted)
    return plans[0], dict(zip(config.eval_regions, plans[1:]))


def _cached_plans(scenario: Scenario, chain, wanted: list) -> list:
    """Plans of ``(box or None, name, m, seed)`` from the scenario's cache, the missing box plans
    planned together (:func:`torchcal.plan.plan_many`), the random ones drawn."""
    keys = [("plan", chain.name, box, name, m, seed) for box, name, m, seed in wanted]
    request = {k: (box, m, seed) for k, (box, _, m, seed) in zip(keys, wanted)}

    def random_plan(m, seed):
        q = random_configurations(chain, m, torch.Generator().manual_seed(seed))
        return Plan(points=kernels.tcp(chain, q, None), q=q, box=None, seed=seed)

    def plan_missing(missing):
        boxes = [k for k in missing if request[k][0] is not None]
        planned = dict(zip(boxes, plan_many(chain, [request[k] for k in boxes], layers=scenario.layers)))
        return [planned[k] if k in planned else random_plan(*request[k][1:]) for k in missing]

    return scenario.memo_many(keys, plan_missing)


def campaign_parameters(scenario: Scenario, config: CampaignConfig, chain=None) -> tuple[str, ...]:
    """The columns every model of a campaign is a subset of: the paper's 27 / 24 for the PUMA,
    the identifiable set (:func:`~torchcal.identifiability.identifiable_parameters`) otherwise."""
    chain = chain if chain is not None else scenario.chain(config.target)
    if scenario.is_puma:
        return puma560_params("flange" if config.target == "flange" else "position")
    return _reduction(scenario, chain).kept


def _reduction(scenario: Scenario, chain):
    """The position-data reduction of the scenario's chain (:func:`~torchcal.identifiability.identifiable_parameters`),
    once per scenario."""
    return scenario.memo(("identifiable", chain), lambda: identifiable_parameters(chain, "position"))


def _draw_trials(scenario: Scenario, config: CampaignConfig, chain, plan: Plan, eval_plans: dict, gens: list,
                 joint_std: torch.Tensor, sigma: float):
    """The random numbers of every trial, each from its own generator ``gens[t]`` (its numbers never depend on
    the batch; :func:`~torchcal.simulate.draw_trials`): joint errors at the measurements ``(T, r, n, nj)`` rad,
    instrument noise ``(T, r, n, 1, 3)`` m (``sigma`` per axis), joint errors at the evaluation poses
    ``{region: (T, n_e, nj)}`` rad, and the true errors ``(T, n_params)`` SI (the scenario's, or drawn per
    trial, after the noise, from the same generators)."""
    cpu = torch.device("cpu")  # drawn where the generators are, then moved to the plan's device
    dq_meas, noise, evals = draw_trials(gens, plan.n, joint_std=joint_std, sigma=sigma, repeats=config.repeats,
                                        eval_sizes=[p.n for p in eval_plans.values()])
    truth = scenario.true_error_vector(chain).to(cpu).expand(len(gens), -1).clone()
    draw = config.true_error_std if config.true_errors == "random" else scenario.true_error_std
    if draw is not None:
        std = torch.where(torch.tensor(chain.param_is_rotation, device=cpu), draw["angle"], draw["length"])
        # what position data cannot see (a tool's orientation): its true errors stay zero
        unobserved = set(_reduction(scenario, chain).unobserved)
        unseen = [i for i, nm in enumerate(chain.error_names) if nm in unobserved]
        for t, g in enumerate(gens):
            truth[t] = torch.randn(chain.n_params, generator=g, dtype=torch.float64, device=cpu) * std
            truth[t, unseen] = 0.0
    dev = plan.q.device
    return dq_meas.to(dev), noise.to(dev), {k: v.to(dev) for k, v in zip(eval_plans, evals)}, truth.to(dev)


def _evaluate(model, eval_plans: dict, truth: torch.Tensor, dq_eval: dict, est: torch.Tensor):
    """Errors at the evaluation poses, mm (:func:`_score`): per region the calibrated errors ``(T, K, n_e)``
    (the actual robot, moved with its joint errors, against the prediction of ``est (T, K, n_params)``)
    and the :data:`METRICS` as nested lists ``[t][k]`` (before: the nominal model; floor: the true
    parameters, joint noise only)."""
    T, K = est.shape[:2]
    evals, metrics = {}, {}
    for region, ep in eval_plans.items():
        pred = model.predict(ep.q, est.reshape(T * K, -1))[:, :, 0].reshape(T, K, ep.n, 3)
        _, after, floor, before = _score(model, truth, ep.q, dq_eval[region], pred)
        evals[region] = after
        vals = {
            "after_mean": after.mean(-1), "after_max": after.amax(-1), "after_rms": after.pow(2).mean(-1).sqrt(),
            "before_mean": before.mean(-1)[:, None].expand(T, K), "before_max": before.amax(-1)[:, None].expand(T, K),
            "floor_mean": floor.mean(-1)[:, None].expand(T, K), "floor_max": floor.amax(-1)[:, None].expand(T, K),
        }
        metrics[region] = {m: v.tolist() for m, v in vals.items()}
    return evals, metrics


@one_thread()
def run_campaign(scenario: Scenario, config: CampaignConfig, *, progress: bool | None = None,
                 max_iter: int = 50) -> CampaignResult:
    """Run a simulated calibration campaign on any scenario (module docstring).

    Runs on one intra-op thread (:func:`torchcal.plan.one_thread`): its tensors are small (a few
    hundred to a few thousand rows), so a second thread gains little, and on a machine whose cores
    are busy every threaded op (an SVD of the plan's Jacobian, a batched solve) can stall for a
    scheduler time slice or more -- measured up to 0.45 s per 96 x 27 SVD on a loaded 2-core
    machine. The numbers are those of a one-thread run on any machine.

    Returns :class:`CampaignResult`; its frame has the one schema of every campaign."""
    import pandas as pd

    config.validate(scenario)
    chain = scenario.chain(config.target)
    data_kind = "flange" if config.target == "flange" else "position"
    base = campaign_parameters(scenario, config, chain)
    plan, eval_plans = campaign_plans(scenario, config, chain)
    scale_all = _scale(scenario, chain, base)

    # identification models: masks over the base columns; pruned ones decided on this plan
    J_plan = sample_jacobian(chain, plan.q, base).reshape(-1, len(base))  # nominal, SI: models, conds, prediction
    model_params = {}
    for spec in config.models:
        names = parse_model(spec, base)
        if names is None:
            steps = PRUNING_SPECS[spec.strip()]
            names = prune(J_plan * scale_all, base, threshold=config.threshold, exactly=steps)[1]
        model_params[spec] = names
        if 3 * plan.n < len(names):
            raise ValueError(f"model {spec!r} has {len(names)} parameters but {plan.n} points give {3 * plan.n} "
                             f"equations; use at least {-(-len(names) // 3)} points")
    if data_kind == "flange":
        bad = [s for s, n in model_params.items() if any(p not in base for p in n)]
        if bad:
            raise ValueError(f"models {bad} use tool parameters, which flange data cannot identify; use 24")
    K, T = len(config.models), config.trials
    masks = torch.tensor([[p in model_params[s] for p in base] for s in config.models], device=plan.q.device)
    cond_plan = {s: float(condition_numbers((J_plan * scale_all)[:, masks[k]])[0])
                 for k, s in enumerate(config.models)}

    t0 = time.perf_counter()
    joint_std = torch.tensor(config.joint_noise_std or scenario.joint_noise_std, dtype=torch.float64,
                             device=plan.q.device)
    R = scenario.repeatability if config.repeatability is None else config.repeatability
    key = config.simulation_key(scenario)
    seeds = [derive_seed(key, t) for t in range(T)]  # trial_generators' seeds, for the rows
    n = plan.n
    dq_meas, noise, dq_eval, truth = _draw_trials(scenario, config, chain, plan, eval_plans, trial_generators(key, T),
                                                  joint_std, instrument_sigma(R))
    bar = progress_bar(max_iter, f"campaign {config.meas_region}{config.meas_volume or ''} x{T * K}", progress)
    cb = (lambda it, x, cost, active: bar.update(1)) if bar is not None else None
    model = as_model(chain)  # the chain's end point, in its base frame
    core = _identify_trials(model, truth, plan.q, [Identification(s, tuple(model_params[s])) for s in config.models],
                            dq_meas, noise, columns=base, dtype=getattr(torch, config.dtype), scale=scale_all,
                            max_iter=max_iter, callback=cb)
    if bar is not None:
        bar.close()
    res = core.fit.result
    est = res.errors.reshape(T, K, -1).to(torch.float64)
    evals, metrics = _evaluate(model, eval_plans, truth, dq_eval, est)

    rows = []
    status = res.status.reshape(T, K)
    st, ni, cd = status.tolist(), res.solver.n_iter.reshape(T, K).tolist(), res.cond_scaled.reshape(T, K).tolist()
    for region in eval_plans:
        vals = metrics[region]
        for t in range(T):
            for k, spec in enumerate(config.models):
                common = {"trial": t, "seed": seeds[t], "model": spec, "n_params": len(model_params[spec]),
                          "meas_region": config.meas_region, "meas_volume": config.meas_volume or "",
                          "eval_region": region, "n_points": n, "repeats": config.repeats, "R_mm": R * 1e3,
                          "cond_scaled": cd[t][k], "status": st[t][k], "n_iter": ni[t][k]}
                for m in METRICS:
                    rows.append({**common, "metric": m, "value": vals[m][t][k], "unit": "mm"})
    wall = time.perf_counter() - t0
    frame = pd.DataFrame(rows)
    prediction = _prediction(chain, config, plan, eval_plans, base, masks, J_plan, est, truth, joint_std, R, evals,
                             status)
    return CampaignResult(config=config, frame=frame, estimates=est[..., chain.param_index(base)], params=tuple(base),
                          model_params=model_params, prediction=prediction, plan=plan, eval_plans=eval_plans,
                          cond_plan=cond_plan, truth=truth, wall_time_s=wall)


def _prediction(chain, config, plan, eval_plans, base, masks, J, est, truth, joint_std, R, evals, status):
    """First-order prediction at the nominal model (``J``: the plan's Jacobian) vs the Monte Carlo spread."""
    import pandas as pd

    rows = []
    C = noise_covariance(chain, plan.q, joint_std, R, config.repeats)
    idx_base = chain.param_index(base)
    e_true = truth[0]
    # per evaluation region, shared by every model: the identification Jacobian and the joint-noise covariance
    at_eval = {region: (sample_jacobian(chain, ep.q, base), noise_covariance(chain, ep.q, joint_std, 0.0, 1))
               for region, ep in eval_plans.items()}
    for k, spec in enumerate(config.models):
        free = [i for i in range(len(base)) if bool(masks[k, i])]
        out = [i for i in range(len(base)) if not bool(masks[k, i])]
        Jf = J[:, free]
        cov = predicted_covariance(Jf, C)
        ok = status[:, k] > 0
        x = est[ok, k][:, [idx_base[i] for i in free]]
        obs_sd = x.std(0, unbiased=True) if x.shape[0] > 1 else J.new_full((len(free),), float("nan"))
        true_free = e_true[[idx_base[i] for i in free]]
        e_out = e_true[[idx_base[i] for i in out]] if out else J.new_zeros(0)
        shift = torch.linalg.solve(Jf.T @ Jf, Jf.T @ (J[:, out] @ e_out)) if out else J.new_zeros(len(free))
        for j, i in enumerate(free):
            rows.append({"model": spec, "kind": "param_sd", "name": base[i], "eval_region": "",
                         "predicted": float(cov[j, j].sqrt()), "observed": float(obs_sd[j]),
                         "bias_predicted": float(shift[j]),
                         "bias_observed": float(x[:, j].mean() - true_free[j]) if x.shape[0] else float("nan")})
        for region, ep in eval_plans.items():
            Je, Ce = at_eval[region]
            # model-structure error at the evaluation points: what the kept columns cannot absorb
            bias = (Je[..., free] @ shift - (Je[..., out] @ e_out if out else 0.0)) if out else \
                J.new_zeros(ep.n, 3)
            pred_rms = predicted_errors(Je[..., free], cov, bias, Ce).pow(2).mean().sqrt() * 1e3
            obs_rms = evals[region][ok, k].pow(2).mean().sqrt() if bool(ok.any()) else float("nan")
            rows.append({"model": spec, "kind": "rms_mm", "name": "after_rms", "eval_region": region,
                         "predicted": float(pred_rms), "observed": float(obs_rms), "bias_predicted": float("nan"),
                         "bias_observed": float("nan")})
    return pd.DataFrame(rows)



@dataclass(frozen=True)
class RobotCampaignResult:
    """Outcome of :func:`run_robot_campaign`: long-format ``frame`` (``trial, n_points, metric,
    value, unit``), the identified parameters ``params`` and the reduction that chose them."""

    frame: object
    params: tuple[str, ...]
    reduction: object
    estimates: torch.Tensor
    truth: torch.Tensor
    status: torch.Tensor
    wall_time_s: float

    def summary(self):
        """The schema of every campaign (:func:`summarize`)."""
        return summarize(self.frame)


def run_robot_campaign(chain, *, n_points=(32,), eval_points: int = 64, trials: int = 50, repeatability: float = 5e-5,
                       joint_noise_std=None, true_error_std=None, seed: int = 0, meas_box=None,
                       eval_box=None) -> RobotCampaignResult:
    """:func:`run_campaign` for a chain object, swept over point counts: a scenario whose true robot
    draws every error per trial from ``N(0, std)`` (``true_error_std``: ``{"length": m, "angle": rad}``,
    default 0.5 mm and 0.05 deg), joint noise 0.002 deg on every joint unless given, poses
    uniform inside the joint limits or points in layers on ``meas_box`` / ``eval_box``
    (:class:`~torchcal.plan.Box`, generic IK), the identifiable set as the model."""
    import pandas as pd

    std = {**DEFAULT_TRUE_ERROR_STD, **(true_error_std or {})}
    sc = Scenario(name=chain.name, raw={}, robot={"kind": "chain", "chain": chain}, true_error_std=std,
                  joint_noise_std=None if joint_noise_std is None else tuple(float(v) for v in joint_noise_std),
                  repeatability=repeatability,
                  measurement_regions={"box": meas_box} if meas_box is not None else {},
                  evaluation_regions={"box": eval_box} if eval_box is not None else {})
    frames, res, wall = [], None, 0.0
    for n in ((n_points,) if isinstance(n_points, int) else tuple(n_points)):
        cfg = CampaignConfig(meas_region="box" if meas_box is not None else RANDOM, meas_volume=None,
                             eval_regions=("box" if eval_box is not None else RANDOM,), n_points=n,
                             eval_points=eval_points, trials=trials, seed=seed, models=("identifiable",))
        res = run_campaign(sc, cfg)
        frames.append(res.frame)
        wall += res.wall_time_s
    frame = pd.concat(frames, ignore_index=True)
    status = torch.tensor(frame.drop_duplicates(["n_points", "trial"]).status.tolist()[-trials:], device="cpu")
    return RobotCampaignResult(frame=frame, params=res.params, reduction=_reduction(sc, chain),
                               estimates=res.estimates[:, 0], truth=res.truth, status=status, wall_time_s=wall)


@dataclass(frozen=True)
class Identification:
    """One identification model of :func:`run_model_campaign`: the parameters it identifies (every other
    parameter of the campaign's model stays 0) and whether it also fits a per-trial learned Cartesian
    residual (:func:`torchcal.learned.identify_with_terms`)."""

    name: str
    params: tuple[str, ...]
    learned: bool = False
    poses: tuple[int, ...] | None = None  # which of the campaign's poses it measures (None: all)


@dataclass(frozen=True)
class ModelTrials:
    """Outcome of :func:`run_model_campaign` for ``T`` trials x ``K`` identifications.

    Attributes:
        names: the identification models.
        identified: ``(K, len(params))`` bool, which of the identified columns (:attr:`params`) each model
            identifies.
        measured: the simulated measurements ``(T, K, n, 3)`` m (each model's poses). actual: the actual robot
            at the evaluation poses (moved with fresh joint errors) ``(T, n_e, 3)`` m.
        after: calibrated errors at the evaluation poses ``(T, K, n_e)`` mm. fitted: fit residuals at the
            measured poses ``(T, K, n)`` mm. floor: the true model's errors (joint noise only) ``(T, n_e)`` mm.
            before: the nominal model's ``(T, n_e)`` mm.
        fit: the :class:`~torchcal.learned.TermIdentification` of the ``T K`` problems (trial-major; its ``x``
            over the model's names).
        fit_s: its wall time, s.
    """

    names: tuple[str, ...]
    identified: torch.Tensor
    measured: torch.Tensor
    actual: torch.Tensor
    after: torch.Tensor
    fitted: torch.Tensor
    floor: torch.Tensor
    before: torch.Tensor
    fit: object
    fit_s: float

    @property
    def params(self) -> tuple[str, ...]:
        """The identified columns (the fit's)."""
        return self.fit.params

    @property
    def status(self) -> torch.Tensor:
        """``(T, K)`` solver status (> 0: converged)."""
        return self.fit.solver.status.reshape(self.after.shape[:2])

    def frame(self, model, **condition):
        """Long format, one schema: the ``condition`` columns, ``trial, model, status, n_iter``, then ``metric,
        value, unit``; the errors in mm (``after_mean``, ``after_max``, ``fit_residual_mean``, ``floor_mean``,
        ``before_mean``) and, where an identification identifies them, the term parameters' estimates in their
        SI unit (``model``: the campaign's :class:`~torchcal.model.CalibrationModel`)."""
        import pandas as pd

        T, K = self.after.shape[:2]
        status, n_iter = self.status.tolist(), self.fit.solver.n_iter.reshape(T, K).tolist()
        x = self.fit.x.reshape(T, K, -1)
        terms = [(n, model.param_units[model.names.index(n)], model.names.index(n), self.params.index(n))
                 for n in model.term_names]
        rows = []
        for t in range(T):
            for k, name in enumerate(self.names):
                common = {**condition, "trial": t, "model": name, "status": status[t][k], "n_iter": n_iter[t][k]}
                for metric, v in _error_metrics(self.after[t, k], self.fitted[t, k], self.floor[t], self.before[t]):
                    rows.append({**common, "metric": metric, "value": float(v), "unit": "mm"})
                for n, unit, i, c in terms:
                    if bool(self.identified[k, c]):
                        rows.append({**common, "metric": n, "value": float(x[t, k, i]), "unit": unit})
        return pd.DataFrame(rows)


def _error_metrics(after: torch.Tensor, fitted: torch.Tensor, floor: torch.Tensor, before: torch.Tensor):
    """The error metrics of one trial and model, mm, as ``(metric, value)``: from the errors at the evaluation poses
    ``after``, ``floor``, ``before`` ``(n_e,)`` and the fit residuals at the measured poses ``fitted (n,)``."""
    return (("after_mean", after.mean()), ("after_max", after.max()), ("fit_residual_mean", fitted.mean()),
            ("floor_mean", floor.mean()), ("before_mean", before.mean()))


def _context_rows(context: dict | None, B: int) -> dict | None:
    """A per-pose context ``{name: (n,)}`` for ``B`` problems, ``{name: (B, n)}``."""
    return None if context is None else {k: v.expand(B, v.shape[-1]) for k, v in context.items()}


def _measure_each(model, x_true, q, identifications, dq, noise, context):
    """Every identification's simulated measurements: the readings ``(T K, n, nj)`` (or the shared ``(n, nj)``),
    the measurements ``(T, K, n, 3)`` m and the context rows ``{name: (T K, n)}``. Models measure their own poses
    with the same draws (common random numbers); when all measure all poses, one simulation serves them."""
    T, K = dq.shape[0], len(identifications)
    if all(i.poses is None for i in identifications):
        meas = measure(model, q, x_true.expand(T, -1), dq, noise, context)  # (T, n, 3)
        return q, meas[:, None].expand(T, K, *meas.shape[1:]), _context_rows(context, T * K)
    idx = [list(range(q.shape[0])) if i.poses is None else list(i.poses) for i in identifications]
    ctx = [None if context is None else {k: v[j] for k, v in context.items()} for j in idx]
    meas = torch.stack([measure(model, q[j], x_true.expand(T, -1), dq, noise, c)
                        for j, c in zip(idx, ctx)], 1)  # (T, K, n, 3)
    qk = torch.stack([q[j] for j in idx])
    rows = None if context is None else {k: torch.stack([c[k] for c in ctx])[None].expand(T, K, -1).reshape(T * K, -1)
                                         for k in context}
    return qk[None].expand(T, *qk.shape).reshape(T * K, *qk.shape[1:]), meas, rows


@dataclass(frozen=True)
class _Identified:
    """What :func:`_identify_trials` gives: which of the fit's columns each model identifies
    ``(K, len(fit.params))``, the readings and measurements of the ``T K`` problems (``q`` ``(T K, n, nj)`` or shared
    ``(n, nj)``, ``measured (T, K, n, 3)`` m), their context rows, the fit and its wall time."""

    identified: torch.Tensor
    q: torch.Tensor
    measured: torch.Tensor
    context: dict | None
    fit: object
    fit_s: float


def _identify_trials(model, truth: torch.Tensor, q: torch.Tensor, identifications: Sequence[Identification],
                     dq: torch.Tensor, noise: torch.Tensor, *, context: dict | None = None,
                     columns: Sequence[str] | None = None, dtype=None, **fit_options) -> _Identified:
    """The core of every campaign: the actual robot (``model`` at ``truth (T, P)``) measured with the drawn errors
    (:func:`~torchcal.simulate.draw_trials`) by the one simulator, then every trial identified by every model in
    one batch (:func:`~torchcal.learned.identify_with_terms`: the models as masks over ``columns``, default the
    union of their parameters; a learned residual where a model asks for one), in ``dtype`` (default the
    readings')."""
    T, K = truth.shape[0], len(identifications)
    dtype = q.dtype if dtype is None else dtype
    if dtype != torch.float64:  # MINPACK's default tolerances (1e-10) lie below float32's rounding: its eps x 10
        fit_options = {**{k: 10 * torch.finfo(dtype).eps for k in ("ftol", "xtol", "gtol")}, **fit_options}
    for i in identifications:
        model.param_index(i.params)
    term_names = model.term_names
    params = tuple(columns) if columns is not None else tuple(
        dict.fromkeys(p for i in identifications for p in i.params if p not in term_names))
    names = params + term_names
    qb, meas, ctx = _measure_each(model, truth, q, identifications, dq, noise, context)
    chosen = torch.tensor([[p in i.params for p in names] for i in identifications], device=q.device)
    mask = chosen[None].expand(T, K, len(names)).reshape(T * K, len(names))
    use_res = torch.tensor([i.learned for i in identifications], device=q.device).repeat(T)
    t0 = time.perf_counter()
    fit = identify_with_terms(model, qb.to(dtype), meas.reshape(T * K, *meas.shape[2:]).to(dtype), params, mask=mask,
                              use_residual=use_res, context=ctx, **fit_options)
    return _Identified(chosen, qb, meas, ctx, fit, time.perf_counter() - t0)


def _score(model, truth: torch.Tensor, q_eval: torch.Tensor, dq_eval: torch.Tensor, pred: torch.Tensor,
           context: dict | None = None):
    """The evaluation of every campaign, mm: the actual robot (``truth``, ``(P,)`` or ``(T, P)``) moved to the
    evaluation readings with fresh joint errors ``dq_eval (T, n_e, nj)``, against the calibrated predictions
    ``pred (T, K, n_e, 3)`` (``after (T, K, n_e)``), the true model at the readings (``floor (T, n_e)``: joint
    noise only) and the nominal model (``before``); also ``actual (T, n_e, 3)`` m."""
    actual = model.predict(q_eval + dq_eval, truth, context)[:, :, 0]
    after = (actual[:, None] - pred).norm(dim=-1) * 1e3
    floor = (actual - model.predict(q_eval, truth, context)[..., 0, :]).norm(dim=-1) * 1e3
    before = (actual - model.predict(q_eval, None, context)[..., 0, :]).norm(dim=-1) * 1e3
    return actual, after, floor, before


def run_model_campaign(model, x_true: torch.Tensor, q: torch.Tensor, q_eval: torch.Tensor,
                       identifications: Sequence[Identification], *, trials: int, joint_std: torch.Tensor,
                       repeatability: float, seed: int = 0, parts: tuple = ("model",), context: dict | None = None,
                       eval_context: dict | None = None, weight_decay: float = 1e-3, mlp_steps: int = 300,
                       mlp_seed: int = 0, max_iter: int = 50) -> ModelTrials:
    """The campaign engine of a model with error terms: ``trials`` simulated calibrations of the actual robot
    (``model`` at ``x_true``) at the planned readings ``q``, each identified by every identification model in
    one batch and scored at ``q_eval`` with fresh joint errors (:func:`run_campaign` runs the paper's
    configurations on the same draws, simulator, identification and scoring).

    One seed rule (:func:`~torchcal.simulate.draw_trials`): trial ``t`` draws from its own generator
    (:func:`~torchcal.simulate.trial_generators` of ``(seed, *parts, t)``), in this order, its joint errors
    ``(n, nj)`` rad, its instrument noise ``(n, 3)`` m (``sigma = R / sqrt 3``) and its evaluation joint errors
    ``(n_e, nj)`` rad -- the same numbers whatever the number of trials. One simulator:
    :func:`~torchcal.simulate.measure`, with the per-pose ``context`` (a temperature profile, say) that the
    model's terms need; ``eval_context`` is that of the evaluation poses.

    Args:
        model: a point-measuring :class:`~torchcal.model.CalibrationModel` (its terms are the truth's; marker
            bodies and poses are refused).
        x_true: its true parameters, SI, ``(P,)``. q: ``(n, nj)`` rad (its dtype is the campaign's).
        q_eval: ``(n_e, nj)`` rad.
        identifications: the models, each a subset of ``model.names`` (+ an optional learned residual).
        joint_std: rad per joint ``(nj,)``. repeatability: R, m.
        context, eval_context: ``{name: (n,)}`` and ``{name: (n_e,)}``.
    """
    if model.kind != "point":
        raise ValueError(f"run_model_campaign simulates point measurements; the model measures {model.kind!r} data")
    for name, ctx in (("context", context), ("eval_context", eval_context)):
        bad = {k: tuple(v.shape) for k, v in (ctx or {}).items() if v.ndim != 1}
        if bad:
            raise ValueError(f"run_model_campaign: {name} holds one value per pose, (n,); got shapes {bad}")
    T, K = trials, len(identifications)
    sizes = {q.shape[0] if i.poses is None else len(i.poses) for i in identifications}
    if len(sizes) != 1:
        raise ValueError(f"run_model_campaign: every identification must measure as many poses, got {sorted(sizes)}")
    n = sizes.pop()
    gens = trial_generators(seed, T, *parts)  # trial t never depends on the trial count
    dq, noise, (dqe,) = draw_trials(gens, n, joint_std=joint_std, sigma=instrument_sigma(repeatability),
                                    eval_sizes=[q_eval.shape[0]])
    dq, noise, dqe = dq.to(q), noise.to(q), dqe.to(q)  # the readings' device and dtype
    core = _identify_trials(model, x_true.expand(T, -1), q, identifications, dq, noise, context=context,
                            weight_decay=weight_decay, mlp_steps=mlp_steps, seed=mlp_seed, max_iter=max_iter)
    pred = core.fit.predict(model, q_eval, _context_rows(eval_context, T * K)).reshape(T, K, q_eval.shape[0], 3)
    actual, after, floor, before = _score(model, x_true, q_eval, dqe, pred, eval_context)
    meas_b = core.measured.reshape(T * K, n, 3)
    fitted = (meas_b - core.fit.predict(model, core.q, core.context)).norm(dim=-1).reshape(T, K, n) * 1e3
    return ModelTrials(names=tuple(i.name for i in identifications), identified=core.identified,
                       measured=core.measured, actual=actual, after=after, fitted=fitted, floor=floor, before=before,
                       fit=core.fit, fit_s=core.fit_s)


NONGEOMETRIC_MODELS = ("geometry", "geometry+physical", "geometry+learned", "all")


def run_nongeometric_campaign(scenario: Scenario, *, n_points=(16, 32, 56), trials: int = 20, meas_region: str = "S2",
                              meas_volume: str | None = None, eval_region: str = "E2", eval_points: int = 32,
                              truth: dict | None = None, seed: int = 0, weight_decay: float = 1e-3,
                              mlp_steps: int = 300):
    """Calibrations of a PUMA with geometric and non-geometric errors, scored on held-out evaluation
    poses with fresh joint noise, against the floor: four identification models in one batch
    (:data:`NONGEOMETRIC_MODELS`: geometry only, + the PUMA's physical terms, + a per-trial learned
    MLP with a fixed weight decay, all; a configuration of :func:`run_model_campaign`) and, per trial,
    ``hybrid``: the generic physical terms and learned residual of :mod:`torchcal.learned`, each kept only
    where 5-fold cross-validation on that trial's measurements shows a gain.

    Returns a long-format DataFrame ``trial, n_points, model, status, fit_s, kept, metric, value, unit`` (errors in
    mm; ``kept``: what the hybrid's cross-validation kept, None for the other models).
    """
    import pandas as pd

    chain = scenario.chain()
    model = puma560_terms(chain)  # a CalibrationModel: the PUMA chain + compliance + gear harmonics
    x_true = model.vector({**dict(zip(chain.error_names, scenario.true_error_vector(chain).tolist())),
                           **(truth if truth is not None else DEFAULT_NONGEOMETRIC)})
    params = puma560_params("position")
    physical = params + model.term_names
    identifications = [Identification("geometry", params), Identification("geometry+physical", physical),
                       Identification("geometry+learned", params, learned=True),
                       Identification("all", physical, learned=True)]
    js = torch.tensor(scenario.joint_noise_std, dtype=torch.float64, device="cpu")
    rows = []
    ep = plan_poses(chain, scenario.evaluation_box(eval_region), eval_points, seed=derive_seed(seed, "eval", eval_region))
    for n in n_points:
        plan = plan_poses(chain, scenario.measurement_box(meas_region, meas_volume), n,
                          seed=derive_seed(seed, "plan", meas_region, meas_volume, n))
        res = run_model_campaign(model, x_true, plan.q, ep.q, identifications, trials=trials, joint_std=js,
                                 repeatability=scenario.repeatability, seed=seed, parts=("nongeometric", n),
                                 weight_decay=weight_decay, mlp_steps=mlp_steps, mlp_seed=derive_seed(seed, "mlp", n))
        after, fitted, floor, before, actual = res.after, res.fitted, res.floor, res.before, res.actual
        meas = res.measured[:, 0]  # every model measured the same poses
        status = res.status
        for t in range(trials):
            for k, m in enumerate(NONGEOMETRIC_MODELS):
                for metric, v in _error_metrics(after[t, k], fitted[t, k], floor[t], before[t]):
                    rows.append({"trial": t, "n_points": n, "model": m, "status": int(status[t, k]), "fit_s": res.fit_s,
                                 "kept": None, "metric": metric, "value": float(v), "unit": "mm"})
            t1 = time.perf_counter()  # the selected hybrid of this trial
            setup = MeasurementSetup("point")
            sel = select(chain, setup, plan.q, meas[t], seed=derive_seed(seed, "hybrid", n, t), max_iter=50)
            hf = fit_hybrid(chain, setup, plan.q, meas[t], sel, max_iter=50, seed=derive_seed(seed, "hybrid", n, t))
            x = hf.fit.errors[0]
            err = (actual[t] - hf.model.predict(ep.q, x)[:, 0]).norm(dim=-1) * 1e3
            fit_err = (meas[t] - hf.model.predict(plan.q, x)[:, 0]).norm(dim=-1) * 1e3
            kept = "+".join([sel["physical"]] + (["learned"] if sel.get("learned") else []))
            for metric, v in _error_metrics(err, fit_err, floor[t], before[t]):
                rows.append({"trial": t, "n_points": n, "model": "hybrid", "status": int(hf.fit.status[0]),
                             "fit_s": time.perf_counter() - t1, "kept": kept, "metric": metric, "value": float(v),
                             "unit": "mm"})
    return pd.DataFrame(rows)
