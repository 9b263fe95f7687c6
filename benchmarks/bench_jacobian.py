"""Identification Jacobian, 1000 robots x 32 poses x 27 parameters: fused twists (torchcal's default:
one batched product per segment), autograd (the reference: errors expanded per pose + 3 reverse
passes), torch.func jacfwd / jacrev with vmap, the hand-derived geometric Jacobian (elementary
frames) and central differences. Run: python benchmarks/bench_jacobian.py"""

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
    ref = tc.position_jacobian(chain, q, E, params, method="analytic")
    rows = []
    times = {}
    for m in ("fused", "autograd", "analytic", "jacfwd", "jacrev", "central"):
        t = median_time(lambda: tc.position_jacobian(chain, q, E, params, method=m), repeats=5, warmup=1)
        err = float((tc.position_jacobian(chain, q, E, params, method=m) - ref).abs().max())
        times[m] = t
        rows.append((m, f"{t * 1e3:.1f}", f"{err:.1e}"))
    rows = [r + (f"{times[r[0]] / times['fused']:.2f}",) for r in rows]
    print(f"Identification Jacobian, {B} robots x {N} poses x {len(params)} params, float64 ({machine()})")
    print(table(rows, ["method", "median ms", "max |J - analytic|", "time / fused"]))


if __name__ == "__main__":
    main()
