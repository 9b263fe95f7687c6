"""Held-out evaluation of a calibrated model on other measurements.

``evaluate(calibration, data)`` predicts every sample of ``data`` with the calibrated model and
compares with what the instrument measured: position errors (the probe origin for pose data,
each marker for a marker body), and for pose data the rotation angle between predicted and
measured frames. By default nothing is refitted (same instrument placement). With
``reregister=True`` only the instrument-to-base transform is identified again on ``data`` (an
instrument that was moved); the robot and the tool stay as calibrated.

Fixed-point data (no instrument, :mod:`torchcal.fixed_points`) are judged by what they can tell: how well
the predicted tool points of one fixed point agree (per point the RMS distance to their mean; a sample's
``position_error`` is its distance to that mean) and the error of every known distance between the
points' means. On placements not used for the fit, both are held-out tests of the calibrated robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .calibrate import data_context, joint_readings, measured_tensor
from .fixed_points import FixedPoints, consistency, distance_errors
from .identify import identify
from .measurement_setup import MeasurementSetup
from .measurements import Measurements
from .model import CalibrationModel
from .registration import kabsch

__all__ = ["Evaluation", "evaluate", "position_errors"]


@dataclass(frozen=True)
class Evaluation:
    """Errors of a calibrated model on one data set (SI inside, mm / deg in :meth:`summary`).

    Attributes:
        source: the data's source. n: samples. reregistered: whether the instrument frame was refitted.
        position_error: per sample and point, m, ``(N, K)``.
        rotation_error: per sample, rad, ``(N,)`` (pose data), else None.
        consistency: fixed-point data: per fixed point the RMS distance of its predicted tool points to their
            mean, m, ``(K,)``; else None.
        distance_error: fixed-point data: predicted minus known distance of every distance, m, ``(D,)``.
        point_labels: fixed-point data: the points' names.
    """

    source: str
    n: int
    reregistered: bool
    position_error: torch.Tensor = field(repr=False)
    rotation_error: torch.Tensor | None = field(default=None, repr=False)
    consistency: torch.Tensor | None = field(default=None, repr=False)
    distance_error: torch.Tensor | None = field(default=None, repr=False)
    point_labels: tuple[str, ...] = field(default=(), repr=False)

    def summary(self, point: int | None = None) -> dict:
        """``position_mean_mm, position_rms_mm, position_max_mm`` (over samples and points, or for
        one ``point`` of a marker body) and, for pose data, ``rotation_mean_deg, rotation_max_deg``; for
        fixed-point data ``consistency_rms_mm`` (the mean over the points of their RMS about their mean),
        ``consistency_max_mm`` (the worst point), ``consistency_pooled_rms_mm`` (over all samples),
        ``distance_error_mm`` (mean absolute error of the known distances) and ``distance_max_mm``."""
        e = self.position_error if point is None else self.position_error[:, point:point + 1]
        out = {"path": self.source, "n": self.n, "reregistered": self.reregistered,
               "position_mean_mm": float(e.mean()) * 1e3, "position_rms_mm": float(e.pow(2).mean().sqrt()) * 1e3,
               "position_max_mm": float(e.max()) * 1e3}
        if self.rotation_error is not None:
            out["rotation_mean_deg"] = math.degrees(float(self.rotation_error.mean()))
            out["rotation_max_deg"] = math.degrees(float(self.rotation_error.max()))
        if self.consistency is not None:
            c, d = self.consistency, self.distance_error.abs()
            out["consistency_rms_mm"] = float(c.nanmean()) * 1e3
            out["consistency_max_mm"] = float(c.nan_to_num(0.0).max()) * 1e3
            out["consistency_pooled_rms_mm"] = out["position_rms_mm"]
            out["distance_error_mm"] = float(d.mean()) * 1e3 if d.numel() else None
            out["distance_max_mm"] = float(d.max()) * 1e3 if d.numel() else None
        return out


def position_errors(model, q: torch.Tensor, x: torch.Tensor, data: Measurements):
    """``(position (N, K) m, rotation (N,) rad or None)`` of ``model`` at ``x`` on ``data``."""
    pred = model.predict(q, x, data_context(model, data))
    if model.kind == "pose":
        Rp, pp = pred[..., :3, :3], pred[..., :3, 3]
        pos = (pp - data.poses[:, :3, 3]).norm(dim=-1)[:, None]
        D = Rp.transpose(-1, -2) @ data.poses[:, :3, :3]
        cos = ((torch.diagonal(D, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        return pos, torch.arccos(cos)
    return (pred - data.points).norm(dim=-1), None


def evaluate(calibration, data: Measurements, *, reregister: bool = False) -> Evaluation:
    """Errors of ``calibration`` (a :class:`~torchcal.calibrate.Calibration`) on ``data`` (module docstring)."""
    m = calibration.model
    q = joint_readings(m.chain, data)
    if data.kind != m.kind or (m.kind == "markers" and data.n_markers != m.setup.n_markers):
        raise ValueError(f"{data.source}: {data.kind} data ({data.n_markers} point(s) a sample) cannot evaluate a "
                         f"model calibrated on {m.kind} data ({m.setup.n_markers})")
    x = calibration.x
    if reregister and m.kind == "fixed_point":
        raise ValueError("reregister: fixed-point data have no instrument frame to register")
    if reregister:
        m, x = _reregistered(calibration, data, q)
    if data.kind == "fixed_point":
        return _fixed_point_evaluation(m, x, q, data)
    pos, rot = position_errors(m, q, x, data)
    return Evaluation(source=data.source, n=len(data), reregistered=reregister, position_error=pos, rotation_error=rot)


def _reregistered(calibration, data: Measurements, q: torch.Tensor) -> tuple[CalibrationModel, torch.Tensor]:
    """The calibrated model with its instrument frame identified again on ``data`` (the robot and the tool as
    calibrated): a closed-form rigid fit of the predicted (old frame) to the measured positions, then the
    instrument increments refined by the LM."""
    m, x = calibration.model, calibration.x
    inst = [n for n in m.names if n.startswith("instrument.")]
    if not inst:
        raise ValueError("reregister needs a model with an instrument frame")
    pred = m.predict(q, x, data_context(m, data))
    P = pred[:, :3, 3] if m.kind == "pose" else pred.reshape(-1, 3)
    Mx = data.poses[:, :3, 3] if m.kind == "pose" else data.points.reshape(-1, 3)
    R, t = kabsch(P, Mx)
    T = torch.eye(4, dtype=x.dtype, device=x.device)
    T[:3, :3], T[:3, 3] = R, t
    s = m.setup
    setup = MeasurementSetup(s.kind, T @ calibration.frames()["instrument_from_base"], s.tool, s.identify_instrument,
                             s.identify_tool, s.rotation_weight)
    m2 = CalibrationModel(m.chain, setup, m.terms)
    x0 = x.clone()  # the tool keeps its calibrated values, the instrument increments restart at zero
    x0[[m.names.index(n) for n in inst]] = 0.0
    fit = identify(m2, q, measured_tensor(data), inst, errors0=x0, scaling="jac", max_iter=100,
                   context=data_context(m2, data))
    return m2, fit.errors[0]


def _fixed_point_evaluation(m: CalibrationModel, x: torch.Tensor, q: torch.Tensor, data: Measurements) -> Evaluation:
    """Per-point consistency and distance errors of fixed-point data (module docstring)."""
    fixed = FixedPoints.of(data, dtype=q.dtype, device=q.device)
    p = m.predict(q[None], x[None])[..., 0, :]
    per_point, _ = consistency(p, fixed)
    pos = fixed.centred(p)[0].norm(dim=-1)[:, None]  # each sample's distance to its point's mean
    return Evaluation(source=data.source, n=len(data), reregistered=False, position_error=pos,
                      consistency=per_point[0], distance_error=distance_errors(p, fixed)[0, :len(data.distances)],
                      point_labels=data.point_labels)
