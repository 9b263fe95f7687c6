"""The identifiable-set reduction: one basis grown column by column against a QR of the kept set per column.

``torchcal.identifiability.identifiable_parameters`` takes the columns of the column-normalised
identification Jacobian in model order and keeps a column unless it lies within ``rtol`` of the span of
the columns kept before it. The rule it replaced (kept below as ``_qr_per_column``, the span test of
the code before issue 23) answered that question with a Householder QR of all kept columns for every
candidate column; torchcal grows one orthonormal basis (Gram-Schmidt applied twice) and so factorises
once. This script times the span tests of both on the same Jacobian in one process (interleaved,
medians), checks they keep the same columns, and times the whole reduction (Jacobian at 256 poses
included) for the real UR10's pose model (geometric and physical) and the TIAGo's marker body.

Run: python benchmarks/bench_reduction.py [--repeats 7]
"""

import argparse
import sys
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402
from torchcal.calibrate import build_model, registered_setup  # noqa: E402
from torchcal.identifiability import (DEFAULT_REDUCTION_RTOL, identifiable_parameters,  # noqa: E402
                                      random_joint_configurations, sample_jacobian)
from torchcal.readers import read_measurements  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "real"


def _qr_per_column(Jn: torch.Tensor, rt: float) -> list[int]:
    """The span test before issue 23: a Householder QR of the kept columns for every candidate."""
    kept = []
    for i in range(Jn.shape[1]):
        col = Jn[:, i:i + 1]
        if kept:
            Q = torch.linalg.qr(Jn[:, kept])[0]
            resid = col - Q @ (Q.T @ col)
            dist = float((resid - Q @ (Q.T @ resid)).norm())
        else:
            dist = 1.0
        if dist > rt:
            kept.append(i)
    return kept


def _grown_basis(Jn: torch.Tensor, rt: float) -> list[int]:
    """torchcal's span test (the loop of identifiable_parameters, without the bookkeeping)."""
    M, P = Jn.shape
    Q = torch.zeros(M, P, dtype=Jn.dtype)
    kept = []
    for i in range(P):
        col = Jn[:, i]
        k = len(kept)
        Qk = Q[:, :k]
        resid = col - Qk @ (Qk.T @ col)
        resid = resid - Qk @ (Qk.T @ resid)
        if (float(resid.norm()) if k else 1.0) > rt:
            Q[:, k] = resid / resid.norm()
            kept.append(i)
    return kept


def _models():
    ur10 = tc.load_robot(f"dh:{DATA / 'ipa_ur10' / 'ur10_cb3_dh.json'}", with_tool=False)
    c = read_measurements(f"ipa:{DATA / 'ipa_ur10' / 'Series_C' / 'measurements_random_poses.csv'}")
    tiago = tc.load_robot(f"urdf:{DATA / 'tiago_mocap' / 'tiago_48_hey5.urdf'}", tip="wrist_ft_tool_link",
                          with_tool=False)
    t = read_measurements(f"mocap:{DATA / 'tiago_mocap' / 'qualisys_2021-11-30_static_postures.csv'}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        su, _ = registered_setup(ur10, c)
        st, _ = registered_setup(tiago, t)
    return {"UR10 pose, geometric": build_model(ur10, su, "geometric"),
            "UR10 pose, physical": build_model(ur10, su, "physical"),
            "TIAGo 4 markers, geometric": build_model(tiago, st, "geometric")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # small sequential factorisations: one thread, no stalls on a busy machine
    print(f"machine: {machine()}")
    rows = []
    for name, m in _models().items():
        q = random_joint_configurations(m, 256, torch.Generator().manual_seed(0))
        J = sample_jacobian(m, q, m.names, x=m.zeros()).reshape(-1, m.n_params)
        Jn = J / J.norm(dim=0).clamp_min(torch.finfo(J.dtype).tiny)
        rt = DEFAULT_REDUCTION_RTOL
        same = _qr_per_column(Jn, rt) == _grown_basis(Jn, rt)
        t_old = median_time(lambda: _qr_per_column(Jn, rt), args.repeats)
        t_new = median_time(lambda: _grown_basis(Jn, rt), args.repeats)
        t_jac = median_time(lambda: sample_jacobian(m, q, m.names, x=m.zeros()), args.repeats)
        t_all = median_time(lambda: identifiable_parameters(m), args.repeats)
        rows.append((name, m.n_params, len(identifiable_parameters(m).kept), f"{t_old * 1e3:.1f}", f"{t_new * 1e3:.1f}",
                     f"{t_old / t_new:.1f}x", "yes" if same else "NO", f"{t_jac * 1e3:.1f}", f"{t_all * 1e3:.1f}",
                     f"{(t_all - t_new + t_old) / t_all:.1f}x"))
    print(table(rows, ("model", "params", "kept", "span tests, QR per column ms", "grown basis ms", "ratio",
                       "same kept", "Jacobian ms", "whole reduction ms", "whole vs before")))
    print("target (issue 23 item 2): >= 5x on the UR10 reduction")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
