"""Figs. 12-14: the optimised model against the non-optimised 27-parameter one, against the number
of points, evaluated in E1, E2, E3 -- for both readings of eq. 25.

The paper's optimised model is 26 parameters: one SVD pruning step on its plan (``pruned1``; the
removed parameter is named). Next to it: pruning until the scaled condition number is below 100
(``pruned``) and the paper's named removal (27 - dpz3). On the V3 box (the paper's standard after
fig. 7) and on the large V1 box."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import MODELS, campaign, main  # noqa: E402
from fig08_points import POINTS, VOLUME  # noqa: E402

from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import CampaignCondition, Claim, Experiment, mean_of  # noqa: E402

ALL = ("27", "pruned1") + tuple(m for m in MODELS if m != "27")


def conditions(mode):
    out = [CampaignCondition({"points": m, "volume": VOLUME}, campaign(mode, meas_volume=VOLUME, n_points=m, models=ALL),
                             eq25=e) for e in ("z", "y") for m in POINTS]
    out += [CampaignCondition({"points": m, "volume": "V1"}, campaign(mode, meas_volume="V1", n_points=m,
                                                                      models=("27", "pruned1")), eq25=e)
            for e in ("z", "y") for m in POINTS]
    return out


def _removed(d):
    """The parameter(s) one pruning step removed, per plan (27 minus the pruned1 model's)."""
    full = set(d[d.model == "27"].model_params.iloc[0].split())
    gone = {p for ps in d[d.model == "pruned1"].model_params.unique() for p in full - set(ps.split())}
    return sorted(gone)


def claims(frame):
    out = []
    for e in ("z", "y"):
        parts, better = [], []
        for vol in (VOLUME, "V1"):
            d = frame[(frame.eq25 == e) & (frame.volume == vol)]
            a27, a26 = mean_of(d, model="27"), mean_of(d, model="pruned1")
            parts.append(f"{vol}: 27 {a27:.3f}, 26 {a26:.3f} mm (removed {', '.join(_removed(d))})")
            better.append(a26 < a27)
        out.append(Claim(f"optimised 26-parameter model (one SVD step) beats 27 (eq25 {e})",
                         "26 better than 27 in E1-E3", "; ".join(parts) + " -- mean over points and E1-E3",
                         all(better), "one step removes the weakest direction's largest parameter; it helps only "
                         "when that parameter is (nearly) redundant -- with 'y' it is dpz5, exactly dependent on dpzt"))
        d = frame[(frame.eq25 == e) & (frame.volume == VOLUME)]
        a27, ap, a26 = (mean_of(d, model=m) for m in MODELS)
        kept = sorted(d[d.model == "pruned"].n_params.unique().tolist())
        out.append(Claim(f"pruned to cond < 100 and 27 - dpz3 against 27 ({VOLUME}, eq25 {e})", "26 better than 27",
                         f"27 {a27:.3f}, pruned ({kept} params) {ap:.3f}, 27-dpz3 {a26:.3f} mm",
                         ap < a27, "pruning removes parameters whose true errors are not zero; it helps only when "
                         "what it removes is (nearly) redundant" if ap >= a27 else ""))
    return out


def figure(frame):
    d = frame[(frame.eq25 == "z") & (frame.volume == VOLUME)]
    return accuracy_figure(d, "points", hue="model", col="eval_region", xlabel="measurement points", logy=True,
                           order=list(ALL), title=f"Optimised vs non-optimised model, {VOLUME}, eq. 25 'z' (figs. 12-14)")


EXPERIMENT = Experiment("fig12_14_optimized", "Figs. 12-14: optimised vs non-optimised model", conditions, figure, claims)

if __name__ == "__main__":
    main(EXPERIMENT)
