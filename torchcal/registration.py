"""Closed-form initial registration of an instrument frame to a robot base (no kinematics needed).

The instrument (laser tracker, motion capture) sees the tool in its own frame; the robot's nominal model
gives the flange (tip) frames in its base. Before any identification the unknown base-in-instrument
transform ``T_ib`` and the tool (probe frame or marker points on the flange) must be found; they can be
far from identity (a tracker 3.5 m away, turned by any angle), which a small-angle start cannot reach.
This module finds them in closed form (Kabsch / SVD) with a few alternations:

* :func:`kabsch`: least-squares rigid transform between two point sets, batched, optionally weighted;
* :func:`average_rotation`: chordal L2 mean of rotations;
* :func:`register_pose`: ``T_ib`` and the flange-to-probe frame from measured 6D poses;
* :func:`register_points`: ``T_ib`` and ``K`` marker positions on the flange from measured points.

Everything is float64, m and rad; frames are homogeneous ``(4, 4)``.
"""

from __future__ import annotations

import torch

from .errors import ShapeError, check_finite, check_floating

__all__ = ["kabsch", "average_rotation", "register_pose", "register_points"]

_DT = torch.float64


def _as64(name: str, x) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    check_floating(name, x)
    x = x.to(_DT)
    check_finite(name, x)
    return x


def _check_frames(name: str, T: torch.Tensor, N: int | None = None) -> None:
    if T.ndim != 3 or T.shape[1:] != (4, 4) or (N is not None and T.shape[0] != N):
        n = "N" if N is None else N
        raise ShapeError(f"{name} must have shape ({n}, 4, 4) (homogeneous frames), got {tuple(T.shape)}")


def _proper(U: torch.Tensor, Vh: torch.Tensor) -> torch.Tensor:
    """``U diag(1, 1, d) Vh`` with ``d = det(U Vh)``: the closest proper rotation of an SVD."""
    d = torch.linalg.det(U @ Vh)
    D = torch.ones(*d.shape, 3, dtype=U.dtype, device=U.device)
    D[..., 2] = torch.where(d < 0, -1.0, 1.0)
    return (U * D[..., None, :]) @ Vh


