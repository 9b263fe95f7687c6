"""Fig. 7: accuracy against measurement volume V1-V4 in S2 (32 points), with the condition number."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, increasing, standard_scenario  # noqa: E402


def conditions(mode):
    vols = standard_scenario().measurement_volumes
    order = sorted(vols, key=vols.get)  # smallest box first
    return [CampaignCondition({"volume": v, "edge_factor": vols[v]}, campaign(mode, meas_volume=v)) for v in order]


def claims(frame):
    by = frame[frame.metric == "after_mean"].groupby("edge_factor").agg(acc=("value", "mean"),
                                                                        cond=("cond_scaled", "median"))
    accs = by.acc.tolist()
    return [Claim("small measurement volumes hurt", "accuracy degrades and cond grows as the volume shrinks",
                  ", ".join(f"edge x{f:g}: {a:.3f} mm (cond {c:.0f})" for f, a, c in zip(by.index, by.acc, by.cond)),
                  increasing(accs[::-1]))]


def figure(frame):
    return accuracy_figure(frame, "edge_factor", hue="eval_region", cond=True, xlabel="edge factor of the S2 box",
                           title="Accuracy vs measurement volume (fig. 7)")


EXPERIMENT = Experiment("fig07_volumes", "Fig. 7: measurement volume", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
