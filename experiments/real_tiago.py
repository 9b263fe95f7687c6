"""Beyond the paper, on real data: a TIAGo (prismatic torso + 7R arm) measured by motion capture
(FIGAROH examples). Trained on the training session, judged on the validation session (another
day), each named model, with the regularisation chosen on the validation session (FIGAROH's
protocol) or by cross-validation on the training session alone; the 4-point marker body against
its BL point alone. Metric: FIGAROH's norm RMSE of the BL point, sqrt(mean |e|^2)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import Claim, Experiment, RealCalibrationCondition  # noqa: E402

ROBOT = "urdf:data/real/tiago_mocap/tiago_48_hey5.urdf"
TIP = "wrist_ft_tool_link"
TRAIN = "mocap:data/real/tiago_mocap/qualisys_2021-11-30_static_postures.csv"
VALID = "mocap:data/real/tiago_mocap/qualisys_2021-11-26_static_postures.csv"
MODELS = ("registration", "offsets", "geometric", "physical")
FIGAROH = {"registration": (3.37, 4.87), "offsets": (2.88, 4.23), "geometric": (1.64, 3.07)}  # training, validation


def conditions(mode):
    common = dict(models=MODELS, tip=TIP, evaluate=((VALID, False),))
    return [RealCalibrationCondition({"body": "4 points", "regularization": "none"}, ROBOT, TRAIN, **common),
            RealCalibrationCondition({"body": "4 points", "regularization": "cv on validation"}, ROBOT, TRAIN,
                                     regularization="cv", validation=VALID, **common),
            RealCalibrationCondition({"body": "4 points", "regularization": "cv on training"}, ROBOT, TRAIN,
                                     regularization="cv", **common),
            RealCalibrationCondition({"body": "BL point", "regularization": "cv on validation"}, ROBOT, TRAIN,
                                     regularization="cv", validation=VALID, points=(0,), **common)]


def _bl(frame, **where):
    metric = "point1_rms_mm" if where.get("body", "4 points") == "4 points" else "position_rms_mm"
    d = frame[frame.metric == metric]
    for k, v in where.items():
        d = d[d[k] == v]
    return float(d.value.mean())


def claims(frame):
    val = "tiago_mocap/qualisys_2021-11-26_static_postures.csv"
    out = []
    for reg in ("none", "cv on validation", "cv on training"):
        v = {m: _bl(frame, model=m, regularization=reg, eval=val) for m in MODELS}
        t = {m: _bl(frame, model=m, regularization=reg, eval="training") for m in MODELS}
        out.append(Claim(f"TIAGo validation session, BL point norm RMSE (regularisation: {reg})",
                         "FIGAROH: registration 4.87, + offsets 4.23, full QR-selected 3.07 mm",
                         ", ".join(f"{m} {t[m]:.2f} / {v[m]:.2f}" for m in MODELS) + " mm (training / validation)",
                         v["geometric"] <= FIGAROH["geometric"][1],
                         "4-point marker body; choosing the regularisation on the validation session uses it twice "
                         "(FIGAROH's protocol); 'cv on training' never sees it"))
    one = _bl(frame, model="geometric", body="BL point", regularization="cv on validation", eval=val)
    four = _bl(frame, model="geometric", body="4 points", regularization="cv on validation", eval=val)
    out.append(Claim("TIAGo: the 4-point marker body against its BL point alone (geometric, validation)",
                     "(issue target: better with the 4-point body)", f"4 points {four:.2f}, BL point {one:.2f} mm",
                     four < one))
    return out


def figure(frame):
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="paper")
    d = frame[((frame.metric == "point1_rms_mm") & (frame.body == "4 points")) |
              ((frame.metric == "position_rms_mm") & (frame.body == "BL point"))].copy()
    d["set"] = d["eval"].map(lambda e: "training" if e == "training" else "validation")
    d["condition"] = d.body + ", " + d.regularization
    g = sns.catplot(data=d, x="model", y="value", hue="condition", col="set", kind="bar", height=3.2, aspect=1.2,
                    order=list(MODELS))
    g.set_axis_labels("model", "BL point norm RMSE, mm")
    for ax in g.axes.flat:
        ax.axhline(3.07, color="k", ls="--", lw=0.8)
    g.figure.suptitle("Real TIAGo + motion capture (dashed: FIGAROH full model, validation)", y=1.03)
    return g.figure


EXPERIMENT = Experiment("real_tiago", "Real TIAGo with motion capture (held-out session)", conditions, figure, claims,
                        notes="Marker positions in the Qualisys base frame; the mocap-to-base transform and the marker "
                              "points on the hand are identified with the kinematics. FIGAROH's figures are from "
                              "the data sheet.")

if __name__ == "__main__":
    main(EXPERIMENT)
