"""A fleet: many units of one nominal robot calibrated as one batch, with an optional shared prior.

``calibrate_fleet(chain, [data_1, ..., data_B], "geometric")`` solves the ``B`` units as one batched
problem of :func:`torchcal.identify.identify` (each unit its own errors, its data padded to one size),
on one parameter list: the union of the units' identifiable sets, each unit free only in its own
(a per-problem mask). Every unit's result equals its calibration alone (:func:`torchcal.calibrate.calibrate`)
to the solver's tolerance.

**The shared prior** (``prior=True``; empirical Bayes): units of one model differ by manufacturing
tolerances about a common mean, so a unit's errors are drawn toward the fleet's. For unit ``b`` the prior
centre is the mean of the *other* units' own estimates (its own data never count twice), and its weight
``lambda_b`` is chosen by cross-validation over the unit's placements (leave one group of fixed points out,
:func:`torchcal.fixed_point_fit.choose_prior_weight`). A unit with a single placement cannot
cross-validate itself: its weight is the one that served the other units best when each was trained on
one of its placements with its own leave-unit-out centre (the situation it is in). With three units or
more, the prior's precision per parameter follows the fleet's spread (``1 / spread^2`` in scaled units,
normalised to a median of 1, clipped to [0.01, 100]); with two, it is the same for every parameter.

Fixed-point data (a ball in sockets, :mod:`torchcal.fixed_points`) only: instrument data put each unit in
its own instrument frame, which no fleet shares.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import pandas as pd
import torch

from .calibrate import MODELS, Calibration, _dof, _parameter_sd, build_model, fit_warnings, joint_readings, \
    residual_report
from .errors import check_choice
from .fixed_point_fit import PRIOR_GRID, best_prior_weight, choose_prior_weight, fixed_point_reduction, \
    fixed_point_setup, leave_group_out, point_groups, stack
from .fixed_points import FixedPoints
from .identify import identify
from .kinematics import Chain
from .measurements import Measurements

__all__ = ["FleetCalibration", "calibrate_fleet"]


@dataclass(frozen=True)
class FleetCalibration:
    """Calibrations of the units of one nominal robot (module docstring).

    Attributes:
        names: the units' names. units: one :class:`~torchcal.calibrate.Calibration` per unit.
        params: the fleet's parameter list (the union of the units' identifiable sets).
        free: ``(B, P)`` bool, which of ``params`` each unit identifies.
        prior: whether the shared prior was used. prior_weight: ``(B,)`` its weight per unit (0 without).
        cv: per unit the cross-validation table ``((weight, score m^2), ...)`` that chose it.
    """

    names: tuple[str, ...]
    units: tuple[Calibration, ...]
    params: tuple[str, ...]
    free: torch.Tensor
    prior: bool
    prior_weight: torch.Tensor
    cv: tuple = field(default=(), repr=False)

    def values(self) -> torch.Tensor:
        """``(B, P)`` the units' identified values of :attr:`params`, SI (NaN where a unit does not identify one)."""
        x = torch.stack([u.x[[u.model.names.index(n) for n in self.params]] for u in self.units])
        return torch.where(self.free, x, torch.full_like(x, float("nan")))

    def table(self) -> pd.DataFrame:
        """Long format: ``unit, parameter, value, sd, unit_si`` per unit and identified parameter, and per
        parameter the fleet's ``mean`` and ``spread`` (the between-unit standard deviation) and whether it
        varies between the units more than their own uncertainty says (``varies``: spread > 2 x the mean
        within-unit sd)."""
        m = self.units[0].model
        x = self.values()
        sd = torch.stack([torch.tensor([u.sd[u.params.index(n)] if n in u.params else float("nan")
                                        for n in self.params], dtype=x.dtype, device=x.device) for u in self.units])
        mean, spread = x.nanmean(0), _nanstd(x)
        rows = []
        for j, n in enumerate(self.params):
            unit_si = m.param_units[m.names.index(n)]
            within = float(sd[:, j].nanmean())
            varies = bool(spread[j] > 2 * within) if within == within and spread[j] == spread[j] else None
            for b, name in enumerate(self.names):
                if bool(self.free[b, j]):
                    rows.append({"unit": name, "parameter": n, "value": float(x[b, j]), "sd": float(sd[b, j]),
                                 "fleet_mean": float(mean[j]), "fleet_spread": float(spread[j]), "varies": varies,
                                 "unit_si": unit_si})
        return pd.DataFrame(rows)


def _nanstd(x: torch.Tensor) -> torch.Tensor:
    ok = ~torch.isnan(x)
    n = ok.sum(0)
    mu = x.nanmean(0)
    var = torch.where(ok, (x - mu) ** 2, torch.zeros_like(x)).sum(0) / (n - 1).clamp_min(1)
    return torch.where(n >= 2, var.sqrt(), torch.full_like(mu, float("nan")))


