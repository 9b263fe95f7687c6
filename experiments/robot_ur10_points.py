"""Beyond the paper: a UR10 (published standard DH table, three parallel axes, Hayati beta) with a
marker 60 mm off the last axis -- accuracy on held-out poses against the number of measured poses,
with the automatically reduced 27-parameter model, against the noise floor."""

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import Claim, Experiment, RobotCampaignCondition, mean_of  # noqa: E402

d = math.radians
UR10_DH = ((0, 0.1273, 0, d(90)), (0, 0, -0.612, 0), (0, 0, -0.5723, 0), (0, 0.163941, 0, d(90)),
           (0, 0.1157, 0, d(-90)), (0, 0.0922, 0, 0))
POINTS = (16, 24, 32, 48, 64)


def conditions(mode):
    return [RobotCampaignCondition({"robot": "ur10"}, UR10_DH, tool=(0.06, 0.0, 0.05), n_points=POINTS,
                                   trials=mode.n_trials)]


def claims(frame):
    a32, a64, fl = mean_of(frame, n_points=32), mean_of(frame, n_points=64), mean_of(frame, "floor_mean")
    return [Claim("UR10, marker off-axis: all identifiable parameters kept, accuracy near the floor",
                  "(not in the paper; FIGAROH keeps 24-25 of 27)",
                  f"{int(frame.n_params.iloc[0])} parameters; 32 poses {a32:.3f} mm, 64 poses {a64:.3f} mm, floor {fl:.3f} mm",
                  None)]


def figure(frame):
    return accuracy_figure(frame, "n_points", xlabel="measured poses", title="UR10: held-out accuracy vs poses")


EXPERIMENT = Experiment("robot_ur10_points", "Beyond the paper: UR10 held-out accuracy", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
