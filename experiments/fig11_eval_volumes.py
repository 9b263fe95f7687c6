"""Fig. 11: accuracy against evaluation volume (EV1-EV4, E2's centre) after measuring in the large
S2 V1 box."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import campaign, main  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, increasing, standard_scenario  # noqa: E402


def conditions(mode):
    ev = standard_scenario().evaluation_volumes
    return [CampaignCondition({"meas": "S2V1"}, campaign(mode, eval_regions=tuple(sorted(ev, key=ev.get))))]


def claims(frame):
    ev = standard_scenario().evaluation_volumes
    order = sorted(ev, key=ev.get)
    d = frame[frame.metric == "after_mean"].groupby("eval_region").value.mean()
    accs = [float(d[r]) for r in order]
    return [Claim("smaller evaluation volume, better accuracy", "accuracy improves as the evaluation volume shrinks",
                  ", ".join(f"{r} (x{ev[r]:g}): {a:.3f}" for r, a in zip(order, accs)) + " mm",
                  increasing(accs))]


def figure(frame):
    return accuracy_figure(frame, "eval_region", xlabel="evaluation volume", title="Accuracy vs evaluation volume (fig. 11)")


EXPERIMENT = Experiment("fig11_eval_volumes", "Fig. 11: evaluation volume", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
