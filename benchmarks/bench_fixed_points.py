"""Calibration without an instrument (MUKCa: a ball in two sockets): torchcal against SciPy, and a fleet in one batch.

For every unit of ``data/real/mukca`` (all placements, the geometric model on its identifiable set) this
script times ``torchcal.calibrate`` -- the identifiable-set reduction on the data's gauge-free Jacobian
included -- and SciPy's ``least_squares`` (``method="lm"``, MINPACK, finite-difference Jacobian) on the
same residual rows (socket-centred points and the weighted 50 mm distance, torchcal's model evaluated
through numpy) from the same start, and prints the ratio and the two final costs (they must agree: an
independent solver on the same objective). Then the two Pandas as one batched fleet against the two
calibrated one after the other, with and without the shared prior; and a fleet of four (the two Pandas,
each twice: timing only -- the data hold two Panda units) against the issue's 3 s target.

Targets (issue 22): one calibration of a unit (all placements) < 2 s; the fleet of four in one batch < 3 s.

Run: python benchmarks/bench_fixed_points.py [--repeats 5]
"""

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import machine, median_time, table  # noqa: E402

from torchcal.builders import urdf_chain  # noqa: E402
from torchcal.calibrate import calibrate  # noqa: E402
from torchcal.fixed_points import FixedPoints  # noqa: E402
from torchcal.fleet import calibrate_fleet  # noqa: E402
from torchcal.readers import read_measurements  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "real" / "mukca"
UNITS = {"panda_2": ("panda.urdf", "panda_link0"), "panda_3": ("panda.urdf", "panda_link0"),
         "kuka_14": ("iiwa14.urdf", "base_link"), "dinova_1": ("gen3lite.urdf", "world")}


def _scipy_fit(cal):
    """SciPy LM (finite differences) on torchcal's residual rows of ``cal``'s model and parameters, from the
    nominal; returns (cost m^2, seconds)."""
    m, data = cal.model, cal.data
    fixed = FixedPoints.of(data)
    idx = m.param_index(cal.params)
    q = data.q[None]

    def fun(v):
        x = torch.zeros(1, m.n_params, dtype=torch.float64)
        x[0, idx] = torch.from_numpy(v)
        return m.residual(q, x, fixed)[0].numpy()

    res = {}

    def run():
        res["r"] = least_squares(fun, np.zeros(len(idx)), method="lm", x_scale="jac")

    t = median_time(run, repeats=1, warmup=0)
    return float(res["r"].cost), t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"machine: {machine()}")
    rows, pandas = [], []
    for unit, (urdf, base) in UNITS.items():
        chain = urdf_chain(DATA / "urdf" / urdf, "ball_link", base=base, tool=None)
        data = read_measurements(f"mukca:{DATA / 'data' / unit}")
        cal = calibrate(chain, data, "geometric", check_readings=False)
        t = median_time(lambda: calibrate(chain, data, "geometric", check_readings=False), repeats=a.repeats)
        cost_sp, t_sp = _scipy_fit(cal)
        cost_tc = float(cal.fit.cost[0])
        rows.append([unit, len(data), len(cal.params), f"{t:.3f}", f"{t_sp:.2f}", f"{t_sp / t:.0f}x",
                     f"{cost_tc:.6e}", f"{cost_sp:.6e}", f"{abs(cost_tc - cost_sp) / cost_sp:.1e}",
                     "met" if t < 2.0 else "missed"])
        if unit.startswith("panda"):
            pandas.append((chain, data))
    print("\none unit, all placements, geometric: torchcal.calibrate (reduction included) vs SciPy LM (FD Jacobian)")
    print(table(rows, ["unit", "samples", "params", "torchcal_s", "scipy_s", "ratio", "cost_torchcal_m2",
                       "cost_scipy_m2", "rel_diff", "< 2 s"]))
    chain = pandas[0][0]
    two = [d for _, d in pandas]
    frows = []
    for prior in (False, True):
        t_batch = median_time(lambda: calibrate_fleet(chain, two, prior=prior), repeats=a.repeats)
        t_seq = median_time(lambda: [calibrate(chain, d, check_readings=False) for d in two], repeats=a.repeats) \
            if not prior else float("nan")
        frows.append(["2 Pandas", "shared prior" if prior else "none", f"{t_batch:.3f}",
                      "-" if prior else f"{t_seq:.3f}", "-" if prior else f"{t_seq / t_batch:.2f}x", "-"])
    four = two + two
    t4 = median_time(lambda: calibrate_fleet(chain, four), repeats=a.repeats)
    frows.append(["4 (2 Pandas x 2)", "none", f"{t4:.3f}", "-", "-", "met" if t4 < 3.0 else "missed"])
    print("\nfleet in one batch (geometric)")
    print(table(frows, ["fleet", "prior", "batch_s", "one_by_one_s", "ratio", "< 3 s"]))


if __name__ == "__main__":
    main()
