"""The Fig. 4 style figures of a passive run: median CE with bands, CDFs at marked
timesteps, P(baseline better) (``plot_fig4``) and accuracy (``plot_accuracy``), each written
as PNG together with a JSON of all plotted numbers. Input: ``evaluation.summarize``'s
summary.
"""

from __future__ import annotations

import os

import numpy as np

from preco_jax.diagnostics.evaluation import (
    COLORS,
    LABELS,
    P_BETTER,
    P_BETTER_DEFINITION,
    SHAPE_NAMES,
    chance_levels,
)
from preco_jax.io import write_json


def _chance_of(summary: dict) -> tuple[int, dict[str, float]]:
    c = len(summary.get("class_names", SHAPE_NAMES))
    return c, {**chance_levels(c), **summary.get("chance", {})}


def _mark(ax, markers):
    for t in markers["open"]:
        ax.axvline(t, color="k", lw=0.8, ls="-")
    for t in markers["closed"]:
        ax.axvline(t, color="k", lw=0.8, ls="--")


def _legend(ax, markers, **kw):
    """The axis' own entries plus one for each kind of phase marker it shows."""
    from matplotlib.lines import Line2D

    h, lab = ax.get_legend_handles_labels()
    for key, ls, text in (("open", "-", "hand fully open"), ("closed", "--", "hand fully closed")):
        if markers.get(key):
            h.append(Line2D([], [], color="k", lw=0.8, ls=ls))
            lab.append(text)
    ax.legend(h, lab, fontsize=8, **kw)


