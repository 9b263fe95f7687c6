"""Optimal experiment design on the simulated PUMA (issue 14): which K of 500 candidate poses (uniform
inside the S2 box, reached by the pose policy) to measure. Each criterion of
:func:`torchcal.design.select_poses` (D, O4, condition number, predicted error at the E2 test poses)
against random subsets of the same candidates; every design is measured over Monte Carlo trials
(scenario joint noise, R = 0.05 mm, the scenario's true errors), identified (27 parameters, batched
LM) and scored on 64 held-out poses on the E2 box (mean over poses; mean and worst case over trials)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main  # noqa: E402

from torchcal.reproduce import DesignCondition  # noqa: E402
from torchcal.reproduce import Claim, Experiment  # noqa: E402

CRITERIA = ("d", "o4", "cond", "test")


def conditions(mode):
    ks = (15, 30, 60) if mode.quick else (15, 20, 30, 45, 60)
    trials = mode.n_trials if mode.trials is not None else (10 if mode.quick else 50)
    n_random = 5 if mode.quick else 20
    return [DesignCondition({"experiment": "design_puma"}, "puma", ks=ks, criteria=CRITERIA, n_random=n_random,
                            trials=trials, n_candidates=500, region="S2", eval_region="E2", eval_points=64)]


def _table(frame):
    d = frame[frame.metric == "mean_mm"]
    # per design: mean over trials and worst trial; random: averaged over its subsets
    per = d.groupby(["k", "design", "rep"]).value.agg(["mean", "max"]).reset_index()
    return per.groupby(["k", "design"]).agg(mean=("mean", "mean"), worst=("max", "mean"),
                                            mean_sd=("mean", "std")).reset_index()


def claims(frame):
    t = _table(frame)
    out = []
    ks = sorted(t.k.unique())
    for k in (ks[0], ks[-1]):
        r = t[(t.k == k) & (t.design == "random")].iloc[0]
        best = t[(t.k == k) & (t.design != "random")].sort_values("mean").iloc[0]
        d = t[(t.k == k) & (t.design == "d")].iloc[0]
        out.append(Claim(
            f"PUMA, K = {k} of 500 candidates: designed vs random poses (held-out E2 mean error)",
            "(issue 14: designed poses should beat random ones)",
            f"D {d['mean']:.4f} mm (worst trial {d['worst']:.4f}), best criterion {best.design} {best['mean']:.4f}; "
            f"random {r['mean']:.4f} +- {r.mean_sd:.4f} (worst trial {r['worst']:.4f}) mm: D "
            f"{100 * (1 - d['mean'] / r['mean']):.0f} % lower in the mean, "
            f"{100 * (1 - d['worst'] / r['worst']):.0f} % in the worst case",
            bool(d["mean"] < r["mean"] and d["worst"] < r["worst"]),
            "mean over trials of the held-out mean error; random averaged over its subsets"))
    return out


def figure(frame):
    import matplotlib.pyplot as plt
    import seaborn as sns

    sns.set_theme(style="whitegrid", context="paper")
    t = _table(frame)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, col, lab in ((axes[0], "mean", "mean over trials"), (axes[1], "worst", "worst trial")):
        sns.lineplot(data=t, x="k", y=col, hue="design", marker="o", ax=ax)
        ax.set_xlabel("selected poses K (of 500)")
        ax.set_ylabel(f"held-out E2 mean error, mm ({lab})")
    fig.suptitle("PUMA: designed vs random pose selection")
    fig.tight_layout()
    return fig


EXPERIMENT = Experiment("design_puma", "Optimal pose selection on the simulated PUMA", conditions, figure, claims,
                        notes="Criteria are maximised on the jac-scaled nominal Jacobian blocks of the candidates; "
                              "greedy then Fedorov exchange (torchcal.design). O1 ranks like D at fixed K and is "
                              "left out.")

if __name__ == "__main__":
    main(EXPERIMENT)
