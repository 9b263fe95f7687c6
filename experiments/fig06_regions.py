"""Fig. 6: accuracy in E1, E2, E3 after measuring in S1, S2, S3 (32 points, V1)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, mean_of  # noqa: E402


def conditions(mode):
    return [CampaignCondition({"meas": s}, campaign(mode, meas_region=s, meas_volume=None)) for s in ("S1", "S2", "S3")]


def claims(frame):
    near = {"S1": "E1", "S2": "E2", "S3": "E3"}
    table = {(s, e): mean_of(frame, meas=s, eval_region=e) for s in near for e in near.values()}
    best = {s: min(near.values(), key=lambda e: table[(s, e)]) for s in near}
    text = "; ".join(f"{s}: " + ", ".join(f"{e} {table[(s, e)]:.3f}" for e in near.values()) for s in near)
    return [
        Claim("initial error (before calibration, E2)", "about 15.1 mm", f"{mean_of(frame, 'before_mean', eval_region='E2'):.2f} mm",
              abs(mean_of(frame, "before_mean", eval_region="E2") - 15.1) < 1.5,
              "the scenario's errors were scaled to 15.1 mm on one wrist draw; draws spread by about 0.6 mm"),
        Claim("robot repeatability (floor: joint noise only)", "about 0.1 mm", f"{mean_of(frame, 'floor_mean'):.3f} mm",
              abs(mean_of(frame, "floor_mean") - 0.1) < 0.03),
        Claim("better accuracy near the measurement region", "each E best with its own S",
              f"best E per S: {best}; mm: {text}", all(best[s] == near[s] for s in near)),
    ]


def figure(frame):
    return accuracy_figure(frame, "meas", hue="eval_region", xlabel="measurement region",
                           title="Accuracy after calibration by measurement region (fig. 6)")


EXPERIMENT = Experiment("fig06_regions", "Fig. 6: measurement region vs evaluation region", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
