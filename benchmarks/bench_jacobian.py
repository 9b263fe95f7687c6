"""Identification Jacobian, 1000 robots x 32 poses x 27 parameters, position and pose rows: twists (one
batched product per segment), autograd (errors expanded per pose + 3 or 6 reverse passes),
torch.func jacfwd / jacrev with vmap, the hand-derived geometric Jacobian (elementary frames) and
central differences. torchcal's default ("auto") is the faster of the first two for each kind of rows.
Run: python benchmarks/bench_jacobian.py"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402


def main(B=1000, N=32):
    chain = tc.puma560()
    params = tc.puma560_params("position")
    g = torch.Generator().manual_seed(0)
    lim = chain.limits_tensor()
    q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(B, N, 6, generator=g, dtype=torch.float64)
    E = 1e-3 * torch.randn(B, 1, 30, generator=g, dtype=torch.float64)
    print(f"Identification Jacobian, {B} robots x {N} poses x {len(params)} params, float64 ({machine()})")
    for rows_of, f, methods in (("position", tc.position_jacobian, ("twist", "autograd", "analytic", "jacfwd", "jacrev",
                                                                       "central")),
                                ("pose", tc.pose_jacobian, ("twist", "autograd", "analytic"))):
        ref = f(chain, q, E, params, method="analytic")
        rows, times = [], {}
        for m in methods:
            t = median_time(lambda: f(chain, q, E, params, method=m), repeats=5, warmup=1)
            err = float((f(chain, q, E, params, method=m) - ref).abs().max())
            times[m] = t
            rows.append((m, f"{t * 1e3:.1f}", f"{err:.1e}"))
        rows = [r + (f"{times[r[0]] / times['autograd']:.2f}",) for r in rows]
        print(f"{rows_of} rows")
        print(table(rows, ["method", "median ms", "max |J - analytic|", "time / autograd"]))


if __name__ == "__main__":
    main()
