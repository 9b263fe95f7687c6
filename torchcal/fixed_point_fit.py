"""Fitting fixed-point data (no instrument): batches of problems, the identifiable set, cross-validation.

The pieces :func:`torchcal.calibrate.calibrate` and :func:`torchcal.fleet.calibrate_fleet` share for
data of kind ``"fixed_point"`` (:mod:`torchcal.fixed_points`):

* :func:`stack`: several data sets (units of a fleet, cross-validation folds) as one batch, padded to one
  sample count (padding samples repeat a real reading and sit at no point: they add zero rows);
* :func:`point_groups`: the groups of fixed points tied together by known distances -- the placements of
  a socket plate; the unit of cross-validation, since a held-out sample of a kept placement is no test;
* :func:`fixed_point_reduction`: the parameters a named model identifies on the data's own Jacobian, the
  base frame's gauge named and removed (:func:`torchcal.identifiability.data_reduction`);
* :func:`heldout_score` and :func:`choose_prior_weight`: the prior weight toward a centre (the nominal, or a
  fleet's mean) with the lowest held-out error, leaving one group of points out at a time, every
  (fold, weight) fit in one batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .fixed_points import FixedPoints
from .identifiability import Reduction, data_reduction
from .identify import identify
from .measurement_setup import MeasurementSetup
from .measurements import Measurements
from .model import CalibrationModel

__all__ = ["PRIOR_GRID", "fixed_point_setup", "stack", "point_groups", "leave_group_out", "fixed_point_reduction", "heldout_score",
           "choose_prior_weight", "best_prior_weight"]

PRIOR_GRID = (0.0, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3)  # prior weights tried by cross-validation (mm^2 per scaled unit^2)


def stack(q_of, sets: Sequence[Measurements], *, distance_weight: float | None = None) -> tuple[torch.Tensor, FixedPoints]:
    """Joint readings ``(B, N, n)`` and :class:`FixedPoints` of ``B`` fixed-point data sets, padded to the
    largest ``N``; ``q_of(data) -> (N_b, n)`` gives a set's readings in the chain's joint order."""
    qs = [q_of(d) for d in sets]
    N = max(q.shape[0] for q in qs)
    q = torch.stack([torch.cat([x, x[-1:].expand(N - x.shape[0], -1)]) for x in qs])
    return q, FixedPoints.of(list(sets), distance_weight=distance_weight, dtype=q.dtype, device=q.device)


def point_groups(data: Measurements) -> list[tuple[int, ...]]:
    """The fixed points of ``data`` in groups tied by known distances (connected components; a point with no
    distance is a group of its own), each sorted, in the order of their first point. For MUKCa data a group
    is one placement of the socket plate."""
    parent = list(range(data.n_points))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j, _ in data.distances:
        parent[root(i)] = root(j)
    groups: dict[int, list[int]] = {}
    for k in range(data.n_points):
        groups.setdefault(root(k), []).append(k)
    return sorted((tuple(g) for g in groups.values()), key=lambda g: g[0])


def leave_group_out(data: Measurements) -> list[tuple[Measurements, Measurements]]:
    """``(train, test)`` for every group of :func:`point_groups`: the test set holds the group's samples,
    the training set the others'. Fewer than two groups: no split (an empty list)."""
    groups = point_groups(data)
    if len(groups) < 2:
        return []
    out = []
    for g in groups:
        held = torch.isin(data.point_id, torch.tensor(g, dtype=torch.long, device=data.point_id.device))
        out.append((data.subset((~held).nonzero()[:, 0]), data.subset(held.nonzero()[:, 0])))
    return out


def fixed_point_setup(chain, tool=None, dtype=torch.float64, device=None) -> MeasurementSetup:
    """The measurement setup of fixed-point data on ``chain``: no instrument; the tool point ``tool`` (``(1, 3)``
    m in the tip frame) when given, else the tip's origin -- with its errors -- unless the chain ends in a tool
    link of its own."""
    if tool is not None:
        tool = torch.as_tensor(tool, dtype=dtype, device=device).reshape(-1, 3)
        if tool.shape != (1, 3):
            raise ValueError(f"tool for fixed-point data is the tool point, (1, 3) m in the tip frame, got "
                             f"shape {tuple(tool.shape)}")
    elif not any(link.name == "tool" for link in chain.links):
        tool = torch.zeros(1, 3, dtype=dtype, device="cpu" if device is None else device)
    return MeasurementSetup("fixed_point", None, tool)


