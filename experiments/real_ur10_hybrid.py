"""Beyond the paper, on real data: the ``hybrid`` model (geometry + physical terms + a learned residual,
each kept only where cross-validation on the training data shows a gain beyond its fold-to-fold noise)
against ``geometric`` and ``physical`` on the IPA UR10 + laser tracker data (Landgraf et al., CASE 2021).
Held-out data only: Series C split in half at random (seed 0), trained on all of C and evaluated on
Series B with no refit, and a learning curve over the number of training poses; fit times in fit_s.

Print the tables: ``python experiments/real_ur10_hybrid.py --out results`` (REPORT.md and results.csv
in results/real_ur10_hybrid)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import Claim, Experiment, RealCalibrationCondition, mean_value  # noqa: E402

ROBOT = "dh:data/real/ipa_ur10/ur10_cb3_dh.json"
C = "ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv"
B = "ipa:data/real/ipa_ur10/Series_B/measurements_joint_configurations.csv"
B_KEY = "Series_B/measurements_joint_configurations.csv"
MODELS = ("geometric", "physical", "hybrid")
# issue 13's targets (held-out mean position error of the probe origin, mm)
TARGETS = {"half": 0.33, "B": 0.60}
SAME_MM = 1e-6  # two fits of one model are "the same" to this, mm


def conditions(mode):
    sizes = (30, 100, 300, 1000)
    seeds = (0,) if mode.quick else (0, 1, 2)
    out = [RealCalibrationCondition({"study": "half split"}, ROBOT, C, MODELS, split=0.5, seed=0),
           RealCalibrationCondition({"study": "C -> B"}, ROBOT, C, MODELS, evaluate=((B, False),))]
    out += [RealCalibrationCondition({"study": "learning curve"}, ROBOT, C, MODELS, split=0.5, n_train=n, seed=s)
            for n in sizes for s in seeds]
    return out


def claims(frame):
    half = frame[frame.study == "half split"]
    cb = frame[frame.study == "C -> B"]
    lc = frame[frame.study == "learning curve"]
    h = {m: mean_value(half, model=m, eval="held-out") for m in MODELS}
    b = {m: mean_value(cb, model=m, eval=B_KEY) for m in MODELS}
    n_min = int(lc.n_train.min())
    small = {m: mean_value(lc, model=m, n_train=n_min, eval="held-out") for m in MODELS}
    # fit times live in timings.csv, not results.csv: shown when the frame still carries them
    fit = {m: float(half[half.model == m].fit_s.mean()) for m in MODELS} if "fit_s" in half else None
    return [
        Claim("UR10, Series C half split: held-out mean position error", f"issue target: hybrid <= {TARGETS['half']} mm",
              ", ".join(f"{m} {h[m]:.3f}" for m in MODELS) + " mm" +
              ("; fit " + ", ".join(f"{m} {fit[m]:.0f} s" for m in MODELS) if fit else ""), h["hybrid"] <= TARGETS["half"],
              "hybrid: physical terms and learned residual selected by 5-fold CV on the training half only"),
        Claim("UR10, trained on C, evaluated on B with no refit", f"issue target: hybrid <= {TARGETS['B']} mm",
              ", ".join(f"{m} {b[m]:.3f}" for m in MODELS) + " mm", b["hybrid"] <= TARGETS["B"],
              "nothing chosen on Series B"),
        Claim(f"UR10, {n_min} training poses: no selected model worse than geometry alone",
              "issue target: hybrid <= geometric", ", ".join(f"{m} {small[m]:.3f}" for m in MODELS) + " mm",
              # the same model fitted twice stops at points that agree to ~1e-8 mm (MINPACK's tests against the
              # noise-level stop): "no worse" is judged to 1e-6 mm, far below anything measured
              small["hybrid"] <= small["geometric"] + SAME_MM, "the selection falls back to simpler models when CV shows no gain"),
    ]


def figure(frame):
    from torchcal.plotting import held_out_figure

    return held_out_figure(frame, MODELS, "Real UR10 + laser tracker: hybrid model, held-out accuracy")


EXPERIMENT = Experiment("real_ur10_hybrid", "Real UR10: geometry + physical + learned (held-out)", conditions, figure,
                        claims, notes="Position error of the probe origin, mm. hybrid = the terms the 5-fold CV on "
                                      "the training data keeps (physical: none / gravity / gravity + harmonics; "
                                      "learned: joint-space or Cartesian MLP on gravity-aligned features, size and "
                                      "weight decay by CV, off unless the CV gain exceeds its standard error).")

if __name__ == "__main__":
    main(EXPERIMENT)
