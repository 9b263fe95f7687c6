"""Campaigns in float32 against float64 (issue 23 item 7), side by side in one process.

The standard scenario's campaign (S2 V1, 32 points, the 27-parameter model) with ``dtype="float32"``:
the same draws, truth and float64 evaluation, the identification in float32. Prints the wall time of
each (medians after a warm-up, plans cached) and how far the calibrated errors move per trial and
evaluation region (mm).

Run: python benchmarks/bench_float32.py [--trials 1000] [--repeats 3]
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import machine, median_time, table  # noqa: E402

import torchcal as tc  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    sc = tc.load_scenario()
    runs, times = {}, {}
    for dt in ("float64", "float32"):
        cfg = tc.CampaignConfig(meas_region="S2", trials=args.trials, models=("27",), dtype=dt)
        runs[dt] = tc.run_campaign(sc, cfg)
        times[dt] = median_time(lambda: tc.run_campaign(sc, cfg), args.repeats, warmup=0)
    a, b = (runs[d].frame.set_index(["trial", "model", "eval_region", "metric"]).value for d in ("float64", "float32"))
    d = (a - b).abs()
    after = d[d.index.get_level_values("metric").str.startswith("after")]
    rows = [(dt, args.trials, f"{times[dt]:.2f}", f"{times['float64'] / times[dt]:.2f}x") for dt in ("float64", "float32")]
    print(table(rows, ("dtype", "calibrations", "campaign s", "speed vs float64")))
    print(f"calibrated error, float32 - float64, per trial and region: max |diff| {after.max():.2e} mm, "
          f"mean {after.mean():.2e} mm (after_mean / after_rms / after_max); before and floor: {d.max() if after.empty else d[~d.index.isin(after.index)].max():.1e} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
