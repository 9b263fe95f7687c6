"""Beyond the paper, on real data: a UR10 measured by a laser tracker with a 6D probe (IPA data set,
Landgraf et al., CASE 2021). Each named model (registration, offsets, geometric, physical) is
calibrated and judged on held-out data only: Series C split in half at random (seed 0), a learning
curve over the number of training poses, and trained on all of C, evaluated on Series B with no
refit (and with the tracker frame re-registered)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import Claim, Experiment, RealCalibrationCondition, mean_value  # noqa: E402

ROBOT = "dh:data/real/ipa_ur10/ur10_cb3_dh.json"
C = "ipa:data/real/ipa_ur10/Series_C/measurements_random_poses.csv"
B = "ipa:data/real/ipa_ur10/Series_B/measurements_joint_configurations.csv"
MODELS = ("registration", "offsets", "geometric", "physical")
# the data sheet's independent numpy/SciPy calibration (position error of the probe origin, mean mm)
REFERENCE = {"half": {"registration": 0.90, "offsets": 0.50, "geometric": 0.445}, "B": {"geometric": 1.41}}


def conditions(mode):
    sizes = (30, 100, 300, 1000) if mode.quick else (30, 60, 100, 200, 400, 700, 1000)
    seeds = (0,) if mode.quick else (0, 1, 2)
    out = [RealCalibrationCondition({"study": "half split"}, ROBOT, C, MODELS, split=0.5, seed=0),
           RealCalibrationCondition({"study": "C -> B"}, ROBOT, C, MODELS, evaluate=((B, False), (B, True)))]
    out += [RealCalibrationCondition({"study": "learning curve"}, ROBOT, C, ("geometric", "physical"), split=0.5,
                                     n_train=n, seed=s) for n in sizes for s in seeds]
    return out


def claims(frame):
    half = frame[frame.study == "half split"]
    cb = frame[frame.study == "C -> B"]
    h = {m: mean_value(half, model=m, eval="held-out") for m in MODELS}
    b = {m: mean_value(cb, model=m, reregistered=False, eval="Series_B/measurements_joint_configurations.csv")
         for m in MODELS}
    lc = frame[frame.study == "learning curve"]
    n_min = int(lc.n_train.min())
    lc_geo, lc_phys = mean_value(lc, model="geometric", n_train=n_min, eval="held-out"), \
        mean_value(lc, model="physical", n_train=n_min, eval="held-out")
    text = ", ".join(f"{m} {h[m]:.3f}" for m in MODELS)
    return [
        Claim("UR10, Series C half split: held-out mean position error per model",
              "data sheet (SciPy reference): registration 0.90, + offsets 0.50, geometric 0.445 mm",
              text + " mm", all(h[m] <= REFERENCE["half"][m] * 1.02 for m in REFERENCE["half"]),
              "the same protocol (seed-0 random half, position error of the probe origin); 2 % tolerance"),
        Claim("UR10, trained on C, evaluated on B with no refit",
              "data sheet: geometric 1.41 mm; + 5 gravity-deflection terms 0.70 mm",
              ", ".join(f"{m} {b[m]:.3f}" for m in MODELS) + " mm",
              b["geometric"] <= 1.41 and b["physical"] <= 0.70,
              "physical = geometric + gravity-driven deflections of every joint whose axis is not vertical "
              "(unit-weight torque regressors, reduced to the identifiable set)"),
        Claim(f"UR10, {n_min} training poses", "(beyond the paper; issue target: no model worse than geometry)",
              f"held-out mean: geometric {lc_geo:.3f}, physical {lc_phys:.3f} mm", lc_phys <= lc_geo * 1.05,
              "more parameters on few poses can overfit; the selection of terms is the learned-term issue's"),
    ]


def figure(frame):
    from torchcal.plotting import held_out_figure

    return held_out_figure(frame, MODELS, "Real UR10 + laser tracker: held-out accuracy")


EXPERIMENT = Experiment("real_ur10", "Real UR10 with a laser tracker (held-out)", conditions, figure, claims,
                        notes="Position error of the probe origin, mm. Registration: closed form, then refined with "
                              "every model. 6D residuals: rotation weighted by the tracker's median position/angle "
                              "noise ratio (clipped to 0.01-1 m/rad).")

if __name__ == "__main__":
    main(EXPERIMENT)
