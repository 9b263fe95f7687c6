"""The simulated actual robot and instrument (the paper's SPM), and first-order uncertainty.

Measurement of a planned pose ``q`` (the joint *reading*) on trial ``t``:
``p = tcp(q + dq, e_true) + n`` with joint-encoder errors ``dq ~ N(0, diag(joint_std^2))`` and
instrument noise ``n ~ N(0, sigma^2 I)``, ``sigma = R / sqrt(3)`` (eqs. 37-40: the RMS radius of
``n`` is ``R``). Each repeat draws new ``dq`` and ``n``; repeats are averaged. Evaluation moves
the actual robot to the evaluation poses with fresh joint errors.

First-order prediction (for a planner who does not know the truth): with the identification
Jacobian ``J`` of the free parameters and the per-point noise covariance
``C = (sigma^2 I + J_q S_q J_q^T) / repeats``, the estimate's covariance is
``(J^T J)^-1 J^T C J (J^T J)^-1``; a model that leaves parameters out is biased by the part of
their effect its columns absorb, ``(J^T J)^-1 J^T J_out e_out``.
"""

from __future__ import annotations

import math

import torch

from .kinematics import Chain
from . import _kernels as kernels
from .jacobian import joint_jacobian
from .model import as_model
from .util import derive_seed

__all__ = ["measure", "move", "noise_covariance", "predicted_covariance", "predicted_errors", "instrument_sigma",
           "instrument_variance"]


def instrument_sigma(repeatability: float) -> float:
    """Per-axis standard deviation of the instrument's noise, m, from its repeatability ``R`` (m):
    ``sigma = R / sqrt(3)`` (eqs. 37-40: R is the RMS radius of the 3-D noise, ``E|n|^2 = 3 sigma^2``).
    The one place this conversion is made (with :func:`instrument_variance`)."""
    return repeatability / math.sqrt(3.0)


def instrument_variance(repeatability: float) -> float:
    """``sigma^2 = R^2 / 3``, m^2, computed as such (``instrument_sigma(R) ** 2`` differs in the last bit)."""
    return repeatability**2 / 3.0


def measure(model, q: torch.Tensor, e_true: torch.Tensor, joint_dq: torch.Tensor, instrument: torch.Tensor,
            context: dict | None = None):
    """The one simulator of a measurement: what the instrument reports of the actual robot at the planned
    readings, with the given draws, averaged over the repeats (:func:`simulate` draws them; a campaign
    draws its own in its own order and calls this).

    Args:
        model: a chain (its end point is measured) or a :class:`~torchcal.model.CalibrationModel`.
        q: planned joint readings, rad, ``(n, n_joints)``.
        e_true: the true parameters of ``model``, SI, ``(T, n_params)``.
        joint_dq: joint-encoder errors, rad, ``(T, repeats, n, n_joints)``.
        instrument: instrument noise, m, ``(T, repeats, n, 3)`` (``(T, repeats, n, K, 3)`` for a marker
            body; on the probe origin for a pose setup).
        context: the per-sample measured scalars the model's terms need (a temperature profile, deg C),
            ``{name: (n,) or (T, n)}``; the same at every repeat.

    Returns:
        ``(T, n, 3)`` points, ``(T, n, K, 3)`` marker bodies, ``(T, n, 4, 4)`` poses (averaging frames is
        first-order: use one repeat for poses).
    """
    model = as_model(model)
    T, r = joint_dq.shape[:2]
    if context is not None:
        context = {k: torch.as_tensor(v, dtype=q.dtype, device=q.device).expand(T, q.shape[0]).repeat_interleave(r, 0)
                   for k, v in context.items()}
    y = model.predict((q + joint_dq).reshape(T * r, *joint_dq.shape[2:]), e_true.repeat_interleave(r, 0), context)
    y = y.reshape((T, r) + y.shape[1:])
    if model.kind == "pose":
        y = y.clone()
        y[..., :3, 3] = y[..., :3, 3] + instrument.reshape(y.shape[:3] + (3,))
        return y.mean(1)
    y = y + instrument.reshape(y.shape)
    return (y[:, :, :, 0] if model.kind == "point" else y).mean(1)


def move(chain: Chain, q: torch.Tensor, e_true: torch.Tensor, joint_dq: torch.Tensor) -> torch.Tensor:
    """Actual TCP of the true robot at readings ``q (n, nj)`` with joint errors ``(T, n, nj)`` -> ``(T, n, 3)``."""
    return kernels.tcp(chain, q + joint_dq, e_true[:, None, :])


def noise_covariance(chain: Chain, q: torch.Tensor, joint_std: torch.Tensor, repeatability: float,
                     repeats: int) -> torch.Tensor:
    """Per-point covariance of an averaged measurement at the nominal model, m^2, ``(n, 3, 3)``."""
    Jq = joint_jacobian(chain, q)
    C = Jq @ torch.diag_embed(joint_std**2).expand(q.shape[0], -1, -1) @ Jq.transpose(-1, -2)
    C = C + instrument_variance(repeatability) * torch.eye(3, dtype=q.dtype, device=q.device)
    return C / repeats


