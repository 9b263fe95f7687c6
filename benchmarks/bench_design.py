"""Optimal pose selection: ``torchcal.design`` against a naive greedy loop in numpy.

30 of 1,000 candidate poses (uniform inside the PUMA's joint limits) for the 30-parameter pose
model (probe frame measured) and the 27-parameter point model (TCP position measured), for every
criterion of ``torchcal.design.CRITERIA``. The competitor is what a researcher would write: the
same scaled Jacobian blocks, greedy forward selection with one numpy criterion evaluation per
free candidate and step (``np.linalg.slogdet`` for D and O1, ``eigvalsh`` for O4 and the
condition number, a Cholesky solve for the test-pose criterion), the same ridge, the same D-optimal
start for the non-D criteria, the first maximum on ties. torchcal's ``select_from_blocks`` is timed
greedy only (``exchange=False``: the same algorithm; the selections must agree) and with its
default exchange phase. Blocks are computed once (their time is printed) and shared.

Run: python benchmarks/bench_design.py [--n 1000] [--k 30] [--repeats 3] [--threads N]
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402
from torchcal.design import CRITERIA, RIDGE, design_blocks, draw_candidates, select_from_blocks  # noqa: E402
from torchcal.measurement_setup import MeasurementSetup  # noqa: E402
from torchcal.model import CalibrationModel  # noqa: E402


def _crit(A, m, criterion, G):
    P = A.shape[0]
    if criterion in ("d", "o1"):
        s, ld = np.linalg.slogdet(A)
        ld = ld if s > 0 else -math.inf
        return ld if criterion == "d" else math.exp(ld / (2 * P)) / math.sqrt(m)
    if criterion == "test":
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError:
            return -math.inf
        X = np.linalg.solve(L, G)  # tr(A^-1 G) = tr(L^-T L^-1 G)
        X = np.linalg.solve(L.T, X)
        return -math.sqrt(max(np.trace(X), 0.0))
    lam = np.clip(np.linalg.eigvalsh(A), 0, None)
    lo, hi = lam[0], lam[-1]
    if criterion == "o4":
        return lo / math.sqrt(hi)
    return -0.5 * (math.log(hi) - math.log(max(lo, 1e-300)))


def naive_greedy(Js, k, criterion, G=None):
    """Greedy forward selection, one criterion evaluation per candidate and step."""
    N, r, P = Js.shape
    total = float(np.einsum("nrp,nrp->", Js, Js))
    ridge = RIDGE * total / P if total > 0 else RIDGE
    JtJ = np.einsum("nrp,nrq->npq", Js, Js)
    sel, A = [], ridge * np.eye(P)

    def grow(n, crit):
        nonlocal A
        while len(sel) < n:
            best, bc = -math.inf, -1
            for c in range(N):
                if c in sel:
                    continue
                v = _crit(A + JtJ[c], len(sel) + 1, crit, G)
                if v > best:
                    best, bc = v, c
            if bc < 0:  # every candidate -inf: the first free one, as an argmax over -inf
                bc = next(c for c in range(N) if c not in sel)
            sel.append(bc)
            A = A + JtJ[bc]

    if criterion not in ("d", "o1"):
        grow(min(k, -(-P // r)), "d")
    grow(k, criterion)
    return sel, _crit(A, k, criterion, G)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--criteria", nargs="*", default=list(CRITERIA))
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    chain = tc.load_scenario().chain()
    q = draw_candidates(chain, a.n, seed=0)
    eye = torch.eye(4, dtype=torch.float64)
    pose_model = CalibrationModel(chain, MeasurementSetup("pose", eye, eye))
    models = [("pose, 30 params", pose_model, tc.puma560_params("pose")),
              ("point, 27 params", chain, tc.puma560_params("position"))]
    rows, notes = [], []
    for label, model, params in models:
        t0 = time.perf_counter()
        Js, params, _ = design_blocks(model, q, params)
        notes.append(f"{label}: blocks {tuple(Js.shape)} in {time.perf_counter() - t0:.3f} s")
        pose = Js.shape[1] == 6
        Tb = Js[:, :3] if pose else Js
        Jn = Js.numpy()
        Gn = (np.einsum("nrp,nrq->pq", Tb.numpy(), Tb.numpy()) / Tb.shape[0])
        for crit in a.criteria:
            kw = dict(criterion=crit, test_blocks=Tb if crit == "test" else None, params=params, n_random=1)
            d_g = select_from_blocks(Js, a.k, exchange=False, **kw)
            t_g = median_time(lambda: select_from_blocks(Js, a.k, exchange=False, **kw), repeats=a.repeats, warmup=0)
            d_x = select_from_blocks(Js, a.k, **kw)
            t_x = median_time(lambda: select_from_blocks(Js, a.k, **kw), repeats=a.repeats, warmup=0)
            t1 = time.perf_counter()
            sel, val = naive_greedy(Jn, a.k, crit, Gn if crit == "test" else None)
            t_n = time.perf_counter() - t1
            same = list(d_g.indices) == sel
            rows.append((label, crit, f"{t_n:.3f}", f"{t_g:.3f}", f"{t_n / t_g:.1f}", "yes" if same else
                         f"no ({len(set(sel) & set(d_g.indices))}/{a.k})", f"{val:.6g}", f"{d_g.value:.6g}",
                         f"{t_x:.3f}", f"{d_x.value:.6g}", d_x.n_exchanges))
    print(f"select {a.k} of {a.n} candidates, PUMA 560 ({machine()}); torchcal medians of {a.repeats}, naive once")
    print(table(rows, ["model", "criterion", "naive greedy s", "torchcal greedy s", "speed-up", "same selection",
                       "naive value", "torchcal greedy value", "torchcal greedy+exchange s", "after exchange",
                       "exchanges"]))
    for n in notes:
        print(n)


if __name__ == "__main__":
    main()
