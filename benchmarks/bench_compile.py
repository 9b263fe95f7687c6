"""Would torch.compile pay for large campaigns? The part of identify it would fuse, eager against compiled.

The kernel of every LM iteration of a campaign on the paper's model: the TCP of every pose and its
Jacobian w.r.t. the 27 identified parameters (``torchcal._kernels.tcp_and_jacobian_unchecked``, the twist
Jacobian) and the normal-equation matrix ``J^T J``, for ``--batch`` problems of ``--points`` poses each.
Timed eager, then compiled by ``torch.compile(dynamic=False)`` (inductor; its on-disk cache in
``TORCHINDUCTOR_CACHE_DIR``, so a second process compiles from the cache); the compile time of this
process is printed on its own, and the largest difference of the two results.

Issue 23 item 4 asks for >= 3x the eager throughput on 100,000 calibrations including the compile of
the first process. Run twice (a cold and a warm cache):
    python benchmarks/bench_compile.py [--batch 20000] [--points 32] [--repeats 3]
"""

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time  # noqa: E402

import torchcal._kernels as kernels  # noqa: E402
from torchcal.robots import puma560, puma560_params  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=20000)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    chain = puma560()
    cols = [chain.error_names.index(n) for n in puma560_params("position")]
    B, N = args.batch, args.points
    g = torch.Generator().manual_seed(0)
    q = torch.rand(B, N, 6, generator=g, dtype=torch.float64) * 2 - 1
    e = torch.randn(B, 1, len(chain.error_names), generator=g, dtype=torch.float64) * 1e-3

    def kernel(q, e):
        y, J = kernels.tcp_and_jacobian_unchecked(chain, q, e, cols, "auto", False, out_scale=1e3)
        J = J.reshape(B, N * 3, len(cols))
        return y, J.transpose(1, 2) @ J

    eager = median_time(lambda: kernel(q, e), repeats=args.repeats, warmup=1)
    t0 = time.perf_counter()
    compiled_kernel = torch.compile(kernel, dynamic=False)
    y2, A2 = compiled_kernel(q, e)
    compile_s = time.perf_counter() - t0
    compiled = median_time(lambda: compiled_kernel(q, e), repeats=args.repeats, warmup=1)
    y1, A1 = kernel(q, e)
    rel = float((A1 - A2).abs().max() / A1.abs().max())
    rel_y = float((y1 - y2).abs().max() / y1.abs().max())
    print(f"TCP + Jacobian (27 columns) + J^T J, {B} problems x {N} poses ({machine()})")
    print(f"eager      {eager:.3f} s")
    print(f"compiled   {compiled:.3f} s   ratio {eager / compiled:.2f}x   (target of issue 23: >= 3x, compile included)")
    print(f"compile    {compile_s:.1f} s in this process (a warm inductor cache makes a second process faster)")
    print(f"largest difference, relative: J^T J {rel:.1e}, TCP {rel_y:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