def predicted_covariance(J: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Covariance of the least-squares estimate: ``J (3 n, P)`` SI, ``C (n, 3, 3)`` -> ``(P, P)``."""
    A = torch.linalg.inv(J.T @ J)
    n = C.shape[0]
    Jb = J.reshape(n, 3, -1)
    middle = torch.einsum("nip,nij,njq->pq", Jb, C, Jb)
    return A @ middle @ A


def predicted_errors(J_eval: torch.Tensor, cov: torch.Tensor, bias: torch.Tensor, C_eval: torch.Tensor) -> torch.Tensor:
    """Predicted RMS position error after calibration at each evaluation point, m, ``(n_e,)``.

    ``J_eval (n_e, 3, P)`` of the free parameters, ``cov (P, P)``, ``bias (n_e, 3)`` the
    model-structure error at the points, ``C_eval (n_e, 3, 3)`` the joint-noise covariance there.
    """
    var = torch.einsum("nip,pq,niq->n", J_eval, cov, J_eval)
    return (bias.pow(2).sum(-1) + var + torch.diagonal(C_eval, dim1=-2, dim2=-1).sum(-1)).sqrt()


def trial_generators(seed: int, trials: int, *parts) -> list[torch.Generator]:
    """One generator per trial, seeded from ``(seed, parts, t)``: trial ``t`` draws the same numbers
    whatever the number of trials, the batch it runs in or the process."""
    return [torch.Generator().manual_seed(derive_seed(seed, *parts, t)) for t in range(trials)]


def draw_trials(gens: list, n: int, *, joint_std: torch.Tensor, sigma: float, repeats: int = 1, points: int = 1,
                eval_sizes=(), dtype=torch.float64):
    """The one seed rule of every simulation: trial ``t`` draws from its own generator ``gens[t]``
    (:func:`trial_generators`), in this order, its joint errors at the measurements ``(repeats, n, nj)`` rad
    (``N(0, joint_std^2)``), its instrument noise ``(repeats, n, points, 3)`` m (``sigma`` per axis) and, per
    evaluation set, its joint errors there ``(n_e, nj)`` rad. Returned stacked over trials in ``dtype``, on the
    CPU where the generators are; a campaign that draws its true errors per trial goes on with the same
    generators."""
    cpu = torch.device("cpu")
    T, nj = len(gens), joint_std.shape[-1]
    js = joint_std.to(device=cpu, dtype=dtype)
    dq = torch.empty(T, repeats, n, nj, dtype=dtype, device=cpu)
    noise = torch.empty(T, repeats, n, points, 3, dtype=dtype, device=cpu)
    dq_eval = [torch.empty(T, m, nj, dtype=dtype, device=cpu) for m in eval_sizes]
    for t, g in enumerate(gens):
        dq[t] = torch.randn(repeats, n, nj, generator=g, dtype=dtype, device=cpu) * js
        noise[t] = torch.randn(repeats, n, points, 3, generator=g, dtype=dtype, device=cpu) * sigma
        for d, m in zip(dq_eval, eval_sizes):
            d[t] = torch.randn(m, nj, generator=g, dtype=dtype, device=cpu) * js
    return dq, noise, dq_eval


def simulate(model, q: torch.Tensor, truth: torch.Tensor, *, joint_std, repeatability: float = 5e-5,
             repeats: int = 1, seed: int = 0, trials: int | None = None, context: dict | None = None) -> torch.Tensor:
    """Simulated measurements of the actual robot: ``T`` trials at the planned readings ``q``.

    Each trial has its own generator (:func:`trial_generators`, :func:`draw_trials`): joint-encoder
    errors ``N(0, joint_std^2)`` and instrument noise ``N(0, (R / sqrt 3)^2)`` per axis, ``repeats``
    repeats averaged.

    Args:
        model: a :class:`~torchcal.model.CalibrationModel` or a chain (point measurements).
        q: planned joint readings, rad, ``(N, n_joints)``.
        truth: the true parameters, SI, ``(n_params,)`` or ``(T, n_params)``.
        joint_std: rad per joint ``(n_joints,)`` (or one float). repeatability: R, m.
        context: per-sample measured scalars of the model's terms, ``{name: (N,) or (T, N)}`` (:func:`measure`).

    Returns:
        ``(T, N, 3)`` points (chains and point setups), ``(T, N, K, 3)`` marker bodies; pose setups
        are simulated with position noise only on the probe origin, ``(T, N, 4, 4)``.
    """
    m = as_model(model)
    truth = truth if truth.ndim == 2 else truth[None].expand(trials or 1, -1)
    T, N, n = truth.shape[0], q.shape[0], q.shape[-1]
    js = torch.as_tensor(joint_std, dtype=q.dtype, device="cpu").expand(n)
    dq, noise, _ = draw_trials(trial_generators(seed, T, "simulate"), N, joint_std=js,
                               sigma=instrument_sigma(repeatability), repeats=repeats, points=m.setup.n_markers,
                               dtype=q.dtype)
    return measure(m, q, truth, dq.to(q.device), noise.to(q.device), context)


__all__ += ["simulate", "trial_generators", "draw_trials"]
