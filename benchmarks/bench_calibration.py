"""Calibrations per second: torchcal's batched LM against a loop of scipy.optimize.least_squares(lm).

1000 independent 27-parameter calibrations of the standard scenario (S2, 32 points, R = 0.05 mm,
joint noise). The competitor is what a researcher would write: the same paper model in numpy
(elementary 4x4 products over the 32 poses), one least_squares call per problem, with (a)
finite-difference and (b) analytic Jacobians. The SciPy loop runs on the first ``--scipy-n``
problems and its time is scaled to 1000 (it is a loop: time is linear in the count). The same
run checks that both reach the same solutions (max relative difference in scaled units).

Run: python benchmarks/bench_calibration.py [--n 1000] [--scipy-n 100]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares as scipy_lsq

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402
from torchcal.campaign import campaign_plans  # noqa: E402
from torchcal.identifiability import extreme_scaling  # noqa: E402
from torchcal.simulate import measure  # noqa: E402


class NumpyModel:
    """The paper's chain in numpy: per elementary a 4x4 product over all poses."""

    def __init__(self, chain, params):
        self.els = chain.elementaries
        self.err_index = {n: i for i, n in enumerate(params)}

    def _values(self, q, x):
        out = []
        for e in self.els:
            v = np.full(q.shape[0], e.nominal)
            if e.joint is not None:
                v = v + e.direction * q[:, e.joint]
            if e.error in self.err_index:
                v = v + x[self.err_index[e.error]]
            out.append(v)
        return out

    @staticmethod
    def _apply(R, p, e, v):
        a = e.axis
        if e.is_rotation:
            i, j = (a + 1) % 3, (a + 2) % 3
            c, s = np.cos(v)[:, None], np.sin(v)[:, None]
            ci, cj = R[:, :, i].copy(), R[:, :, j].copy()
            R = R.copy()
            R[:, :, i], R[:, :, j] = c * ci + s * cj, c * cj - s * ci
            return R, p
        return R, p + R[:, :, a] * v[:, None]

    def tcp(self, q, x):
        n = q.shape[0]
        R, p = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))
        for e, v in zip(self.els, self._values(q, x)):
            R, p = self._apply(R, p, e, v)
        return p

    def jac(self, q, x):
        n = q.shape[0]
        R, p = np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3))
        cols = {}
        frames = []
        for e, v in zip(self.els, self._values(q, x)):
            frames.append((e, R, p))
            R, p = self._apply(R, p, e, v)
        for e, Rk, pk in frames:
            if e.error in self.err_index:
                axis = Rk[:, :, e.axis]
                cols[self.err_index[e.error]] = np.cross(axis, p - pk) if e.is_rotation else axis
        return np.stack([cols[i] for i in range(len(self.err_index))], -1).reshape(-1, len(self.err_index))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--scipy-n", type=int, default=100)
    a = ap.parse_args()
    sc = tc.load_scenario()
    chain = sc.chain()
    params = tc.puma560_params("position")
    cfg = tc.CampaignConfig(trials=a.n, models=("27",), eval_regions=("E2",))
    plan, evals = campaign_plans(sc, cfg, chain)
    scale = extreme_scaling(chain, params)
    truth = sc.true_error_vector(chain).expand(a.n, -1)
    g = torch.Generator().manual_seed(0)
    js = torch.tensor(sc.joint_noise_std, dtype=torch.float64)

    def simulate():
        dq = torch.randn(a.n, 1, plan.n, 6, generator=g, dtype=torch.float64) * js
        noise = torch.randn(a.n, 1, plan.n, 3, generator=g, dtype=torch.float64) * (sc.repeatability / 3**0.5)
        return measure(chain, plan.q, truth, dq, noise)

    # torchcal: simulation + identification + evaluation, batched; medians of 5 runs after warm-up
    def full_run():
        meas = simulate()
        res = tc.identify(chain, plan.q, meas, params, scale=scale, ftol=1e-12, xtol=1e-12, gtol=1e-12)
        ep = evals["E2"]
        dqe = torch.randn(a.n, ep.n, 6, generator=g, dtype=torch.float64) * js
        actual = tc.tcp_position(chain, ep.q + dqe, truth[:, None])
        after = (actual - tc.tcp_position(chain, ep.q, res.errors[:, None])).norm(dim=-1).mean()
        return meas, res, after

    meas, res, after = full_run()
    t_tc = median_time(full_run, repeats=5, warmup=1)
    t_tc_id = median_time(lambda: tc.identify(chain, plan.q, meas, params, scale=scale, ftol=1e-12, xtol=1e-12,
                                              gtol=1e-12), repeats=5, warmup=1)
    # the same solver on the other Jacobian kernel (twists; the default for points is the reverse passes)
    res_ag = tc.identify(chain, plan.q, meas, params, scale=scale, ftol=1e-12, xtol=1e-12, gtol=1e-12,
                         jacobian="twist")
    t_tc_ag = median_time(lambda: tc.identify(chain, plan.q, meas, params, scale=scale, ftol=1e-12, xtol=1e-12,
                                              gtol=1e-12, jacobian="twist"), repeats=5, warmup=1)
    rel_ag = float((((res.x - res_ag.x) / scale).norm(dim=-1) / (res_ag.x / scale).norm(dim=-1)).max())

    model = NumpyModel(chain, params)
    qn = plan.q.numpy()
    xs = scale.numpy()
    n_sp = min(a.scipy_n, a.n)
    rows, diffs = [], {}
    for label, use_jac in (("scipy lm, finite differences", False), ("scipy lm, analytic Jacobian", True)):
        sols = []
        t0 = time.perf_counter()
        for b in range(n_sp):
            m = meas[b].numpy()
            fun = lambda x: (model.tcp(qn, x) - m).reshape(-1)
            kw = dict(jac=lambda x: model.jac(qn, x)) if use_jac else {}
            r = scipy_lsq(fun, np.zeros(27), method="lm", x_scale=xs, ftol=1e-12, xtol=1e-12, gtol=1e-12, **kw)
            sols.append(r.x)
        t = (time.perf_counter() - t0) * a.n / n_sp
        sols = torch.tensor(np.array(sols))
        rel = (((res.x[:n_sp] - sols) / scale).norm(dim=-1) / (sols / scale).norm(dim=-1)).max()
        diffs[label] = float(rel)
        rows.append((label, f"{t:.2f}", f"{a.n / t:.0f}", f"{t / t_tc_id:.1f}", f"{t / t_tc:.1f}", f"{float(rel):.1e}"))
    rows.insert(0, ("torchcal identify (batched LM)", f"{t_tc_id:.2f}", f"{a.n / t_tc_id:.0f}", "1.0", "-", "-"))
    rows.insert(1, ("torchcal identify, twist Jacobian", f"{t_tc_ag:.2f}", f"{a.n / t_tc_ag:.0f}",
                    f"{t_tc_ag / t_tc_id:.1f}", "-", f"{rel_ag:.1e}"))
    rows.insert(2, ("torchcal simulate+identify+evaluate", f"{t_tc:.2f}", f"{a.n / t_tc:.0f}", "-", "1.0", "-"))
    print(f"{a.n} calibrations, 27 parameters, 32 points ({machine()}); SciPy timed on {n_sp} problems, scaled")
    print(table(rows, ["method", f"s per {a.n}", "calibrations/s", "/ torchcal identify", "/ torchcal sim+id+eval",
                       "max rel. diff of x (scaled)"]))
    print(f"torchcal: {int(res.success.sum())}/{a.n} converged, median {int(res.solver.n_iter.median())} iterations; "
          f"mean E2 error after calibration {float(after) * 1e3:.3f} mm")


if __name__ == "__main__":
    main()
