"""Small helpers shared by the experiment scripts (not an experiment itself)."""

from torchcal.scenario import CampaignConfig

MODELS = ("27", "pruned", "27-dpz3")


def standard_error(values) -> float:
    """Standard error of the mean of a pandas Series (inf with fewer than two values)."""
    return float(values.std(ddof=1) / len(values) ** 0.5) if len(values) > 1 else float("inf")


def paired_gain(frame, model, base, **where):
    """``(gain mm, its standard error)``: the paired per-trial held-out gain (``after_mean``) of ``model`` over
    ``base`` among the rows with the given column values."""
    rows = frame[frame.metric == "after_mean"]
    for k, v in where.items():
        rows = rows[rows[k] == v]
    diff = rows.pivot_table(index="trial", columns="model", values="value")
    diff = diff[base] - diff[model]
    return float(diff.mean()), standard_error(diff)


def campaign(mode, **kw):
    kw.setdefault("models", ("27",))
    return CampaignConfig(trials=mode.n_trials, **kw)


def main(experiment):
    import argparse

    from torchcal.reproduce import Mode, run_experiments

    ap = argparse.ArgumentParser(description=experiment.title)
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--out", default="results")
    a = ap.parse_args()
    run_experiments([experiment], a.out, mode=Mode(quick=not a.full))
