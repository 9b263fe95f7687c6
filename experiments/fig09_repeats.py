"""Fig. 9: the number-of-points sweep of fig. 8 with 5 repeats per point (averaged), compared with
1 repeat."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402
from fig08_points import POINTS, VOLUME  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, mean_of  # noqa: E402


def conditions(mode):
    return [CampaignCondition({"points": m, "repeats_label": f"{r} repeat{'s' * (r > 1)}"},
                              campaign(mode, meas_volume=VOLUME, n_points=m, repeats=r))
            for r in (1, 5) for m in POINTS]


def claims(frame):
    gain = {m: 1 - mean_of(frame, points=m, repeats=5) / mean_of(frame, points=m, repeats=1) for m in POINTS}
    low = sum(gain[m] for m in POINTS if m <= 24) / sum(m <= 24 for m in POINTS)
    high = sum(gain[m] for m in POINTS if m > 24) / sum(m > 24 for m in POINTS)
    return [Claim("repeats help below ~24 points", "improvement expected up to 24 points with 5 repeats",
                  f"5 repeats vs 1: {100 * low:.0f} % better at <= 24 points, {100 * high:.0f} % above", low > high)]


def figure(frame):
    return accuracy_figure(frame, "points", hue="repeats_label", col="eval_region", xlabel="measurement points",
                           title="Accuracy vs points, 1 and 5 repeats (fig. 9)", logy=True)


EXPERIMENT = Experiment("fig09_repeats", "Fig. 9: measurement repeats", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