def plot_fig4(summary: dict, path: str, title: str = "") -> None:
    """Fig. 4: median CE with CI (top), CDFs at marked timesteps (middle), P(baseline
    better) (bottom), each with chance and the phase markers; ``title`` (e.g. "passive,
    size small, seed 0") heads the figure. Writes ``path`` (PNG) and ``path`` with
    ``.json`` of the numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    num_classes, chance = _chance_of(summary)
    cdf_t = sorted(summary["cdf"], key=int)
    fig = plt.figure(figsize=(10, 10))
    gs = fig.add_gridspec(3, max(1, len(cdf_t)), height_ratios=(1.3, 0.8, 1))
    ax = fig.add_subplot(gs[0, :])
    for k, m in models.items():
        med = np.asarray(m["ce"]["median"], float)
        t = np.arange(med.size)
        ax.plot(t, med, color=COLORS.get(k), label=LABELS.get(k, k))
        ax.fill_between(
            t,
            np.asarray(m["ce"]["lo"], float),
            np.asarray(m["ce"]["hi"], float),
            color=COLORS.get(k),
            alpha=0.25,
            lw=0,
        )
    ax.axhline(
        chance["ce"],
        color="gray",
        lw=1.2,
        ls=":",
        label=f"chance (ln {num_classes} = {chance['ce']:.3f})",
    )
    _mark(ax, markers)
    ax.set_ylim(bottom=0)
    ax.set_ylabel("shape CE (nats), median over episodes")
    ax.set_xlabel("timestep")
    _legend(ax, markers, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    for i, ts in enumerate(cdf_t):
        a = fig.add_subplot(gs[1, i])
        for k, c in summary["cdf"][ts].items():
            a.step(
                np.asarray(c["x"], float),
                np.asarray(c["F"], float),
                where="post",
                color=COLORS.get(k),
            )
        a.axvline(chance["ce"], color="gray", lw=1.2, ls=":")
        phase = summary["phase"][int(ts)]
        a.set_title(f"t={ts} ({phase})", fontsize=9)
        a.set_xscale("symlog", linthresh=1e-2)
        a.set_xlabel("CE (nats)", fontsize=8)
        a.tick_params(labelsize=7)
        if i == 0:
            a.set_ylabel("CDF over episodes")
    ax3 = fig.add_subplot(gs[2, :])
    for k, p in summary.get("prob_better", {}).items():
        pv = np.asarray(p["p"], float)
        t = np.arange(pv.size)
        ax3.plot(t, pv, color=COLORS.get(k), label=LABELS.get(k, k))
        ax3.fill_between(
            t,
            np.asarray(p["lo"], float),
            np.asarray(p["hi"], float),
            color=COLORS.get(k),
            alpha=0.25,
            lw=0,
        )
    ax3.axhline(0.5, color="gray", lw=1.2, ls=":", label="0.5: no difference")
    _mark(ax3, markers)
    ax3.set_ylim(0, 1)
    ax3.set_ylabel(P_BETTER)
    ax3.set_xlabel("timestep")
    ax3.set_title(
        "fraction of episodes where the baseline's CE is lower than the diagnostic's "
        "(ties count ½)",
        fontsize=9,
    )
    _legend(ax3, markers, ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    keys = ("phase", "markers", "cdf", "prob_better", "num_episodes", "class_names")
    write_json(
        os.path.splitext(path)[0] + ".json",
        {
            **{k: summary[k] for k in keys if k in summary},
            "title": title,
            "chance": chance,
            "prob_better_definition": P_BETTER_DEFINITION,
            "ce": {k: m["ce"] for k, m in models.items()},
        },
    )


def plot_accuracy(summary: dict, path: str, title: str = "") -> None:
    """Accuracy per timestep (all episodes, then split by shape) with chance ``1 / C``,
    median size and yaw errors; ``title`` heads the figure. Writes ``path`` (PNG) and its
    ``.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    num_classes, chance = _chance_of(summary)
    present = {s for m in models.values() for s in m["by_shape"]}
    shapes = [s for s in summary.get("class_names", SHAPE_NAMES) if s in present]
    shapes += sorted(present - set(shapes))
    n = 3 + len(shapes)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.2 * n + 0.6), sharex=True)
    for k, m in models.items():
        a = np.asarray(m["accuracy"]["mean"], float)
        t = np.arange(a.size)
        axes[0].plot(t, a, color=COLORS.get(k), label=LABELS.get(k, k))
        axes[0].fill_between(
            t,
            np.asarray(m["accuracy"]["lo"], float),
            np.asarray(m["accuracy"]["hi"], float),
            color=COLORS.get(k),
            alpha=0.2,
            lw=0,
        )
        axes[1].plot(t, np.asarray(m["size_se"]["median"], float), color=COLORS.get(k))
        axes[2].plot(t, np.asarray(m["yaw_se"]["median"], float), color=COLORS.get(k))
        for i, s in enumerate(shapes):
            if s in m["by_shape"]:
                axes[3 + i].plot(
                    t, np.asarray(m["by_shape"][s]["accuracy"], float), color=COLORS.get(k)
                )
    for i, a in enumerate([axes[0], *axes[3:]]):
        a.axhline(
            chance["accuracy"],
            color="gray",
            lw=1.2,
            ls=":",
            label=f"chance (1/{num_classes})" if i == 0 else None,
        )
        a.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("accuracy")
    axes[1].set_ylabel("size SE\n(median, std units)")
    axes[2].set_ylabel("yaw SE (median)")
    for i, s in enumerate(shapes):
        n_s = max(m["by_shape"].get(s, {}).get("num_episodes", 0) for m in models.values())
        axes[3 + i].set_ylabel(f"accuracy\n{s} (n={n_s})")
    for a in axes:
        _mark(a, markers)
    _legend(axes[0], markers, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    axes[-1].set_xlabel("timestep")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    write_json(
        os.path.splitext(path)[0] + ".json",
        {
            "phase": summary["phase"],
            "markers": markers,
            "title": title,
            "chance": chance,
            "class_names": shapes,
            "models": {
                k: {q: m[q] for q in ("accuracy", "size_se", "yaw_se", "by_shape")}
                for k, m in models.items()
            },
        },
    )