def candidate_params(model: CalibrationModel, name: str) -> list[str]:
    """The parameters a named model may identify on fixed-point data (before the reduction): ``registration``
    the tool point, ``offsets`` the joint offsets and the tool point, ``geometric`` / ``physical`` all."""
    tool = list(model.setup_names)  # fixed-point data: no instrument, no marker body -- the tool point alone
    if name == "registration":
        return tool
    if name == "offsets":
        return list(model.offset_names) + tool
    return list(model.names)


def fixed_point_reduction(model: CalibrationModel, name: str, q: torch.Tensor, fixed: FixedPoints) -> Reduction:
    """The identifiable parameters of model ``name`` on fixed-point data ``q (N, n)`` / ``fixed`` (one problem):
    :func:`candidate_params` reduced on the data's gauge-free Jacobian at the nominal."""
    return data_reduction(model, q, fixed, params=candidate_params(model, name))


def heldout_score(model: CalibrationModel, x: torch.Tensor, q: torch.Tensor, fixed: FixedPoints) -> torch.Tensor:
    """Held-out error of parameters ``x (B, P)`` on fixed-point data ``q (B, N, n)`` / ``fixed`` (B problems):
    the mean squared row per sample, ``(|p - m|^2 summed + weighted distance errors^2) / N``, m^2, ``(B,)``."""
    r = model.residual(q, x, fixed)
    return r.pow(2).sum(-1) / fixed.valid.sum(-1).clamp_min(1).to(r.dtype)


def choose_prior_weight(model: CalibrationModel, params: Sequence[str], q_of, data: Measurements, *,
                        centre: torch.Tensor | None = None, validation: Measurements | None = None,
                        grid: Sequence[float] = PRIOR_GRID, prior_shape: torch.Tensor | None = None,
                        distance_weight: float | None = None, max_iter: int = 100,
                        noise_tol: float | None = None) -> tuple[float, tuple[tuple[float, float], ...]]:
    """The weight of :data:`PRIOR_GRID` whose fit toward ``centre`` (``(n_params,)`` SI, default the nominal)
    has the lowest held-out :func:`heldout_score`: on ``validation`` (fits on all of ``data``), or leaving each
    group of :func:`point_groups` out in turn (mean over the groups); every fit in one batch. ``prior_shape``
    ``(P,)`` multiplies the weight per parameter (a fleet's precisions). Returns ``(weight, ((weight, score m^2),
    ...))``; with fewer than two groups and no validation data, ``(0.0, ())``."""
    splits = [(data, validation)] if validation is not None else leave_group_out(data)
    return best_prior_weight(model, params, q_of, splits, None if centre is None else [centre] * len(splits), grid=grid,
                             prior_shape=prior_shape, distance_weight=distance_weight, max_iter=max_iter,
                             noise_tol=noise_tol)


def best_prior_weight(model: CalibrationModel, params: Sequence[str], q_of, splits, centres=None, *,
                      grid: Sequence[float] = PRIOR_GRID, prior_shape: torch.Tensor | None = None,
                      distance_weight: float | None = None, max_iter: int = 100,
                      noise_tol: float | None = None) -> tuple[float, tuple[tuple[float, float], ...]]:
    """The weight of ``grid`` with the lowest mean :func:`heldout_score` over ``splits`` (``(train, test)`` data
    pairs), each fitted toward its centre of ``centres`` (``(n_params,)`` SI each; None: the nominal), every
    (split, weight) fit in one batch; ``prior_shape (P,)`` multiplies the weight per parameter. ``(0.0, ())``
    without splits."""
    if not splits:
        return 0.0, ()
    G = len(grid)
    train = [tr for tr, _ in splits for _ in range(G)]
    test = [te for _, te in splits for _ in range(G)]
    qt, ft = stack(q_of, train, distance_weight=distance_weight)
    w = torch.tensor(list(grid) * len(splits), dtype=qt.dtype, device=qt.device)
    pw = w[:, None] * (prior_shape.to(qt.dtype)[None] if prior_shape is not None else torch.ones(1, len(params),
                                                                                                   dtype=qt.dtype,
                                                                                                   device=qt.device))
    x0 = None if centres is None else torch.stack([c for c in centres for _ in range(G)]).to(qt.dtype)
    fit = identify(model, qt, ft, params, scaling="jac", prior_weight=pw, errors0=x0, max_iter=max_iter,
                   noise_tol=noise_tol)
    qv, fv = stack(q_of, test, distance_weight=distance_weight)
    score = heldout_score(model, fit.errors, qv, fv).reshape(len(splits), G).mean(0)
    best = min(range(G), key=lambda j: (round(float(score[j]), 15), -grid[j]))
    return float(grid[best]), tuple(zip(grid, score.tolist()))