def calibrate_fleet(chain: Chain, data: Sequence[Measurements], model: str = "geometric", *,
                    names: Sequence[str] | None = None, prior: bool = False, distance_weight: float | None = None,
                    max_iter: int = 100, noise_tol: float | None = 1e-4,
                    grid: Sequence[float] = PRIOR_GRID) -> FleetCalibration:
    """Calibrate ``B`` units of one nominal ``chain`` from their fixed-point ``data`` in one batch (module docstring).

    Args:
        chain: the nominal robot, ending at the tip whose origin sat at the fixed points.
        data: one :class:`~torchcal.measurements.Measurements` of kind ``"fixed_point"`` per unit.
        model: ``offsets``, ``geometric`` or ``physical``.
        names: the units' names (default their data's ``source``).
        prior: draw each unit toward the other units' mean with a cross-validated weight.
        distance_weight, max_iter, noise_tol: as :func:`torchcal.calibrate.calibrate`.
    """
    check_choice("model", model, tuple(n for n in MODELS if n not in ("registration", "hybrid")))
    data = list(data)
    if not data:
        raise ValueError("calibrate_fleet: no units")
    names = tuple(names) if names is not None else tuple(d.source or f"unit{b + 1}" for b, d in enumerate(data))
    if len(names) != len(data):
        raise ValueError(f"calibrate_fleet: {len(names)} names for {len(data)} units")
    m = build_model(chain, fixed_point_setup(chain), model)

    def q_of(d):
        return joint_readings(chain, d)

    reductions = [fixed_point_reduction(m, model, q_of(d), FixedPoints.of(d, distance_weight=distance_weight))
                  for d in data]
    params = tuple(n for n in m.names if any(n in r.kept for r in reductions))
    free = torch.tensor([[n in r.kept for n in params] for r in reductions], device="cpu")
    B = len(data)
    weights, centres, cv = torch.zeros(B, dtype=torch.float64, device="cpu"), None, ()
    if prior and B > 1:
        alone = _fit(m, params, free, q_of, data, distance_weight, max_iter, noise_tol).errors
        centres = torch.stack([alone[[c for c in range(B) if c != b]].mean(0) for b in range(B)])
        shape = _prior_shape(alone[:, m.param_index(params)], free) if B >= 3 else None
        tables = []
        for b, d in enumerate(data):
            w, t = _unit_weight(m, params, q_of, data, b, centres, shape, grid, distance_weight, max_iter, noise_tol)
            weights[b] = w
            tables.append(t)
        cv = tuple(tables)
        ones = torch.ones(1, len(params), dtype=torch.float64, device="cpu")
        pw = weights[:, None] * (shape[None] if shape is not None else ones)
    else:
        pw = 0.0
    fit = _fit(m, params, free, q_of, data, distance_weight, max_iter, noise_tol, prior_weight=pw, centres=centres)
    units = tuple(_unit(m, model, params, free[b], fit.problem(b), data[b], q_of(data[b]), reductions[b],
                        float(weights[b]), distance_weight) for b in range(B))
    return FleetCalibration(names, units, params, free, bool(prior and B > 1), weights, cv)


def _fit(m, params, free, q_of, data, distance_weight, max_iter, noise_tol, prior_weight=0.0, centres=None):
    q, fixed = stack(q_of, data, distance_weight=distance_weight)
    return identify(m, q, fixed, params, mask=free, scaling="jac", prior_weight=prior_weight, errors0=centres,
                    max_iter=max_iter, noise_tol=noise_tol, return_jac=True)


def _prior_shape(x: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """Per-parameter prior precision ``(P,)`` from the units' own estimates ``x (B, P)``: ``1 / spread^2``
    normalised to a median of 1, clipped to [0.01, 100] (a parameter no two units identify: 1)."""
    spread = _nanstd(torch.where(free, x, torch.full_like(x, float("nan"))))
    prec = 1.0 / spread.clamp_min(1e-12) ** 2
    ok = torch.isfinite(spread)
    prec = torch.where(ok, prec / prec[ok].median(), torch.ones_like(prec)) if bool(ok.any()) else torch.ones_like(prec)
    return prec.clamp(0.01, 100.0)


def _unit_weight(m, params, q_of, data, b, centres, shape, grid, distance_weight, max_iter, noise_tol):
    """Unit ``b``'s prior weight: leave-one-group-out on its own data, or -- a unit with one group -- the weight
    that served the other units best when each was trained on one of its groups (module docstring)."""
    if len(point_groups(data[b])) >= 2:
        return choose_prior_weight(m, params, q_of, data[b], centre=centres[b], grid=grid, prior_shape=shape,
                                   distance_weight=distance_weight, max_iter=max_iter, noise_tol=noise_tol)
    splits, cents = [], []
    for c, d in enumerate(data):
        if c == b:
            continue
        for held, kept in leave_group_out(d):  # trained on one group (the held one), tested on the others
            splits.append((kept, held))
            cents.append(centres[c])  # unit c's own prior centre: the mean of the units other than c
    return best_prior_weight(m, params, q_of, splits, cents, grid=grid, prior_shape=shape,
                             distance_weight=distance_weight, max_iter=max_iter, noise_tol=noise_tol)


def _unit(m, model, params, free, fit, data, q, reduction, weight, distance_weight) -> Calibration:
    """One unit's :class:`Calibration` from its problem of the batched fit, cut to its own parameters (its
    padding rows are zero)."""
    idx = [j for j, f in enumerate(free.tolist()) if f]
    kept = tuple(params[j] for j in idx)
    solver = fit.solver if fit.solver.jac is None else replace(fit.solver, jac=fit.solver.jac[..., idx])
    own = replace(fit, params=kept, x=fit.x[:, idx], mask=fit.mask[:, idx], scale=fit.scale[:, idx], solver=solver)
    x = fit.errors[0]
    res = residual_report(m, q, x, FixedPoints.of(data, distance_weight=distance_weight, dtype=q.dtype))
    return Calibration(model=m, name=model, params=kept, x=x, sd=_parameter_sd(own, _dof(data, m.setup, len(kept))),
                       reduction=reduction, fit=own, regularization=weight, residuals=res,
                       weights=torch.ones(len(data), dtype=q.dtype, device=q.device), data=data,
                       warnings=tuple(fit_warnings(own, m, kept)))
