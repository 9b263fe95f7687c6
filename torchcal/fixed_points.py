"""Samples at fixed unknown points and known distances between them: calibration without an instrument.

A ball on the flange seated in a socket, a touch probe on a reference sphere: nothing is measured but
the joint readings, and what is known is only that the tool points of some samples coincide (sample
``n`` sat at fixed point ``k(n)``) and that some pairs of fixed points lie a known distance apart (two
sockets 50 mm apart). The fixed points are a nuisance parameter block, eliminated in closed form: for
given robot parameters the least-squares position of point ``k`` is the mean ``m_k`` of its samples'
predicted tool points (variable projection), so the residual rows of a problem are

* ``p_n - m_k(n)`` (3 a sample, m): the predicted tool point about the mean of its fixed point;
* ``w_ij (|m_i - m_j| - d_ij)`` (1 a known distance, m), ``w_ij`` the distance's weight.

Both are exact functions of the predicted points ``p``, so their Jacobian is the same linear map of the
points' Jacobian (``J_n - mean_k J``) plus the distance rows' ``w u^T (J_mi - J_mj)``, ``u`` the unit
vector from ``m_j`` to ``m_i``.

The default distance weight, ``sqrt(N_i + N_j)`` for ``N_i`` samples at point ``i``, makes a distance
count as much as the mean squared spread of the samples of its two points -- the MUKCa objective
``sum_placements [pooled variance + (|m0 - m1| - d)^2]`` (Franzese et al. 2025) up to one factor per
placement.

**Gauge.** The data say nothing about where the points are: every residual is unchanged by a rigid
motion of all predicted points, so the robot's base frame (and, for a first joint turning about a base
axis, its offset) is not observable. Translations cancel in ``p - m`` exactly; a rotation ``w`` moves
the rows by ``w x (p_n - m_k)``, which vanishes only on consistent data. :meth:`FixedPoints.gauge_free`
removes those three directions from the rows' Jacobian so that the identifiability analysis sees the
columns of the base frame as exactly zero and names them (:func:`torchcal.identifiability.data_reduction`).
Without a known distance the scale of the length errors is not observable either (shrinking the robot
shrinks every spread).

Batches: a :class:`FixedPoints` holds ``B`` problems (units of a fleet, cross-validation folds) padded to
one sample count ``N``, point count ``K`` and distance count ``D``: ``point_id = -1`` marks a padding
sample, ``pair_weight = 0`` a padding distance; padding contributes zero rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from .measurements import Measurements

__all__ = ["FixedPoints", "consistency", "distance_errors"]


@dataclass(frozen=True)
class FixedPoints:
    """Which fixed point each sample sat at, and the known distances, for ``B`` problems.

    Attributes:
        point_id: ``(B, N)`` long, the fixed point of each sample in ``0..K-1``; ``-1`` for padding.
        pairs: ``(B, D, 2)`` long, the two points of each known distance.
        distance: ``(B, D)`` the known distances, m.
        pair_weight: ``(B, D)`` the weight of each distance row (0 for padding).
        pair_valid: ``(B, D)`` bool, False for padding.
        n_points: ``K``.
        sample_weight: ``(B, N)`` weights of the samples' rows (a robust loss's), or None: 1 for every
            sample (0 for padding). A point's position is then its samples' weighted mean and a sample's rows
            are ``sqrt(w_n) (p_n - m_k(n))``.
    """

    point_id: torch.Tensor
    pairs: torch.Tensor
    distance: torch.Tensor
    pair_weight: torch.Tensor
    pair_valid: torch.Tensor
    n_points: int
    sample_weight: torch.Tensor | None = None

    @classmethod
    def of(cls, data: Measurements | Sequence[Measurements], *, distance_weight: float | None = None,
           dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> FixedPoints:
        """The fixed points of one ``fixed_point`` data set (``B = 1``) or of several, padded into one batch.

        Args:
            data: :class:`~torchcal.measurements.Measurements` of kind ``"fixed_point"``, or a list of them.
            distance_weight: weight of every distance row (a distance residual of 1 m counts as much as
                ``distance_weight`` m of a sample's coordinate); default ``sqrt(N_i + N_j)`` (module
                docstring).
        """
        sets = [data] if isinstance(data, Measurements) else list(data)
        if not sets:
            raise ValueError("FixedPoints.of: no data")
        for d in sets:
            if d.kind != "fixed_point":
                raise ValueError(f"{d.source or 'data'}: {d.kind} data have no fixed points (kind 'fixed_point' "
                                 "needed: samples at fixed unknown points)")
        if distance_weight is not None and not float(distance_weight) >= 0:
            raise ValueError(f"distance_weight must be >= 0, got {distance_weight}")
        B = len(sets)
        N = max(len(d) for d in sets)
        K = max(max(d.n_points for d in sets), 1)
        D = max(max(len(d.distances) for d in sets), 1)
        pid = torch.full((B, N), -1, dtype=torch.long, device=device)
        pairs = torch.zeros(B, D, 2, dtype=torch.long, device=device)
        dist = torch.ones(B, D, dtype=dtype, device=device)
        w = torch.zeros(B, D, dtype=dtype, device=device)
        ok = torch.zeros(B, D, dtype=torch.bool, device=device)
        for b, d in enumerate(sets):
            pid[b, :len(d)] = d.point_id.to(device)
            counts = torch.bincount(d.point_id.cpu(), minlength=K)
            for i, (a, c, v) in enumerate(d.distances):
                if not (counts[a] and counts[c]):
                    empty = d.point_labels[a] if not counts[a] else d.point_labels[c]
                    raise ValueError(f"{d.source or 'data'}: the distance between {d.point_labels[a]!r} and "
                                     f"{d.point_labels[c]!r} names point {empty!r}, which no sample sat at")
                pairs[b, i, 0], pairs[b, i, 1] = a, c
                dist[b, i] = float(v)
                ok[b, i] = True
                w[b, i] = (float(counts[a] + counts[c]) ** 0.5 if distance_weight is None else float(distance_weight))
        return cls(pid, pairs, dist, w, ok, K)

    @property
    def batch(self) -> int:
        return self.point_id.shape[0]

    @property
    def n_samples(self) -> int:
        return self.point_id.shape[1]

    @property
    def n_distances(self) -> int:
        return self.pairs.shape[1]

    @property
    def valid(self) -> torch.Tensor:
        """``(B, N)`` bool: the samples that are not padding."""
        return self.point_id >= 0

    def select(self, sel) -> FixedPoints:
        """The problems ``sel`` (a slice or an index tensor) of the batch."""
        return FixedPoints(self.point_id[sel], self.pairs[sel], self.distance[sel], self.pair_weight[sel],
                           self.pair_valid[sel], self.n_points,
                           None if self.sample_weight is None else self.sample_weight[sel])

    def expand(self, B: int) -> FixedPoints:
        """One problem's fixed points repeated for ``B`` problems (``B = 1`` batches only)."""
        if self.batch == B:
            return self
        if self.batch != 1:
            raise ValueError(f"FixedPoints of {self.batch} problems cannot serve {B}")
        return FixedPoints(self.point_id.expand(B, -1), self.pairs.expand(B, -1, -1), self.distance.expand(B, -1),
                           self.pair_weight.expand(B, -1), self.pair_valid.expand(B, -1), self.n_points,
                           None if self.sample_weight is None else self.sample_weight.expand(B, -1))

    def with_weights(self, weights: torch.Tensor) -> FixedPoints:
        """The same fixed points with sample weights ``(B, N)`` or ``(N,)`` >= 0 (padding keeps 0)."""
        w = torch.as_tensor(weights, device=self.point_id.device).expand(self.batch, self.n_samples)
        if not bool((w >= 0).all() & torch.isfinite(w).all()):
            raise ValueError("sample weights must be finite and >= 0")
        return replace(self, sample_weight=w * self.valid.to(w.dtype))

    def _weights(self, dtype) -> torch.Tensor:
        return self.valid.to(dtype) if self.sample_weight is None else self.sample_weight.to(dtype)

    # ---- the linear maps --------------------------------------------------------------------------
    def counts(self, dtype=torch.float64) -> torch.Tensor:
        """Samples at each fixed point, ``(B, K)``."""
        ones = self.valid.to(dtype)
        return ones.new_zeros(self.batch, self.n_points).scatter_add_(1, self.point_id.clamp_min(0), ones)

    def _group_mean(self, v: torch.Tensor, weighted: bool = True) -> torch.Tensor:
        """(Weighted) mean over each fixed point's samples of ``v (B, N, F)``, ``(B, K, F)`` (0 for a point without
        samples)."""
        F = v.shape[-1]
        idx = self.point_id.clamp_min(0)[..., None].expand(-1, -1, F)
        w = self._weights(v.dtype) if weighted else self.valid.to(v.dtype)
        total = v.new_zeros(self.batch, self.n_points, F).scatter_add_(1, idx, v * w[..., None])
        wsum = w.new_zeros(self.batch, self.n_points).scatter_add_(1, self.point_id.clamp_min(0), w)
        return total / wsum.clamp_min(torch.finfo(v.dtype).tiny)[..., None]

    def _at_samples(self, m: torch.Tensor) -> torch.Tensor:
        """``m (B, K, F)`` at each sample's fixed point, ``(B, N, F)`` (0 for padding)."""
        idx = self.point_id.clamp_min(0)[..., None].expand(-1, -1, m.shape[-1])
        return torch.gather(m, 1, idx) * self.valid.to(m.dtype)[..., None]

    def means(self, p: torch.Tensor) -> torch.Tensor:
        """Mean predicted tool point of each fixed point, ``(B, K, 3)`` m, from ``p (B, N, 3)``."""
        return self._group_mean(p)

    def centred(self, p: torch.Tensor, m: torch.Tensor | None = None) -> torch.Tensor:
        """``p_n - m_k(n)`` ``(B, N, 3)`` m (0 for padding); ``m`` the points' means when already known."""
        m = self._group_mean(p) if m is None else m
        return (p - self._at_samples(m)) * self.valid.to(p.dtype)[..., None]

    def rows(self, p: torch.Tensor) -> torch.Tensor:
        """The residual rows ``(B, 3 N + D)`` m of predicted tool points ``p (B, N, 3)`` m (module docstring):
        the samples' ``sqrt(w_n) (p_n - m_k(n))`` (zero for padding), then the weighted distance errors."""
        return self._rows(p, self._group_mean(p))

    def _rows(self, p: torch.Tensor, m: torch.Tensor, root: torch.Tensor | None = None,
              dist: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`rows` at the points' means ``m``; ``root`` (the samples' root weights ``(B, N, 1)``) and ``dist``
        (the pairs' distances ``|m_i - m_j|`` ``(B, D)``) when the caller has them already."""
        root = self._weights(p.dtype).sqrt()[..., None] if root is None else root
        dist = self._pair_delta(m).norm(dim=-1) if dist is None else dist
        distance_rows = self.pair_weight.to(m.dtype) * (dist - self.distance.to(m.dtype))
        return torch.cat([(self.centred(p, m) * root).flatten(1), distance_rows], -1)

    def _pair_delta(self, m: torch.Tensor) -> torch.Tensor:
        idx = self.pairs.reshape(self.batch, -1)[..., None].expand(-1, -1, m.shape[-1])
        g = torch.gather(m, 1, idx).reshape(self.batch, -1, 2, m.shape[-1])
        return g[:, :, 0] - g[:, :, 1]

    def rows_and_jacobian(self, p: torch.Tensor, J: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows ``(B, 3 N + D)`` and their Jacobian ``(B, 3 N + D, P)`` from the predicted points ``p (B, N, 3)``
        and their Jacobian ``J (B, N, 3, P)`` (both in the caller's units: rows scale with ``p``)."""
        B, N, _, P = J.shape
        m = self._group_mean(p)
        Jf = J.reshape(B, N, 3 * P)
        Jm = self._group_mean(Jf)  # (B, K, 3 P)
        root = self._weights(p.dtype).sqrt()[..., None]
        Jc = (Jf - self._at_samples(Jm)) * root
        delta = self._pair_delta(m)
        dist = delta.norm(dim=-1)
        u = delta / dist[..., None].clamp_min(torch.finfo(p.dtype).tiny)
        Jdelta = self._pair_delta(Jm).reshape(B, -1, 3, P)
        Jd = self.pair_weight.to(p.dtype)[..., None] * (u[..., None] * Jdelta).sum(-2)
        return self._rows(p, m, root, dist), torch.cat([Jc.reshape(B, 3 * N, P), Jd], 1)

    def gauge_free(self, p: torch.Tensor, J: torch.Tensor) -> torch.Tensor:
        """The rows' Jacobian ``(B, 3 N + D, P)`` (of :meth:`rows_and_jacobian`) with the rotations of all
        points removed from its sample rows (module docstring: the directions ``w x (p_n - m_k)``, which
        vanish on consistent data); the distance rows do not see a rigid motion at all."""
        B, N = p.shape[:2]
        c = self.centred(p)
        e = torch.eye(3, dtype=p.dtype, device=p.device)
        G = torch.linalg.cross(e[None, None].expand(B, N, 3, 3), c[:, :, None, :].expand(B, N, 3, 3))  # (B,N,axis,3)
        G = G.permute(0, 1, 3, 2).reshape(B, 3 * N, 3)
        Q, R = torch.linalg.qr(G)
        keep = (R.diagonal(dim1=-2, dim2=-1).abs() > 1e-12 * R.diagonal(dim1=-2, dim2=-1).abs().amax(-1, keepdim=True))
        Q = Q * keep[:, None, :].to(Q.dtype)
        Js = J[:, :3 * N]
        Js = Js - Q @ (Q.transpose(-1, -2) @ Js)
        return torch.cat([Js, J[:, 3 * N:]], 1)


def consistency(p: torch.Tensor, fixed: FixedPoints) -> tuple[torch.Tensor, torch.Tensor]:
    """How well predicted tool points ``p (B, N, 3)`` m agree at each fixed point: per point the RMS
    distance of its samples to their mean ``(B, K)`` m (NaN for a point without samples), and the pooled
    RMS over all samples ``(B,)`` m (the MUKCa ``sigma``: ``sqrt(sum_k N_k var_k / sum_k N_k)``)."""
    d2 = fixed.centred(p).pow(2).sum(-1, keepdim=True)  # (B, N, 1)
    counts = fixed.counts(p.dtype)
    per_point = fixed._group_mean(d2, weighted=False)[..., 0].sqrt()
    per_point = torch.where(counts > 0, per_point, torch.full_like(per_point, float("nan")))
    pooled = (d2[..., 0].sum(-1) / fixed.valid.sum(-1).clamp_min(1).to(p.dtype)).sqrt()
    return per_point, pooled


def distance_errors(p: torch.Tensor, fixed: FixedPoints) -> torch.Tensor:
    """``|m_i - m_j| - d_ij`` of every known distance, m, ``(B, D)`` (signed; NaN for padding), from predicted
    tool points ``p (B, N, 3)`` m."""
    m = fixed.means(p)
    err = fixed._pair_delta(m).norm(dim=-1) - fixed.distance.to(p.dtype)
    return torch.where(fixed.pair_valid, err, torch.full_like(err, float("nan")))
