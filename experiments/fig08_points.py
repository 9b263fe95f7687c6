"""Fig. 8: accuracy against the number of measurement points in S2, volume V3 (the paper adopts V3
as its standard after fig. 7; its list of variables names V2 for this sweep -- run
``--only fig08_points`` after editing VOLUME to compare)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, mean_of  # noqa: E402

POINTS = (10, 16, 24, 32, 40, 48, 56)
VOLUME = "V3"


def conditions(mode, repeats=1):
    return [CampaignCondition({"points": m}, campaign(mode, meas_volume=VOLUME, n_points=m, repeats=repeats))
            for m in POINTS]


def claims(frame):
    a40, a56 = mean_of(frame, points=40), mean_of(frame, points=56)
    gain = (a40 - a56) / a40
    return [Claim("little gain above 40 points", "insignificant variation above 40 points",
                  f"40 -> 56 points: {a40:.3f} -> {a56:.3f} mm ({100 * gain:.0f} % better); "
                  f"10 points: {mean_of(frame, points=10):.3f} mm", gain < 0.15)]


def figure(frame):
    return accuracy_figure(frame, "points", hue="eval_region", xlabel="measurement points",
                           title=f"Accuracy vs number of points, S2 {VOLUME} (fig. 8)", logy=True)


EXPERIMENT = Experiment("fig08_points", "Fig. 8: number of measurement points", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