def kabsch(A: torch.Tensor, B: torch.Tensor, weights: torch.Tensor | None = None
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid transform ``R A_i + t ~ B_i`` (Kabsch / Umeyama without scale).

    Args:
        A: source points, ``(..., N, 3)``, N >= 3 not all on one line.
        B: target points, same shape as ``A``.
        weights: optional non-negative weights ``(..., N)`` (or ``(N,)``, shared by the batch).

    Returns:
        ``R (..., 3, 3)`` a proper rotation (det +1) and ``t (..., 3)``, float64, minimising
        ``sum_i w_i |R A_i + t - B_i|^2``.
    """
    A, B = _as64("A", A), _as64("B", B)
    if A.ndim < 2 or A.shape[-1] != 3:
        raise ShapeError(f"A must have shape (..., N, 3), got {tuple(A.shape)}")
    if B.shape != A.shape:
        raise ShapeError(f"B must have the shape of A {tuple(A.shape)}, got {tuple(B.shape)}")
    if A.shape[-2] < 3:
        raise ShapeError(f"A and B need at least 3 points (shape (..., N>=3, 3)), got {tuple(A.shape)}")
    if weights is None:
        w = torch.ones(A.shape[:-1], dtype=_DT, device=A.device)
    else:
        w = _as64("weights", weights)
        if w.ndim == 0 or w.shape[-1] != A.shape[-2]:
            raise ShapeError(f"weights must have shape {tuple(A.shape[:-1])} (one per point), got {tuple(w.shape)}")
        try:
            w = torch.broadcast_to(w, A.shape[:-1])
        except RuntimeError as e:
            raise ShapeError(f"weights of shape {tuple(w.shape)} do not match the points' batch "
                             f"{tuple(A.shape[:-1])}") from e
        if bool((w < 0).any()):
            raise ValueError("weights must be non-negative")
        if bool((w.sum(-1) <= 0).any()):
            raise ValueError("weights must not all be zero")
    w = w / w.sum(-1, keepdim=True)
    ca = (w[..., None] * A).sum(-2)
    cb = (w[..., None] * B).sum(-2)
    H = (w[..., None] * (A - ca[..., None, :])).transpose(-1, -2) @ (B - cb[..., None, :])  # sum w a b^T
    U, _, Vh = torch.linalg.svd(H.transpose(-1, -2))  # B^T A = U S Vh; R = U D Vh
    R = _proper(U, Vh)
    t = cb - (R @ ca[..., None])[..., 0]
    return R, t


def average_rotation(Rs: torch.Tensor) -> torch.Tensor:
    """Chordal L2 mean of rotations ``(..., N, 3, 3)``: the rotation ``(..., 3, 3)`` closest to their mean."""
    Rs = _as64("Rs", Rs)
    if Rs.ndim < 3 or Rs.shape[-2:] != (3, 3) or Rs.shape[-3] < 1:
        raise ShapeError(f"Rs must have shape (..., N, 3, 3) with N >= 1, got {tuple(Rs.shape)}")
    U, _, Vh = torch.linalg.svd(Rs.mean(-3))
    return _proper(U, Vh)


def _frame(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=_DT, device=R.device)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _inv(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid frames ``(..., 4, 4)``."""
    R = T[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _rms(e: torch.Tensor) -> float:
    return float(e.pow(2).sum(-1).mean().sqrt())


def register_pose(flange: torch.Tensor, measured: torch.Tensor, tool0: torch.Tensor | None = None,
                  max_rounds: int = 50) -> tuple[torch.Tensor, torch.Tensor]:
    """Base-in-instrument frame and flange-to-probe frame from measured 6D probe poses.

    Model: ``measured_i ~ T_ib @ flange_i @ tool``. From ``tool0`` (identity if None): Kabsch of the probe
    origins in the base against the measured origins gives ``T_ib``; then ``tool`` is the average over
    the samples of ``inv(flange_i) inv(T_ib) measured_i`` (rotation by :func:`average_rotation`,
    translation by the mean, which is the least-squares probe origin for this ``T_ib``). Repeated until
    the position fit stops improving (at most ``max_rounds``).

    Args:
        flange: nominal flange frames in the robot base, ``(N, 4, 4)`` m, N >= 3.
        measured: measured probe frames in the instrument frame, ``(N, 4, 4)`` m.
        tool0: start for the flange-to-probe frame, ``(4, 4)`` m, or None.

    Returns:
        ``(T_ib (4, 4), tool (4, 4))``, float64, m.
    """
    flange, measured = _as64("flange", flange), _as64("measured", measured)
    _check_frames("flange", flange)
    _check_frames("measured", measured, flange.shape[0])
    if flange.shape[0] < 3:
        raise ShapeError(f"flange and measured need at least 3 samples, got {flange.shape[0]}")
    if tool0 is None:
        tool = torch.eye(4, dtype=_DT, device=flange.device)
    else:
        tool = _as64("tool0", tool0)
        if tool.shape != (4, 4):
            raise ShapeError(f"tool0 must have shape (4, 4) (a homogeneous frame), got {tuple(tool.shape)}")
    p_meas = measured[:, :3, 3]

    def step(tool):
        R, _ = kabsch((flange @ tool)[:, :3, 3], p_meas)
        t, _ = _joint_translation(flange, R, p_meas[:, None, :])
        T_ib = _frame(R, t)
        X = _inv(flange) @ _inv(T_ib) @ measured
        tool = _frame(average_rotation(X[:, :3, :3]), X[:, :3, 3].mean(0))
        return _rms((T_ib @ flange @ tool)[:, :3, 3] - p_meas), T_ib, tool

    return _alternate(step, tool, max_rounds)


def _alternate(step, start, max_rounds: int):
    """Alternate ``step(tool) -> (rms, T_ib, tool)`` from ``start`` until the rms stops falling (relative
    1e-9) or ``max_rounds`` (at least 1); returns ``(T_ib, tool)`` of the lowest rms."""
    best, tool = None, start
    for _ in range(max(1, max_rounds)):
        rms, T_ib, tool = step(tool)
        if best is not None and rms >= best[0] * (1 - 1e-9):
            if rms < best[0]:
                best = (rms, T_ib, tool)
            break
        best = (rms, T_ib, tool)
    return best[1], best[2]


def _joint_translation(flange: torch.Tensor, R_ib: torch.Tensor, measured: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares ``t_ib (3,)`` and points ``(K, 3)`` in the flange frame for a given rotation ``R_ib``.

    Solves ``R_ib (R_F_i m_k + p_F_i) + t_ib = measured_ik`` (linear in ``t_ib`` and the ``m_k``) in one
    least-squares problem; solving the two in turn instead converges very slowly when the flange
    orientations vary little (a point's offset along the tool axis then trades against ``t_ib``).
    """
    N, K = measured.shape[:2]
    RF = flange[:, :3, :3]
    rhs = (R_ib.T @ measured[..., None])[..., 0] - flange[:, None, :3, 3]            # (N, K, 3)
    A = torch.zeros(N, K, 3, 3 + 3 * K, dtype=_DT, device=flange.device)
    A[..., :3] = torch.eye(3, dtype=_DT, device=flange.device)
    for k in range(K):
        A[:, k, :, 3 + 3 * k: 6 + 3 * k] = RF
    sol = torch.linalg.lstsq(A.reshape(-1, 3 + 3 * K), rhs.reshape(-1, 1), driver="gelsd").solution[:, 0]
    return R_ib @ sol[:3], sol[3:].reshape(K, 3)


def _predict(T_ib: torch.Tensor, flange: torch.Tensor, markers: torch.Tensor) -> torch.Tensor:
    """Marker positions ``(N, K, 3)`` in the instrument frame."""
    T = T_ib @ flange
    return (T[:, None, :3, :3] @ markers[None, :, :, None])[..., 0] + T[:, None, :3, 3]


def register_points(flange: torch.Tensor, measured: torch.Tensor, tool0: torch.Tensor | None = None,
                    max_rounds: int = 50) -> tuple[torch.Tensor, torch.Tensor]:
    """Base-in-instrument frame and marker positions on the flange from measured points.

    Model: ``measured_ik ~ T_ib @ flange_i @ [markers_k; 1]``. Alternates the Kabsch fit of the predicted
    marker positions (all samples and markers together) against the measured ones, and the per-marker
    least-squares position in the flange frame for that ``T_ib``; starts from ``tool0`` or from all
    markers at the flange origin, and stops when the RMS stops improving (at most ``max_rounds``).

    Args:
        flange: nominal flange (tip) frames in the robot base, ``(N, 4, 4)`` m.
        measured: measured points in the instrument frame, ``(N, K, 3)`` m; N * K >= 3.
        tool0: start for the marker positions in the flange frame, ``(K, 3)`` m, or None.

    Returns:
        ``(T_ib (4, 4), markers (K, 3))``, float64, m.
    """
    flange, measured = _as64("flange", flange), _as64("measured", measured)
    _check_frames("flange", flange)
    N = flange.shape[0]
    if measured.ndim != 3 or measured.shape[0] != N or measured.shape[2] != 3:
        raise ShapeError(f"measured must have shape ({N}, K, 3), got {tuple(measured.shape)}")
    K = measured.shape[1]
    if N * K < 3 or N < 2:
        raise ShapeError(f"measured needs at least 3 points and 2 samples, got shape {tuple(measured.shape)}")
    if tool0 is None:
        markers = torch.zeros(K, 3, dtype=_DT, device=flange.device)
    else:
        markers = _as64("tool0", tool0)
        if markers.shape != (K, 3):
            raise ShapeError(f"tool0 must have shape ({K}, 3) (one point per measured marker), got "
                             f"{tuple(markers.shape)}")
    y = measured.reshape(-1, 3)

    def step(markers):
        R, _ = kabsch(_predict(torch.eye(4, dtype=_DT, device=flange.device), flange, markers).reshape(-1, 3), y)
        t, markers = _joint_translation(flange, R, measured)
        T_ib = _frame(R, t)
        return _rms(_predict(T_ib, flange, markers) - measured), T_ib, markers

    return _alternate(step, markers, max_rounds)
