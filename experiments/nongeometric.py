"""Non-geometric errors (issue 8): a PUMA with the scenario's geometric errors plus joint
compliance and gear harmonics (10 % of the initial error), calibrated with (a) geometry only,
(b) geometry + physical terms, (c) geometry + a learned residual (MLP), (d) all -- accuracy on the
held-out E2 poses against the number of measured points in S2, with the floor."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import main, paired_gain  # noqa: E402

from torchcal.campaign import NONGEOMETRIC_MODELS  # noqa: E402
from torchcal.plotting import accuracy_figure  # noqa: E402
from torchcal.reproduce import Claim, Experiment, NonGeometricCondition, mean_of  # noqa: E402


def conditions(mode):
    points = (32, 56) if mode.quick else (16, 32, 56, 100)
    return [NonGeometricCondition({"experiment": "nongeometric"}, n_points=points,
                                  trials=5 if mode.quick and mode.trials is None else min(mode.n_trials, 30))]


MODELS = NONGEOMETRIC_MODELS + ("hybrid",)


def _pays(frame, model, n_points):
    """(gain mm, its standard error): the paired per-trial held-out gain of ``model`` over geometry alone."""
    return paired_gain(frame, model, "geometry", n_points=n_points)


def claims(frame):
    top = int(frame.n_points.max())
    acc = {m: mean_of(frame, model=m, n_points=top) for m in MODELS}
    fit = {m: mean_of(frame, "fit_residual_mean", model=m, n_points=top) for m in MODELS}
    low = int(frame.n_points.min())
    acc_low = {m: mean_of(frame, model=m, n_points=low) for m in MODELS}
    text = "; ".join(f"{m}: {acc[m]:.3f} (fit {fit[m]:.3f})" for m in MODELS)
    kept = frame[(frame.model == "hybrid") & (frame.metric == "after_mean")].groupby("n_points").kept.agg(
        lambda k: ", ".join(f"{v} x{c}" for v, c in k.value_counts().items())) if "kept" in frame else None
    return [
        Claim(f"physical terms recover the non-geometric part ({top} points)", "(beyond the paper: ~10 % of the error)",
              f"held-out mean error mm -- {text}; floor {mean_of(frame, 'floor_mean'):.3f}",
              acc["geometry+physical"] < acc["geometry"]),
        Claim(f"a learned residual on top of the geometry pays on held-out poses ({top} points)",
              "Landgraf et al. (CASE 2021): geometry + a neural network beats geometry alone on a real UR10",
              f"held out {acc['geometry']:.3f} -> {acc['geometry+learned']:.3f} mm ({top} points; gain "
              f"{_pays(frame, 'geometry+learned', top)[0]:.3f} +- {_pays(frame, 'geometry+learned', top)[1]:.3f}), "
              f"{acc_low['geometry']:.3f} -> {acc_low['geometry+learned']:.3f} mm ({low} points); fit "
              f"{fit['geometry']:.3f} -> {fit['geometry+learned']:.3f} mm",
              _pays(frame, "geometry+learned", top)[0] > 2 * _pays(frame, "geometry+learned", top)[1],
              "a gain counts when it exceeds 2 standard errors of the paired per-trial differences; "
              "on a few dozen simulated points the per-trial MLP (fixed weight decay, no selection) learns the "
              "measured box and the noise: it lowers the fit residual, not the held-out error. On the real UR10 "
              "(real_ur10_hybrid) the selected hybrid does pay: 0.444 -> 0.347 mm held out, C -> B 1.339 -> 0.497 mm"),
        Claim(f"the cross-validated hybrid (generic terms + learned, each kept only where CV shows a gain) "
              f"beats geometry on held-out poses", "Landgraf et al. (CASE 2021): a hybrid beats geometry alone",
              f"{low} points: geometry {acc_low['geometry']:.3f}, hybrid {acc_low['hybrid']:.3f}; {top} points: geometry "
              f"{acc['geometry']:.3f}, hybrid {acc['hybrid']:.3f} (gain {_pays(frame, 'hybrid', top)[0]:.3f} +- "
              f"{_pays(frame, 'hybrid', top)[1]:.3f}), the PUMA's own terms {acc['geometry+physical']:.3f} mm"
              + (f"; kept per trial: {'; '.join(f'{n}: {v}' for n, v in kept.items())}" if kept is not None else ""),
              _pays(frame, "hybrid", top)[0] > 2 * _pays(frame, "hybrid", top)[1]
              and _pays(frame, "hybrid", low)[0] > -2 * _pays(frame, "hybrid", low)[1],
              "the generic gravity regressors recover most of the PUMA's compliance; a learned term is kept in the "
              "trials where CV sees it pay; the true model structure (the PUMA's terms) stays best"),
    ]


def figure(frame):
    return accuracy_figure(frame, "n_points", hue="model", order=list(MODELS), xlabel="measured points",
                           title="Non-geometric errors: held-out E2", logy=True)


EXPERIMENT = Experiment("nongeometric", "Non-geometric errors and learned residuals", conditions, figure, claims,
                        notes="Compliance of joints 2, 3, 5 and harmonics of joints 1-3 in the true robot; the "
                              "learned residual is a small MLP per trial fitted by Adam with weight decay 1e-3, "
                              "alternating with the LM (3 rounds); hybrid is torchcal.learned's cross-validated "
                              "selection, per trial.")

if __name__ == "__main__":
    main(EXPERIMENT)
