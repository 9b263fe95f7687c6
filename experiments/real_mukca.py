"""Beyond the paper, with no instrument at all: MUKCa data (a ball on the flange seated in two sockets 50 mm
apart, at several placements of the socket plate) of two Franka Pandas, a KUKA iiwa14 and a Kinova Gen3 lite.

Per unit: leave one placement out (trained on the others) and trained on the front placement alone, each
judged on the placements not used for the fit: the per-socket RMS of the predicted ball centres about their
mean (mean over the held-out placements of the mean over their sockets) and the error of the predicted
distance between the socket means, nominal -> calibrated; the models ``offsets``, ``geometric`` and
``physical`` (and geometric with a robust loss); panda_2 with and without its ``high`` placement (the data sheet's quirk); the two Pandas as a
fleet, with and without the shared prior, trained on one placement. Reference figures: the data sheet's
independent calibration (plain least squares with unknown socket centres) and the authors' published ones."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import Claim, Experiment, FixedPointCondition  # noqa: E402

DATA = "data/real/mukca"
UNITS = {  # unit: (robot, tip, front placement)
    "panda_2": (f"urdf:{DATA}/urdf/panda.urdf", "ball_link", "front_center"),
    "panda_3": (f"urdf:{DATA}/urdf/panda.urdf", "ball_link", "frontcenter"),
    "kuka_14": (f"urdf:{DATA}/urdf/iiwa14.urdf", "ball_link", "front"),
    "dinova_1": (f"urdf:{DATA}/urdf/gen3lite.urdf", "ball_link", "front"),
}
# the data sheet's independent reference (plain least squares, unknown socket centres): held-out placements,
# (leave one out: RMS, |d - 50|), (front only: RMS, |d - 50|), mm, and the nominal of leave one out
REFERENCE = {"panda_2": ((0.42, 0.17), (0.52, 0.17), (8.39, 1.59)), "panda_3": ((0.21, 0.04), (0.27, 0.05), (3.55, 0.84)),
             "kuka_14": ((0.27, 0.07), (0.30, 0.07), (0.83, 0.14)), "dinova_1": ((3.7, 1.03), (6.8, 2.5), (6.56, 1.08))}
# dinova_1's leave-one-out distance error: the data sheet gives 0.48 (authors' objective) / 1.03 (plain LS)
TARGET = {"panda_2": (0.42, 0.17), "panda_3": (0.21, 0.04), "kuka_14": (0.27, 0.07), "dinova_1": (3.7, 0.48)}
MODELS = ("offsets", "geometric", "physical")


def conditions(mode):
    out = []
    for unit, (robot, tip, front) in UNITS.items():
        spec = f"mukca:{DATA}/data/{unit}"
        out.append(FixedPointCondition({"set": "all placements"}, robot, tip, spec, MODELS))
        out.append(FixedPointCondition({"set": "all placements"}, robot, tip, spec, MODELS, protocol="train_on",
                                       train_on=(front,)))
        if not mode.quick:  # a robust loss does not pay on these data (full mode shows it)
            out.append(FixedPointCondition({"set": "robust"}, robot, tip, spec, ("geometric",), robust="cauchy"))
    robot, tip, _ = UNITS["panda_2"]
    out.append(FixedPointCondition({"set": "without high"}, robot, tip, f"mukca:{DATA}/data/panda_2", MODELS,
                                   exclude=("high",)))
    out.append(FixedPointCondition({"set": "without high"}, robot, tip, f"mukca:{DATA}/data/panda_2", ("geometric",),
                                   protocol="train_on", train_on=("front_center",), exclude=("high",)))
    for unit, other in (("panda_2", "panda_3"), ("panda_3", "panda_2")):  # a fleet of two, trained on one placement
        for prior in (False, True):
            out.append(FixedPointCondition({"set": "fleet"}, robot, tip, f"mukca:{DATA}/data/{unit}", ("geometric",),
                                           protocol="train_on", train_on=(UNITS[unit][2],),
                                           fleet=(f"mukca:{DATA}/data/{other}",), prior=prior))
    return out


def _mean(frame, **where):
    d = frame
    for k, v in where.items():
        d = d[d[k] == v]
    return float(d.value.mean()) if len(d) else float("nan")


def _close(ours, ref):
    return abs(ours - ref) <= max(0.05 * ref, 0.005 + 1e-9)


def claims(frame):
    out = []
    for unit in UNITS:
        sel = dict(robot_unit=unit, set="all placements", protocol="leave_one_out", stage="calibrated")
        rms = {m: _mean(frame, model=m, metric="consistency_rms_mm", **sel) for m in MODELS}
        dist = {m: _mean(frame, model=m, metric="distance_error_mm", **sel) for m in MODELS}
        nom = (_mean(frame, model="geometric", metric="consistency_rms_mm", **{**sel, "stage": "nominal"}),
               _mean(frame, model="geometric", metric="distance_error_mm", **{**sel, "stage": "nominal"}))
        ref, tgt = REFERENCE[unit], TARGET[unit]
        figures = ", ".join(f"{m} {rms[m]:.3f} / {dist[m]:.3f}" for m in MODELS)
        out.append(Claim(f"{unit}: leave one placement out, geometric, per-socket RMS / distance error (held out)",
                         f"data sheet reference (geometric): {ref[2][0]:.2f} / {ref[2][1]:.2f} -> {tgt[0]:.2f} / "
                         f"{tgt[1]:.2f} mm", f"nominal {nom[0]:.2f} / {nom[1]:.2f} -> {figures} mm",
                         rms["geometric"] <= tgt[0] and dist["geometric"] <= tgt[1],
                         "verdict on geometric, the reference's model"))
        beyond = [m for m in MODELS if m != "geometric" and rms[m] < rms["geometric"] and dist[m] <= dist["geometric"]]
        out.append(Claim(f"{unit}: does a model other than geometric pay (leave one placement out)?",
                         "data sheet: the reference is geometric only; what it leaves is non-geometric",
                         f"better than geometric on both metrics: {', '.join(beyond) or 'none'}", bool(beyond),
                         "compared on the held-out placements of all three models (a report, not a selection)"))
        sel = dict(robot_unit=unit, set="all placements", protocol="train_on", stage="calibrated", model="geometric")
        r1, d1 = _mean(frame, metric="consistency_rms_mm", **sel), _mean(frame, metric="distance_error_mm", **sel)
        out.append(Claim(f"{unit}: trained on the front placement only (geometric), judged on the others",
                         f"data sheet reference: {ref[1][0]:.2f} / {ref[1][1]:.2f} mm",
                         f"{r1:.3f} / {d1:.3f} mm", _close(r1, ref[1][0]) and _close(d1, ref[1][1]),
                         "agreement within 5 % or the reference's rounding (0.005 mm)"))
    for unit in UNITS if "robust" in set(frame.set) else ():
        sel = dict(robot_unit=unit, protocol="leave_one_out", stage="calibrated", model="geometric")
        plain = [_mean(frame, set="all placements", metric=k, **sel) for k in ("consistency_rms_mm", "distance_error_mm")]
        rob = [_mean(frame, set="robust", metric=k, **sel) for k in ("consistency_rms_mm", "distance_error_mm")]
        out.append(Claim(f"{unit}: does a robust loss (Cauchy, reweighted means) pay? geometric, leave one out",
                         "data sheet: one dinova_1 socket moved mid-recording",
                         f"least squares {plain[0]:.3f} / {plain[1]:.3f}, Cauchy {rob[0]:.3f} / {rob[1]:.3f} mm",
                         rob[0] < plain[0] and rob[1] <= plain[1], "per-socket RMS / distance error, held out"))
    sel = dict(robot_unit="panda_2", set="without high", protocol="train_on", model="geometric", metric="mean_abs_error_mm")
    before, after = _mean(frame, stage="nominal", **sel), _mean(frame, stage="calibrated", **sel)
    out.append(Claim("panda_2 without high, trained on front_center: mean absolute error of the other 7 placements",
                     "MUKCa README: 7.79 -> 0.347 mm", f"{before:.2f} -> {after:.3f} mm", after <= 0.347 * 1.05,
                     "mean distance of a predicted ball centre to its socket mean; agreement within 5 %"))
    for unit in ("panda_2", "panda_3"):
        sel = dict(robot_unit=unit, set="fleet", stage="calibrated", metric="consistency_rms_mm")
        alone, shared = _mean(frame, prior=False, **sel), _mean(frame, prior=True, **sel)
        out.append(Claim(f"{unit} trained on one placement: the fleet's shared prior (the other Panda) against alone",
                         "(issue: show whether the prior helps a unit with few placements)",
                         f"alone {alone:.3f}, with the prior {shared:.3f} mm (per-socket RMS, held out)",
                         shared < alone, "a fleet of two: the prior's centre is the other unit"))
    return out


def figure(frame):
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="paper")
    d = frame[(frame.set == "all placements") & (frame.protocol == "leave_one_out")].copy()
    d["model"] = d.apply(lambda r: "nominal" if r.stage == "nominal" else r.model, axis=1)
    d = d.drop_duplicates(["robot_unit", "model", "eval", "metric", "value"])
    d["metric"] = d.metric.map({"consistency_rms_mm": "per-socket RMS, mm", "distance_error_mm": "|d - 50 mm|, mm",
                                "mean_abs_error_mm": "mean abs. error, mm"})
    d = d[d.metric != "mean abs. error, mm"]
    g = sns.catplot(data=d, x="robot_unit", y="value", hue="model", col="metric", kind="bar", height=3.2, aspect=1.3,
                    hue_order=["nominal", *MODELS], sharey=False, errorbar=None)
    for ax in g.axes.flat:
        ax.set_yscale("log")
    g.set_axis_labels("unit", "held-out placement, mm (log)")
    g.figure.suptitle("No instrument: a ball in two sockets (MUKCa), leave one placement out", y=1.06)
    return g.figure


EXPERIMENT = Experiment("real_mukca", "No instrument: a ball in two sockets (MUKCa), four real units", conditions,
                        figure, claims,
                        notes="Socket centres eliminated (never robot parameters); the base frame is the gauge, found "
                              "and removed by the identifiability analysis. Reference figures from the data sheet.")

if __name__ == "__main__":
    main(EXPERIMENT)
