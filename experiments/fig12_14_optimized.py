"""Figs. 12-14: the optimised (pruned by the SVD rule) against the non-optimised 27-parameter
model, and the paper's 26-parameter model (27 minus dpz3), against the number of points,
evaluated in E1, E2, E3 -- for both readings of eq. 25."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import MODELS, campaign, main  # noqa: E402
from fig08_points import POINTS, VOLUME  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, mean_of  # noqa: E402


def conditions(mode):
    return [CampaignCondition({"points": m}, campaign(mode, meas_volume=VOLUME, n_points=m, models=MODELS), eq25=e)
            for e in ("z", "y") for m in POINTS]


def claims(frame):
    out = []
    for e in ("z", "y"):
        d = frame[frame.eq25 == e]
        a27, ap, a26 = (mean_of(d, model=m) for m in MODELS)
        kept = d[d.model == "pruned"].n_params.unique().tolist()
        out.append(Claim(f"optimised model beats 27 parameters (eq25 {e})", "26 better than 27 in E1-E3",
                         f"mean over points and E: 27 {a27:.3f}, pruned ({kept} params) {ap:.3f}, 27-dpz3 {a26:.3f} mm",
                         ap < a27, "pruning removes parameters whose true errors are not zero; it helps only when "
                         "what it removes is (nearly) redundant" if ap >= a27 else ""))
    return out


def figure(frame):
    d = frame[frame.eq25 == "z"]
    return accuracy_figure(d, "points", hue="model", col="eval_region", xlabel="measurement points", logy=True,
                           order=list(MODELS), title="Optimised vs non-optimised model, eq. 25 'z' (figs. 12-14)")


EXPERIMENT = Experiment("fig12_14_optimized", "Figs. 12-14: optimised vs non-optimised model", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
