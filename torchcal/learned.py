"""Learned residuals with a physical inductive bias, selected by cross-validation, fitted with the geometry.

Terms. A learned term is stored on the :class:`~torchcal.model.CalibrationModel` like any error
term but has no parameters in ``x`` (``names == ()``, an empty basis); it is fixed while the LM runs:

* :class:`LearnedJointTerm` -- per-joint corrections ``dq (..., n)`` rad as a smooth function of the
  configuration (``joint_offset(q)``), added to the actual joint values like compliance would be;
* :class:`LearnedCartesianTerm` -- a Cartesian offset of the measured point(s), m, in the robot base
  frame (``cartesian_offset(q)``), the old ``ResidualMLP`` idea.

Both are small tanh MLPs on *gravity-aligned* features (:func:`gravity_features`): the direction of
gravity seen in the frame after every joint (for parallel joints these are sin/cos of their
cumulative angles, which is what a gravity load depends on) and sin/cos of every joint angle (gear
effects), standardised on the training data. The output layer starts at zero.

Fit (:func:`fit_hybrid`, one objective: the LM's sum of squared residual rows, mm): the geometric and
physical parameters by the batched LM (:func:`torchcal.identify.identify`); the network by Adam on
the residual the LM leaves, linearised in the network output (``r + A o``, ``A`` the residual's
derivative w.r.t. a joint offset -- central differences -- or the instrument rotation for a Cartesian
offset); then the LM again with the network as a fixed offset, alternating until the cost stops
falling.

Selection (:func:`select`), on the training data only, ``folds``-fold cross-validation (the folds of
:func:`torchcal.calibrate.calibrate`'s regularisation CV): physical term sets are compared by the
held-out mean position error of per-fold LM fits (all folds one batch, held-out samples weighted 0);
then every network candidate (kind x hidden size x weight decay) is trained per fold on what the
chosen physical model leaves -- all of one size at once, from :data:`RESTARTS` starts raced after
:data:`RACE` steps (:func:`torchcal.nets.train_linearised`; a fold's CV error is that of its best start
by training loss). A candidate is kept only when its mean CV gain over the simpler model
exceeds ``z`` standard errors of the per-fold differences and ``min_rel_gain`` (0.5 %) of the
simpler model's CV error; otherwise it is switched off and the
selection says so.

Campaigns (:func:`identify_with_terms`): the Monte Carlo studies of :mod:`torchcal.campaign` fit one
:class:`ResidualMLP` (a Cartesian correction on ``(sin q, cos q)``) per simulated problem, all problems in
one batch, bi-level with the LM.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .identifiability import reduction_of
from .identify import identify
from .kinematics import Chain
from . import _kernels as kernels
from .model import CalibrationModel
from .nets import StackedMLP, init_mlp, train_linearised
from .nongeometric import GravityCompliance, JointHarmonics
from .progress import progress_bar
from .terms import ErrorTerm
from .util import derive_seed, kfold

__all__ = ["ResidualMLP", "TermIdentification", "identify_with_terms", "gravity_features", "LearnedJointTerm", "LearnedCartesianTerm", "select", "fit_hybrid", "HybridFit",
           "physical_candidates", "NET_GRID", "linearize"]

log = logging.getLogger("torchcal")


# (kind, hidden) x weight decays tried by the selection
NET_GRID = {"kinds": ("joint", "cartesian"), "hidden": (4, 16), "weight_decay": (1e-5, 1e-4, 1e-3)}
OUT_SCALE = {"joint": 1e-4, "cartesian": 1e-4}  # rad / m per unit network output
# every network is trained from RESTARTS starts, raced: after RACE of its Adam steps only the start of lowest
# training loss goes on (a network's fit depends on its start: single starts of one candidate differ by up to
# 30 % in training loss on the UR10, which made the selection a draw of the starts)
RESTARTS, RACE = 4, 50
TRUST_REACH = 3.0  # the learned output fades beyond ~3 median nearest-neighbour spacings from the data


def periodic_joints(chain: Chain, q: torch.Tensor, multiple: int = 1) -> tuple[int, ...]:
    """Revolute joints whose readings in ``q (N, n)`` span a whole period ``2 pi / multiple``.

    A periodic function of a joint angle (a gear harmonic, a ``sin q_j`` feature) is pinned down by
    the data only over the range they cover; fitted on a part of a turn it extrapolates freely (the
    UR10's Series C covers 2.2 rad of joint 1; Series B lies outside it, where harmonics fitted on C
    add 9.8 mm). Such joints get no periodic terms."""
    span = (q.amax(0) - q.amin(0)).tolist() if q.shape[0] else [0.0] * chain.n_joints
    return tuple(j for j, rev in enumerate(chain.joint_is_rotation) if rev and span[j] >= 2 * math.pi / multiple - 1e-9)


def gravity_features(chain: Chain, q: torch.Tensor, gravity=(0.0, 0.0, -1.0),
                     trig_joints: Sequence[int] | None = None) -> torch.Tensor:
    """``(..., 3 n + 2 m)``: gravity's direction in the frame after every joint (3 each, nominal chain)
    and ``sin q_j, cos q_j`` of the ``m`` joints ``trig_joints`` (default all; the learned terms use
    :func:`periodic_joints` of their training data). Smooth everywhere (no square roots, no atan2)."""
    Rs, _, (R_end, _) = kernels.elementary_frames(chain, q, None)
    g = torch.tensor(gravity, dtype=q.dtype, device=q.device)
    out = []
    for k, e in enumerate(chain.elementaries):
        if e.joint is not None:
            R = Rs[k + 1] if k + 1 < len(Rs) else R_end
            out.append((R.transpose(-1, -2) @ g).expand(q.shape[:-1] + (3,)))
    qt = q if trig_joints is None else q[..., list(trig_joints)]
    return torch.cat(out + [torch.sin(qt), torch.cos(qt)], -1)


class _Net(ErrorTerm):
    """A tanh MLP ``features -> out``: weights ``W_i (a, b)``, biases ``(b,)``, fixed (no gradients kept)."""

    def __init__(self, chain, weights, biases, mean, std, out_scale, gravity=(0.0, 0.0, -1.0), lo=None, hi=None,
                 trig_joints=None, support=None, reach: float = TRUST_REACH):
        self.chain = chain
        self.trig_joints = None if trig_joints is None else tuple(trig_joints)
        # trust region: the output fades as exp(-d^2 / (2 h^2)) with the distance d of a configuration's
        # standardised features to the nearest training sample, h = reach x the training samples' median
        # nearest-neighbour distance -- near the data the net applies in full, far from it (another part
        # of the workspace) the model falls back to its physical terms instead of extrapolating
        self.support = None if support is None else support.detach()
        self.bandwidth = None
        if self.support is not None and self.support.shape[0] > 1:
            d = torch.cdist(self.support, self.support)
            d.fill_diagonal_(float("inf"))
            self.bandwidth = float(reach * d.min(-1).values.median())
        self._last = (None, None)
        # standardised features are clamped to the training range: outside it the net stays flat
        # instead of extrapolating (Series B's configurations lie partly outside Series C's)
        self.lo = None if lo is None else lo.detach()
        self.hi = None if hi is None else hi.detach()
        self.weights = tuple(w.detach() for w in weights)
        self.biases = tuple(b.detach() for b in biases)
        self.mean, self.std = mean.detach(), std.detach()
        self.out_scale = float(out_scale)
        self.gravity = tuple(gravity)
        self.names = ()

    @property
    def hidden(self) -> int:
        return self.weights[0].shape[1]

    def to(self, device=None, dtype=None) -> _Net:
        """The same network with its tensors (weights, standardisation, range, support) on ``device`` / in
        ``dtype``."""
        move = lambda t: None if t is None else t.to(device=device, dtype=dtype)
        out = copy.copy(self)
        out.weights, out.biases = tuple(move(w) for w in self.weights), tuple(move(b) for b in self.biases)
        out.mean, out.std, out.lo, out.hi, out.support = (move(t) for t in (self.mean, self.std, self.lo, self.hi,
                                                                             self.support))
        out._last = (None, None)
        return out

    def trust(self, h: torch.Tensor) -> torch.Tensor:
        """``(...,)`` in (0, 1]: how far standardised features ``h (..., F)`` lie from the training samples."""
        if self.bandwidth is None or self.bandwidth <= 0:
            return torch.ones(h.shape[:-1], dtype=h.dtype, device=h.device)
        flat = h.reshape(-1, h.shape[-1])
        d = torch.cat([torch.cdist(c, self.support.to(h.dtype)).min(-1).values for c in flat.split(4096)])
        return torch.exp(-0.5 * (d / self.bandwidth) ** 2).reshape(h.shape[:-1])

    def output(self, q: torch.Tensor) -> torch.Tensor:
        # the solver evaluates the same readings many times, often through a new view of them: the same
        # memory (the last readings are kept alive, so an equal address is theirs), layout and version
        key = (q.data_ptr(), tuple(q.shape), q.stride(), q._version, q.dtype, q.device)
        if self._last[0] is not None and self._last[0][1] == key:
            return self._last[1]
        h = (gravity_features(self.chain, q, self.gravity, self.trig_joints) - self.mean) / self.std
        w = self.trust(h)
        if self.lo is not None:
            h = torch.maximum(torch.minimum(h, self.hi.to(q.dtype)), self.lo.to(q.dtype))
        for i, (wt, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ wt.to(q.dtype) + b.to(q.dtype)
            if i < len(self.weights) - 1:
                h = torch.tanh(h)
        out = self.out_scale * h * w[..., None]
        self._last = ((q, key), out)
        return out

    def __repr__(self):
        return f"{type(self).__name__}(hidden={self.hidden}, depth={len(self.weights) - 1})"


class LearnedJointTerm(_Net):
    """Learned per-joint corrections, rad: ``joint_offset(q (..., n)) -> (..., n)`` (module docstring)."""

    kind = "joint"

    def joint_offset(self, q):
        return self.output(q)


class LearnedCartesianTerm(_Net):
    """Learned Cartesian offset of the measured point, m, robot base frame: ``cartesian_offset(q) -> (..., 3)``."""

    kind = "cartesian"
    acts_on = "point"

    def cartesian_offset(self, q):
        return self.output(q)


class _Shift(ErrorTerm):
    """A fixed joint offset per sample (for the finite-difference linearisation)."""

    def __init__(self, dq):
        self.dq = dq

    def joint_offset(self, q):
        return self.dq


def _samples(model, meas):
    return meas.unsqueeze(-2) if model.kind == "point" else meas


def linearize(model: CalibrationModel, q: torch.Tensor, x: torch.Tensor, meas: torch.Tensor, kind: str = "joint",
              step: float = 1e-6):
    """Residual rows ``r (B, N, R)`` and ``A (B, N, R, n_out)`` (both mm) with ``r + A o`` the residual
    after a joint offset (``kind="joint"``, ``o`` rad) or a base-frame Cartesian offset (``o`` m).
    ``q (N, n)``, ``x (B, P)``, ``meas`` as identify takes it (one problem's, shared)."""
    B, N = x.shape[0], q.shape[0]
    qb = q.expand(B, N, q.shape[-1]).contiguous()
    mb = _samples(model, meas).expand((B,) + _samples(model, meas).shape)
    R = model.setup.rows_per_sample
    r = 1e3 * model.residual(qb, x, mb).reshape(B, N, R)
    if kind == "cartesian":
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        Ri = eye if model.setup.instrument is None else model.setup.instrument[:3, :3].to(q.dtype)
        A = torch.zeros(R, 3, dtype=q.dtype, device=q.device)
        K = 1 if model.kind == "pose" else R // 3
        for k in range(K):
            A[3 * k:3 * k + 3] = 1e3 * Ri
        return r, A.expand(B, N, R, 3)
    cols = []
    for j in range(q.shape[-1]):
        d = torch.zeros_like(qb)
        d[..., j] = step
        rp = model.with_terms(_Shift(d)).residual(qb, x, mb)
        rm = model.with_terms(_Shift(-d)).residual(qb, x, mb)
        cols.append(1e3 * (rp - rm).reshape(B, N, R) / (2 * step))
    return r, torch.stack(cols, -1)


def physical_candidates(chain: Chain, names: Sequence[str] = ("none", "gravity", "gravity+harmonics"),
                        q: torch.Tensor | None = None) -> dict:
    """Named sets of physical terms, simplest first: ``none``, ``gravity``
    (:class:`~torchcal.nongeometric.GravityCompliance`), ``gravity+harmonics`` (+ once/twice-per-turn
    :class:`~torchcal.nongeometric.JointHarmonics` of the joints whose training readings ``q`` span a
    whole turn, :func:`periodic_joints`; every revolute joint when ``q`` is None)."""
    def harmonics():
        joints = None if q is None else periodic_joints(chain, q)
        return (GravityCompliance(chain),) + ((JointHarmonics(chain, joints=joints),) if joints != () else ())

    table = {"none": lambda: (), "gravity": lambda: (GravityCompliance(chain),), "gravity+harmonics": harmonics}
    return {n: table[n]() for n in names}


def _gain(err_c, err_base):
    """Mean CV gain (base - candidate) and its standard error over folds."""
    d = err_base - err_c
    K = d.shape[0]
    return float(d.mean()), float(d.std(unbiased=True) / math.sqrt(K)) if K > 1 else float("inf")


def select(chain: Chain, setup, q: torch.Tensor, meas: torch.Tensor, *, physical=("none", "gravity",
           "gravity+harmonics"), nets: dict | None = None, folds: int = 5, seed: int = 0, z: float = 1.0,
           prior_weight: float = 0.0, max_iter: int = 100, steps: int = 400,
           min_rel_gain: float = 0.005, start: dict | None = None, noise_tol: float | None = None,
           restarts: int = RESTARTS, race: int = RACE) -> dict:
    """Which physical terms and which learned term pay, by ``folds``-fold CV on the training data
    (module docstring). Returns the selection dict: ``physical`` (the kept set's name), ``learned``
    (``None`` or ``{"kind", "hidden", "weight_decay"}``), ``learned_off_reason``, and the CV tables
    ``physical_cv`` / ``learned_cv`` (mean held-out position error, mm, per candidate; gains and their
    standard errors). ``start``: where the fits start, ``{name: value}`` SI (the registration's tool
    errors, :func:`torchcal.calibrate.registered_setup`); ``noise_tol``: the solver's noise-level stop."""
    nets = NET_GRID if nets is None else nets
    N = q.shape[0]
    test = [t for _, t in kfold(N, folds, seed)]
    W = torch.ones(folds, N, dtype=q.dtype, device=q.device)
    for k, t in enumerate(test):
        W[k, t] = 0.0
    Tm = 1.0 - W  # held-out masks
    ntest = Tm.sum(-1)
    qK = q.expand(folds, *q.shape).contiguous()
    mK = meas.expand((folds,) + meas.shape).contiguous()
    sets = physical_candidates(chain, physical, q)
    fits, errs = {}, {}
    bar = progress_bar(len(sets) + len(nets["kinds"]) * len(nets["hidden"]), "hybrid: cross-validated selection")
    for name, terms in sets.items():
        log.info("hybrid selection: physical terms %r, %d-fold CV", name, folds)
        m = CalibrationModel(chain, setup, terms)
        params = reduction_of(m).kept
        # every fold starts from the fit on all training samples (a start only: each fold converges to its
        # own optimum, its held-out samples weighted 0) -- a few LM iterations instead of a dozen
        full = identify(m, q, meas, params, scaling="jac", prior_weight=prior_weight, max_iter=max_iter,
                        errors0=m.vector(start or {}, q.dtype, q.device), noise_tol=noise_tol)
        fit = identify(m, qK, mK, params, scaling="jac", sample_weights=W, prior_weight=prior_weight,
                       max_iter=max_iter, errors0=full.errors[0], noise_tol=noise_tol)
        rows = m.residual(qK, fit.errors, _samples(m, mK)).reshape(folds, N, -1) * 1e3
        e = m.position_error(rows)
        errs[name] = (e * Tm).sum(-1) / ntest  # (folds,) mm
        fits[name] = (m, fit)
        if bar is not None:
            bar.update(1)
    # physical: walk from the simplest; a richer set replaces the current one only when it pays
    chosen = list(sets)[0]
    phys_table = []
    for name in sets:
        g, se = _gain(errs[name], errs[chosen]) if name != chosen else (0.0, 0.0)
        keep = name != chosen and g > z * se and g > min_rel_gain * float(errs[chosen].mean())
        phys_table.append({"terms": name, "cv_mean_mm": float(errs[name].mean()), "gain_mm": g, "se_mm": se,
                           "vs": chosen, "kept": keep or name == list(sets)[0]})
        if keep:
            chosen = name
    for row in phys_table:
        row["chosen"] = row["terms"] == chosen
    # learned terms on top of the chosen physical model: every candidate x weight decay x fold x restart
    # is a member of one batched training (torchcal.nets), trained on its fold's training rows only
    m, fit = fits[chosen]
    base = errs[chosen]
    net_table, best = _net_candidates(chain, m, q, meas, fit.errors, W, Tm, ntest, nets, seed=seed, steps=steps,
                                      restarts=restarts, base=base, bar=bar, race=race)
    if bar is not None:
        bar.close()
    learned, reason = None, None
    if best is not None and best["gain_mm"] > z * best["se_mm"] and best["gain_mm"] > min_rel_gain * float(base.mean()):
        learned = {k: best[k] for k in ("kind", "hidden", "weight_decay")}
    elif best is not None:
        reason = (f"switched off: best candidate ({best['kind']}, hidden {best['hidden']}, weight decay "
                  f"{best['weight_decay']:g}) gains {best['gain_mm'] * 1e3:.1f} um in CV, not more than "
                  f"{z:g} x its fold-to-fold standard error {best['se_mm'] * 1e3:.1f} um and "
                  f"{min_rel_gain:.1%} of the CV error without it")
    return {"physical": chosen, "physical_cv": phys_table, "learned": learned, "learned_off_reason": reason,
            "learned_cv": net_table, "baseline_cv_mm": float(base.mean()), "folds": folds, "z": z,
            "min_rel_gain": min_rel_gain, "restarts": restarts, "race": race}


def _net_seed(seed: int, hidden: int, restart: int) -> int:
    """One network start per (size, restart), shared by every fold, weight decay and kind: the candidates
    are compared on common random numbers, so their CV differences are about the data."""
    return derive_seed("learned network", seed, hidden, restart)


def _standardised(feats: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
    """Features ``(N, F)`` standardised per fold on its training samples (``W (K, N)`` > 0) and clamped to
    their range: ``X (K, N, F)``."""
    Wn = W / W.sum(-1, keepdim=True)
    mu = Wn @ feats
    sd = torch.stack([(((feats - mu[k]) ** 2) * Wn[k, :, None]).sum(0) for k in range(W.shape[0])]).sqrt()
    sd = torch.where(sd > 1e-9, sd, torch.full_like(sd, float("inf")))
    X = (feats[None] - mu[:, None]) / sd[:, None]
    big = torch.finfo(X.dtype).max
    lo = torch.where(W[..., None] > 0, X, torch.full_like(X, big)).amin(1, keepdim=True)
    hi = torch.where(W[..., None] > 0, X, torch.full_like(X, -big)).amax(1, keepdim=True)
    return torch.maximum(torch.minimum(X, hi), lo)


def _net_candidates(chain, m, q, meas, errors, W, Tm, ntest, nets, *, seed, steps, restarts, race, base, bar):
    """CV table of the learned candidates (module docstring): ``(rows, best row)``. One member per kind x
    hidden size x weight decay x fold x restart, all trained in one :func:`torchcal.nets.train_linearised`
    call per hidden size (module docstring of :mod:`torchcal.nets`: padding a narrow member to the widest
    would cost it the wide one's arithmetic); per fold and candidate the restart of lowest training loss
    is kept. ``W``, ``Tm``: the folds' training and held-out masks ``(folds, N)``, ``ntest`` their sizes."""
    folds, N = W.shape
    if not nets["kinds"] or not nets["hidden"] or not nets["weight_decay"]:
        return [], None
    X = _standardised(gravity_features(chain, q, trig_joints=periodic_joints(chain, q)), W)
    lin = {}
    for kind in nets["kinds"]:
        r, A = linearize(m, q, errors, meas, kind)
        lin[kind] = (r, A * OUT_SCALE[kind])  # the network's output is in units of OUT_SCALE, as the term applies it
    O = max(A.shape[-1] for _, A in lin.values())
    # training rows of each fold (the same count in every fold: the folds are equal-size test sets)
    train_rows = torch.stack([torch.nonzero(W[k] > 0)[:, 0] for k in range(folds)])  # (K, Nt)
    wds = tuple(float(v) for v in nets["weight_decay"])
    # the members of one size: every kind x weight decay x fold x start (the start varies fastest); the same
    # problems for every size, so their data are stacked and gathered once
    members = [(kind, wd, k, s) for kind in nets["kinds"] for wd in wds for k in range(folds) for s in range(restarts)]
    fold = torch.tensor([k for _, _, k, _ in members], device=q.device)
    Xf = X[fold]
    r_all = torch.stack([lin[kind][0][k] for kind, _, k, _ in members])  # (G, N, R)
    A_all = torch.stack([torch.nn.functional.pad(lin[kind][1][k], (0, O - lin[kind][1].shape[-1]))
                         for kind, _, k, _ in members])  # (G, N, R, O)
    rows = train_rows[fold]
    take = lambda t: t.gather(1, rows.reshape(rows.shape + (1,) * (t.ndim - 2)).expand(rows.shape + t.shape[2:]))
    X_train, A_train, r_train = take(Xf), take(A_all), take(r_all)
    problem = torch.tensor([i // restarts for i in range(len(members))], device=q.device)  # differing in start only
    decay = q.new_tensor([wd for _, wd, _, _ in members])
    table, best = [], None
    for hidden in nets["hidden"]:
        log.info("hybrid selection: %d-unit networks, %d kinds x %d weight decays x %d folds x %d restarts in one "
                 "batch", hidden, len(nets["kinds"]), len(wds), folds, restarts)
        net0 = init_mlp(X.shape[-1], hidden, O, [_net_seed(seed, hidden, s) for *_, s in members], device=q.device)
        trained = train_linearised(X_train, A_train, r_train, q.new_ones(rows.shape), net0, decay, steps=steps,
                                   groups=problem, race=race if restarts > 1 else None)
        with torch.no_grad():
            res = r_all + (A_all @ trained.net(Xf)[..., None])[..., 0]
        e = (m.position_error(res) * Tm[fold]).sum(-1) / ntest[fold]  # (G,) held-out mean, mm
        survived = trained.survived.tolist()
        by = {(kind, wd, k): g for g, (kind, wd, k, _) in enumerate(members) if survived[g]}
        for kind in nets["kinds"]:
            for wd in wds:
                ek = torch.stack([e[by[(kind, wd, k)]] for k in range(folds)])
                g, se = _gain(ek, base)
                row = {"kind": kind, "hidden": hidden, "weight_decay": wd, "cv_mean_mm": float(ek.mean()),
                       "gain_mm": g, "se_mm": se}
                table.append(row)
                if best is None or row["cv_mean_mm"] < best["cv_mean_mm"]:
                    best = row
        if bar is not None:
            bar.update(len(nets["kinds"]))
    return table, best


@dataclass(frozen=True)
class HybridFit:
    """Outcome of :func:`fit_hybrid`: the model (physical terms + the learned term, if any), the
    identified parameters, the last LM fit (network fixed), the cost history (m^2, one entry per LM)
    and the selection."""

    model: CalibrationModel
    params: tuple
    fit: object
    reduction: object
    history: tuple
    selection: dict


def fit_hybrid(chain: Chain, setup, q: torch.Tensor, meas: torch.Tensor, selection: dict, *,
               prior_weight: float = 0.0, max_iter: int = 100, rounds: int = 4, steps: int = 400, seed: int = 0,
               rtol: float = 1e-4, start: dict | None = None, noise_tol: float | None = None) -> HybridFit:
    """Fit the selected model on all of ``q, meas``: LM; then (with a learned term) alternately the
    network on the linearised residual the LM leaves and the LM with the network as a fixed offset,
    until the cost falls by less than ``rtol`` (relative) or after ``rounds`` rounds. ``start`` as in
    :func:`select`. The alternation compares costs to ``rtol``, so its LM fits converge by MINPACK's tests;
    with ``noise_tol`` the chosen fit is then finished by the noise-level stop (no step where it has
    converged; a fit that ran to ``max_iter`` goes on until no step could matter)."""
    terms = physical_candidates(chain, (selection["physical"],), q)[selection["physical"]]
    m0 = CalibrationModel(chain, setup, terms)
    reduction = reduction_of(m0)
    params = reduction.kept
    fit = identify(m0, q, meas, params, scaling="jac", prior_weight=prior_weight, max_iter=max_iter, return_jac=True,
                   errors0=m0.vector(start or {}, q.dtype, q.device))
    history = [float(fit.cost[0])]
    spec = selection.get("learned")
    if not spec:
        return HybridFit(m0, params, _finish(m0, q, meas, params, fit, prior_weight, max_iter, noise_tol), reduction,
                         tuple(history), selection)
    kind, hidden, wd = spec["kind"], int(spec["hidden"]), float(spec["weight_decay"])
    trig = periodic_joints(chain, q)
    feats = gravity_features(chain, q, trig_joints=trig)
    mu, sd = feats.mean(0), feats.std(0, unbiased=False)
    sd = torch.where(sd > 1e-9, sd, torch.full_like(sd, float("inf")))
    X = ((feats - mu) / sd)[None]
    w = torch.ones(1, q.shape[0], dtype=q.dtype, device=q.device)
    cls = LearnedJointTerm if kind == "joint" else LearnedCartesianTerm
    restarts, race = int(selection.get("restarts", 1)), int(selection.get("race", RACE))
    best_model, best_fit, net = m0, fit, None
    for _ in range(rounds):
        r, A = linearize(m0, q, best_fit.errors[:1], meas, kind)
        A = A * OUT_SCALE[kind]
        if net is None:  # the first round: every restart, the one of lowest training loss kept
            seeds = [_net_seed(seed, hidden, s) for s in range(restarts)]
            start_net = init_mlp(X.shape[-1], hidden, A.shape[-1], seeds, device=q.device)
            G = restarts
        else:  # later rounds continue from the previous round's network
            start_net, G = net, 1
        trained = train_linearised(X.expand(G, *X.shape[1:]), A.expand(G, *A.shape[1:]), r.expand(G, *r.shape[1:]),
                                   w.expand(G, -1), start_net, q.new_full((G,), wd), steps=steps,
                                   groups=q.new_zeros(G, dtype=torch.long), race=race if G > 1 else None)
        net = trained.net.select(torch.nonzero(trained.survived)[0])
        Wm, bm = net.member(0)
        net_term = cls(chain, Wm, bm, mu, sd, OUT_SCALE[kind], lo=X[0].amin(0), hi=X[0].amax(0), trig_joints=trig,
                       support=X[0])
        m1 = m0.with_terms(net_term)
        fit1 = identify(m1, q, meas, params, scaling="jac", prior_weight=prior_weight, max_iter=max_iter,
                        return_jac=True, errors0=best_fit.errors[0])
        history.append(float(fit1.cost[0]))
        improved = float(fit1.cost[0]) < float(best_fit.cost[0]) * (1 - rtol)
        if float(fit1.cost[0]) < float(best_fit.cost[0]):
            best_model, best_fit = m1, fit1
        if not improved:
            break
    best_fit = _finish(best_model, q, meas, params, best_fit, prior_weight, max_iter, noise_tol)
    return HybridFit(best_model, params, best_fit, reduction, tuple(history), selection)


def _finish(model, q, meas, params, fit, prior_weight, max_iter, noise_tol):
    """``fit`` continued from its solution with the noise-level stop (None: ``fit`` as it is)."""
    if noise_tol is None:
        return fit
    return identify(model, q, meas, params, scaling="jac", prior_weight=prior_weight, max_iter=max_iter,
                    return_jac=True, errors0=fit.errors[0], noise_tol=noise_tol)


# ----------------------------------------------------------------------------------------------
# The campaigns' learned residual: one Cartesian MLP per Monte Carlo problem, fitted bi-level with the LM
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResidualMLP:
    """A learned Cartesian TCP correction, m: ``B`` independent tanh MLPs (one per problem, a
    :class:`~torchcal.nets.StackedMLP`) on the features ``(sin q, cos q)``; ``residual(q (B, N, n)) -> (B, N, 3)``.
    The output layer starts at zero, so the untrained term changes nothing; outputs are in units of
    ``out_scale`` (1 mm)."""

    net: StackedMLP
    out_scale: float = 1e-3

    @staticmethod
    def start(n_joints: int, batch: int, hidden: int = 32, depth: int = 2, out_scale: float = 1e-3, seed: int = 0,
              dtype=torch.float64, device=None) -> ResidualMLP:
        """``batch`` untrained networks, member ``b`` drawn from ``derive_seed(seed, b)``."""
        seeds = [derive_seed("residual mlp", seed, b) for b in range(batch)]
        return ResidualMLP(init_mlp(2 * n_joints, hidden, 3, seeds, depth=depth, dtype=dtype, device=device), out_scale)

    @staticmethod
    def features(q: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.sin(q), torch.cos(q)], -1)

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return self.out_scale * self.net(self.features(q)).to(q.dtype)

    def fit(self, q: torch.Tensor, target: torch.Tensor, active: torch.Tensor, *, steps: int, lr: float,
            weight_decay: float) -> ResidualMLP:
        """The networks of the problems ``active (B,)`` trained by :func:`torchcal.nets.train_linearised` on
        ``mean_n |target - residual(q)|^2 (mm^2) + weight_decay sum W^2`` (``q (B, N, n)``, ``target (B, N, 3)``
        m); the others unchanged."""
        idx = torch.nonzero(active)[:, 0]
        if idx.numel() == 0:
            return self
        A = torch.eye(3, dtype=q.dtype, device=q.device) * (1e3 * self.out_scale)  # mm per unit output
        trained = train_linearised(self.features(q[idx]), A, -1e3 * target[idx], q.new_ones(q[idx].shape[:2]),
                                   self.net.select(idx), q.new_full((idx.numel(),), weight_decay),
                                   steps=steps, lr=lr)
        weights = [w.clone() for w in self.net.weights]
        biases = [b.clone() for b in self.net.biases]
        for full, new in zip(weights + biases, trained.net.weights + trained.net.biases):
            full[idx] = new.to(full.dtype)
        return ResidualMLP(StackedMLP(tuple(weights), tuple(biases)), self.out_scale)


@dataclass(frozen=True)
class TermIdentification:
    """Outcome of :func:`identify_with_terms`: the last LM's :class:`~torchcal.identify.IdentificationResult`
    (``x`` and ``solver`` are its estimates and :class:`~torchcal.solve.SolverResult`), the fitted residual module
    (or None) and the identified names."""

    result: object
    residual: ResidualMLP | None
    params: tuple[str, ...]

    @property
    def x(self) -> torch.Tensor:
        """Every parameter of the model, SI, ``(B, n_params)`` (geometric errors and term parameters)."""
        return self.result.errors

    @property
    def solver(self):
        return self.result.solver

    def predict(self, model, q: torch.Tensor, context: dict | None = None) -> torch.Tensor:
        """Calibrated point at readings ``q (N, n)`` (or ``(B, N, n)``), m, ``(B, N, 3)``; ``context`` the
        per-sample scalars of terms that need them."""
        B = self.x.shape[0]
        qb = q.expand(B, *q.shape[-2:]) if q.ndim == 2 else q
        p = model.predict(qb, self.x, context)[:, :, 0]
        if self.residual is not None:
            with torch.no_grad():
                p = p + self.residual(qb)
        return p


def identify_with_terms(model, q: torch.Tensor, measured: torch.Tensor, params: Sequence[str], *,
                        use_terms: torch.Tensor | None = None, use_residual: torch.Tensor | None = None,
                        rounds: int = 3, mlp_steps: int = 300, mlp_lr: float = 1e-2, weight_decay: float = 1e-3,
                        hidden: int = 32, seed: int = 0, mask: torch.Tensor | None = None, context: dict | None = None,
                        **solver_options) -> TermIdentification:
    """Geometric + term parameters of a :class:`~torchcal.model.CalibrationModel` by the batched LM
    (:func:`torchcal.identify.identify`), optionally with a batched learned Cartesian residual, for
    ``B`` problems -- one MLP per problem, as the Monte Carlo campaigns need.

    Args:
        model: a point-measuring model with joint-space terms. q: readings ``(N, n)`` or ``(B, N, n)``.
        measured: ``(B, N, 3)`` m. params: the geometric columns (the terms' parameters are added).
        use_terms: ``(B,)`` bool, which problems identify the terms (others keep them 0).
        use_residual: ``(B,)`` bool, which problems also fit the learned residual: ``rounds`` times the
            LM on what the network does not explain, then Adam on what the LM leaves.
        weight_decay: penalty on the network's squared weights (loss in mm^2).
        mask: ``(B, len(params) + n_term_params)`` bool, which parameters each problem identifies, in place
            of ``use_terms`` (every geometric column, the terms' where ``use_terms``).
        context: the per-sample measured scalars of terms that need them, ``{name: (N,) or (B, N)}``.
    """
    B, N = measured.shape[:2]
    qb = q.expand(B, N, q.shape[-1]) if q.ndim == 2 else q
    names = tuple(params) + model.term_names
    Pg, Pt = len(params), len(model.term_names)
    use_t = torch.ones(B, dtype=torch.bool, device=measured.device) if use_terms is None else use_terms
    use_r = torch.zeros(B, dtype=torch.bool, device=measured.device) if use_residual is None else use_residual
    if mask is None:
        mask = torch.cat([torch.ones(B, Pg, dtype=torch.bool, device=measured.device),
                          use_t[:, None].expand(B, Pt)], -1)
    mlp = ResidualMLP.start(qb.shape[-1], B, hidden=hidden, seed=seed, dtype=measured.dtype,
                            device=measured.device) if bool(use_r.any()) else None
    offset = torch.zeros_like(measured)  # what the learned residual explains
    # without a residual the LM gets the readings as given: shared (N, n) readings are linearised once at the
    # start for all problems (a paper campaign); a residual's rounds pass them per problem
    q_lm = q if mlp is None else qb
    res = None
    for _ in range(rounds if mlp is not None else 1):
        res = identify(model, q_lm, measured - offset, names, mask=mask, scaling="jac",
                       errors0=None if res is None else res.errors, context=context, **solver_options)
        if mlp is None:
            break
        target = (measured - model.predict(qb, res.errors, context)[:, :, 0]).detach()
        mlp = mlp.fit(qb, target, use_r, steps=mlp_steps, lr=mlp_lr, weight_decay=weight_decay)
        with torch.no_grad():
            offset = torch.where(use_r[:, None, None], mlp(qb), torch.zeros_like(measured))
    return TermIdentification(result=res, residual=mlp, params=names)
