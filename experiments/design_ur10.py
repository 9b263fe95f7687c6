"""Optimal experiment design on the real UR10 (IPA laser-tracker data, issue 14): candidates are the joint
readings of a seeded random half of Series C; K poses are selected by each criterion on the nominal model only
(no measurement is used to select), the geometric model is calibrated on exactly those measured rows and
scored on the other half; random subsets of the same size over 10 seeds. Designs for the geometric and
for the physical (+ gravity deflection) model, and with the "test" criterion (the candidate half as test poses)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import DesignCondition  # noqa: E402
from torchcal.reproduce import Claim, Experiment  # noqa: E402

ROBOT = "dh:data/real/ipa_ur10/ur10_cb3_dh.json"
C = "ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv"
# an independent check (greedy D-optimal, K = 30, geometric model): held-out max 1.43 mm vs random 1.86 +- 0.52;
# mean 0.521 vs 0.492 +- 0.033 mm
REFERENCE = {"d_max": 1.43, "random_max": (1.86, 0.52), "d_mean": 0.521, "random_mean": (0.492, 0.033)}


def conditions(mode):
    ks = (30,) if mode.quick else (15, 30, 60)
    criteria = ("d", "test") if mode.quick else ("d", "o4", "cond", "test")
    return [DesignCondition({"experiment": "design_ur10"}, "real", ks=(k,), criteria=criteria, n_random=10,
                            robot=ROBOT, data=C, model="geometric", design_models=("geometric", "physical"))
            for k in ks]


def _stats(frame, k, metric):
    d = frame[(frame.k == k) & (frame.metric == metric)]
    r = d[d.design == "random"].value
    designed = {f"{row.design}/{row.design_model}": float(row.value) for row in d[d.design != "random"].itertuples()}
    return designed, float(r.mean()), float(r.std()), float(r.max())


def claims(frame):
    out = []
    for k in sorted(frame.k.unique()):
        mean_d, rm, rsd, _ = _stats(frame, k, "mean_mm")
        max_d, xm, xsd, _ = _stats(frame, k, "max_mm")
        dkey = "d/geometric"
        text = (f"D (geometric): mean {mean_d[dkey]:.3f}, max {max_d[dkey]:.3f} mm; random (10 seeds): mean "
                f"{rm:.3f} +- {rsd:.3f}, max {xm:.2f} +- {xsd:.2f} mm; others: " +
                ", ".join(f"{n} {mean_d[n]:.3f}/{max_d[n]:.2f}" for n in mean_d if n != dkey) + " (mean/max mm)")
        better_mean = [n for n in mean_d if mean_d[n] < rm - rsd]
        better_max = [n for n in max_d if max_d[n] < xm - xsd]
        verdict = (f"worst case: {len(better_max)} of {len(max_d)} designs beat random by more than 1 sd "
                   f"(D by {xm - max_d[dkey]:.2f} mm); mean: {len(better_mean)} of {len(mean_d)} beat random by "
                   f"more than 1 sd (D {mean_d[dkey] - rm:+.3f} mm vs random)")
        agrees = None
        if k == 30:  # the independent check's pattern: D better in the worst case, not in the mean
            agrees = bool(max_d[dkey] < xm and mean_d[dkey] > rm - rsd)
        out.append(Claim(f"UR10, K = {k} of 1386 candidate poses (Series C half): designed vs random, held-out half",
                         "independent check, K = 30: D max 1.43 vs random 1.86 +- 0.52 mm; mean 0.521 vs 0.492 +- "
                         "0.033 mm" if k == 30 else "(beyond the independent check)",
                         text, agrees, verdict))
    return out


def figure(frame):
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="paper")
    d = frame.copy()
    d["selection"] = d.design.where(d.design == "random", d.design + "/" + d.design_model)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, metric in zip(axes, ("mean_mm", "max_mm")):
        sns.pointplot(data=d[d.metric == metric], x="k", y="value", hue="selection", ax=ax, dodge=0.4,
                      errorbar="sd", linestyles="none")
        ax.set_xlabel("selected poses K")
        ax.set_ylabel(f"held-out position error, {metric.split('_')[0]} (mm)")
        ax.legend(fontsize=6)
    fig.suptitle("Real UR10: designed vs random pose selection (geometric calibration)")
    fig.tight_layout()
    return fig


EXPERIMENT = Experiment("design_ur10", "Optimal pose selection on the real UR10 (held-out)", conditions, figure,
                        claims, notes="Selection on the nominal model (instrument frame = identity, nominal probe "
                                      "frame, jac-scaled blocks); calibrate(..., 'geometric') on the selected rows; "
                                      "position error of the probe origin on the other half of Series C.")

if __name__ == "__main__":
    main(EXPERIMENT)
