"""Figures from long-format result frames (seaborn). Functions return the figure; nothing is shown."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import seaborn as sns  # noqa: E402

__all__ = ["accuracy_figure", "held_out_figure"]


def accuracy_figure(frame, x: str, *, hue: str | None = None, col: str | None = None, metric: str = "after_mean",
                    floor: bool = True, title: str = "", xlabel: str | None = None, logy: bool = False,
                    cond: bool = False, order=None):
    """Mean and 90 % interval of ``metric`` over trials against ``x``, with the floor as a dashed line.

    Args:
        frame: a campaign frame (the one schema ``metric, value, unit``, errors in mm, and the columns named
            here).
        x, hue, col: columns for the x axis, colour and panels. metric: which metric to draw.
        floor: also draw ``floor_mean`` (joint noise only) in grey.
        cond: add the median scaled condition number on a second axis.
    """
    sns.set_theme(style="whitegrid", context="paper")
    d = frame[frame.metric == metric]
    cols = [None] if col is None else list(dict.fromkeys(d[col]))
    fig, axes = plt.subplots(1, len(cols), figsize=(4.2 * len(cols), 3.4), squeeze=False, sharey=True)
    for ax, c in zip(axes[0], cols):
        dd = d if c is None else d[d[col] == c]
        categorical = dd[x].dtype == object
        kw = dict(data=dd, x=x, y="value", hue=hue, ax=ax, errorbar=("pi", 90), marker="o")
        if order is not None:
            kw["hue_order"] = order
        sns.lineplot(**kw, sort=not categorical)
        if floor:
            f = frame[(frame.metric == "floor_mean")] if c is None else frame[(frame.metric == "floor_mean") & (frame[col] == c)]
            sns.lineplot(data=f, x=x, y="value", ax=ax, color="0.5", linestyle="--", errorbar=None,
                         label="floor (joint noise)", sort=not categorical)
        if cond:
            ax2 = ax.twinx()
            cd = dd.groupby(x, sort=False)["cond_scaled"].median()
            ax2.plot(list(cd.index), cd.values, color="k", marker="s", linestyle=":", label="cond (scaled)")
            ax2.set_yscale("log")
            ax2.set_ylabel("scaled condition number")
            ax2.grid(False)
        ax.set_xlabel(xlabel or x)
        ax.set_ylabel(f"{metric.replace('_', ' ')} error, mm")
        if logy:
            ax.set_yscale("log")
        if c is not None:
            ax.set_title(f"{col} = {c}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def held_out_figure(frame, models, title: str):
    """Real-data studies: held-out mean position error per model (bars, one per study / evaluated file)
    and against the number of training poses (the learning curve), from a
    :class:`~torchcal.reproduce.RealCalibrationCondition` frame (columns ``study, eval, model, n_train,
    metric, value``)."""
    sns.set_theme(style="whitegrid", context="paper")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    d = frame[(frame.metric == "position_mean_mm") & (frame["eval"] != "training")].copy()
    bars = d[d.study != "learning curve"].copy()
    bars["evaluated on"] = bars.study + ": " + bars["eval"].str.replace("/measurements_joint_configurations.csv", "")
    sns.barplot(data=bars, x="model", y="value", hue="evaluated on", ax=axes[0], order=list(models))
    axes[0].set_ylabel("held-out mean position error, mm")
    axes[0].legend(fontsize=6)
    lc = d[d.study == "learning curve"]
    sns.lineplot(data=lc, x="n_train", y="value", hue="model", marker="o", ax=axes[1])
    axes[1].set_xscale("log")
    axes[1].set_xlabel("training poses")
    axes[1].set_ylabel("held-out mean position error, mm")
    fig.suptitle(title)
    fig.tight_layout()
    return fig
