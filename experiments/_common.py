"""Small helpers shared by the experiment scripts (not an experiment itself)."""

from torchcal.scenario import CampaignConfig

MODELS = ("27", "pruned", "27-dpz3")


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
