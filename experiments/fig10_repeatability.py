"""Fig. 10: accuracy against instrument repeatability R = 0 ... 0.5 mm (S2, V1, 32 points)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, increasing, mean_of  # noqa: E402


def conditions(mode):
    Rs = [0.0, 0.1, 0.2, 0.3, 0.5] if mode.quick else [round(0.05 * k, 2) for k in range(11)]
    return [CampaignCondition({"R": R}, campaign(mode, repeatability=R * 1e-3)) for R in Rs]


def claims(frame):
    Rs = sorted(frame.R.unique())
    accs = [mean_of(frame, R=R) for R in Rs]
    return [Claim("accuracy degrades with instrument repeatability", "grows with R (0-0.5 mm)",
                  ", ".join(f"R {R:g}: {a:.3f}" for R, a in zip(Rs, accs)) + " mm",
                  increasing(accs), "below R ~ 0.1 mm the joint noise (floor ~0.1 mm) dominates, so the first "
                  "steps are flat within the Monte Carlo spread")]


def figure(frame):
    return accuracy_figure(frame, "R", hue="eval_region", xlabel="instrument repeatability R, mm",
                           title="Accuracy vs instrument repeatability (fig. 10)")


EXPERIMENT = Experiment("fig10_repeatability", "Fig. 10: instrument repeatability", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
