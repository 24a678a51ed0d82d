"""Figures of ``calibration``: reliability curves, PIT histograms, coverage and NLL against
the horizon, and predicted bands against the truth. Inputs are ``calibration.tables`` (one
entry per sensor group, ``"all"`` last) and the bands of ``calibration.report``; ``goal`` is
``(level index in the coverage arrays, level, (low, high))``, e.g. ``(1, 0.9, (0.85, 0.95))``."""

from __future__ import annotations

import math

import numpy as np

from preco_jax.training import model_eval


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid(plt, n: int, size=(3.2, 2.6)):
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(size[0] * cols, size[1] * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, axes.flat


def _save(plt, fig, path: str, tight: bool = True) -> None:
    if tight:  # tight_layout measures every tick label: seconds for the many-panel figure
        fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_reliability(tab: dict, horizons, nominal: np.ndarray, goal, path: str) -> None:
    """Observed against ``nominal [R]`` central-interval coverage, one panel per group, one
    line per horizon of ``horizons``; the goal range at the goal level."""
    plt = _plt()
    fig, axes = _grid(plt, len(tab))
    for ax, (g, t) in zip(axes, tab.items(), strict=False):
        ax.plot([0, 1], [0, 1], color="gray", lw=1, ls=":")
        ax.plot([goal[1]] * 2, goal[2], color="green", lw=4, alpha=0.4)
        for k in horizons:
            ax.plot(nominal, t["reliability"][k - 1], marker=".", ms=3, label=f"k={k}")
        ax.set_title(f"{g} ({t['dims']} dims)", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
    axes[0].set_xlabel("nominal coverage")
    axes[0].set_ylabel("observed coverage")
    axes[0].legend(fontsize=6)
    _save(plt, fig, path)


def plot_pit(tab: dict, h: int, path: str) -> None:
    """PIT histograms per group at horizons 1 and ``h`` (density: 1 = calibrated)."""
    plt = _plt()
    fig, axes = _grid(plt, len(tab))
    bins = tab["all"]["pit_hist"].shape[-1]
    edges = np.linspace(0, 1, bins + 1)
    for ax, (g, t) in zip(axes, tab.items(), strict=False):
        for k in sorted({1, h}):
            counts = t["pit_hist"][k - 1]
            density = counts / max(counts.sum(), 1) * bins
            ax.stairs(density, edges, label=f"k={k}")
        ax.axhline(1.0, color="gray", lw=1, ls=":")
        ax.set_title(f"{g} ({t['dims']} dims)", fontsize=9)
    axes[0].set_xlabel("PIT = F(truth)")
    axes[0].set_ylabel("density")
    axes[0].legend(fontsize=6)
    _save(plt, fig, path)


def plot_coverage(tab: dict, h: int, goal, path: str) -> None:
    """90% coverage against the horizon per group (goal band shaded), and NLL against the
    horizon for all sensors: PreCo, persistence, marginal Gaussian."""
    plt = _plt()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.6))
    ks = np.arange(1, h + 1)
    li, level, (lo, hi) = goal
    ax.axhspan(lo, hi, color="green", alpha=0.12, label=f"goal {lo:.0%}-{hi:.0%}")
    for g, t in tab.items():
        ax.plot(ks, t["coverage"]["model"][li], lw=2.2 if g == "all" else 1, label=g)
    ax.set_xlabel("horizon k (steps after the last observation)")
    ax.set_ylabel(f"coverage of the {level:.0%} interval")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=6, ncol=2)
    for method, style in (("model", "o-"), ("persistence", "s--"), ("marginal", "^--")):
        bx.plot(ks, tab["all"]["nll"][method], style, ms=2, label=method.replace("model", "PreCo"))
    bx.set_xlabel("horizon k")
    bx.set_ylabel("test NLL (nats/dim), all sensors")
    bx.legend(fontsize=7)
    _save(plt, fig, path)


def figure_sensors(cases: list[dict], names: tuple[str, ...], scale: np.ndarray, per_group: int):
    """Per group, the ``per_group`` sensors whose truth varies most over the cases' windows
    (in units of the training std ``scale [D]``)."""
    truth = np.concatenate([c["truth"] for c in cases]) / scale
    spread = truth.std(0)
    groups = [model_eval.sensor_group(n) for n in names]
    picked = []
    for g in dict.fromkeys(groups):
        dims = [i for i, gi in enumerate(groups) if gi == g]
        picked += sorted(dims, key=lambda i: -spread[i])[:per_group]
    return picked


def plot_bands(cases: list[dict], qs, names, scale, per_group: int, path: str) -> None:
    """Predicted 5-95% and 25-75% bands and the median against the truth, one column per
    case (a start time), one row per sensor of ``figure_sensors``."""
    plt = _plt()
    if not cases:
        fig, ax = plt.subplots(figsize=(6, 1.5))
        ax.text(0.5, 0.5, "no start leaves a full horizon", ha="center", va="center")
        ax.set_axis_off()
        return _save(plt, fig, path)
    dims = figure_sensors(cases, names, scale, per_group)
    qi = {q: i for i, q in enumerate(qs)}
    fig, axes = plt.subplots(
        len(dims),
        len(cases),
        figsize=(4.2 * len(cases), 1.5 * len(dims)),
        squeeze=False,
        sharex=True,
    )
    for j, c in enumerate(cases):
        q = c["quantiles"]
        ks = np.arange(1, q.shape[1] + 1)
        for i, d in enumerate(dims):
            ax = axes[i, j]
            ax.fill_between(
                ks,
                q[qi[0.05], :, d],
                q[qi[0.95], :, d],
                alpha=0.25,
                color="C0",
                lw=0,
                label="5-95%",
            )
            ax.fill_between(
                ks,
                q[qi[0.25], :, d],
                q[qi[0.75], :, d],
                alpha=0.45,
                color="C0",
                lw=0,
                label="25-75%",
            )
            ax.plot(ks, q[qi[0.5], :, d], color="C0", lw=1, label="median")
            ax.plot(ks, c["truth"][:, d], "k.", ms=2, label="actual")
            ax.tick_params(labelsize=6)
            if j == 0:
                ax.set_ylabel(names[d], fontsize=6)
        contact = "in contact" if c["contact"] else "no contact"
        axes[0, j].set_title(f"episode {c['episode']}, from t={c['start']} ({contact})", fontsize=8)
        axes[-1, j].set_xlabel("horizon k (open loop)", fontsize=7)
    axes[0, 0].legend(fontsize=5, loc="upper left")
    fig.subplots_adjust(
        left=0.1,
        right=0.98,
        top=1 - 0.35 / fig.get_figheight(),
        bottom=0.45 / fig.get_figheight(),
        hspace=0.3,
        wspace=0.2,
    )
    _save(plt, fig, path, tight=False)
