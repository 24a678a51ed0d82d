"""Per-timestep evaluation of probes on held-out episodes and the Fig. 4 style figures.

Notation: ``losses [N, T]`` holds one probe's loss for each of N test episodes at each of
T timesteps. Statistics (paper Fig. 4):

  median_ci      per t, the median over episodes with a percentile-bootstrap band
                 (episodes resampled with replacement, ``num_boot`` times).
  prob_better    per t, P(baseline loss < diagnostic loss) = (1/N) sum_n 1[b_nt < d_nt],
                 comparing the two probes episode by episode (both see the same episodes),
                 with a bootstrap band over episodes.
  ecdf           the empirical CDF of losses at chosen timesteps.

Phases index ``preco_jax.collection.policies.PHASES``; ``phase_markers`` gives the centres of the
runs of the modal phase that are fully ``open`` (solid lines) and fully ``closed`` (dashed).
Every figure is written as PNG together with a JSON of all plotted numbers.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from preco_jax.collection.policies import PHASES

COLORS = {"mlp": "#6ccc80", "randlstm": "#e9c040", "lstm": "#d02e33", "diagnostic": "#2115a0"}
LABELS = {
    "mlp": "MLP (sensors)",
    "randlstm": "RandLSTM (sensors)",
    "lstm": "LSTM (sensors)",
    "diagnostic": "Diagnostic (PreCo states)",
}
BASELINES = ("mlp", "lstm", "randlstm")


def bootstrap_ci(
    samples: np.ndarray,
    stat: Callable[..., np.ndarray] = np.median,
    num_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile bootstrap of ``stat`` over axis 0.

    Args:
      samples: ``[N, ...]`` (e.g. ``[N, T]`` losses); ``stat(x, axis=0)`` reduces axis 0.
    Returns:
      ``(estimate, lo, hi)``, each ``samples.shape[1:]``.
    """
    x = np.asarray(samples, np.float64)
    if x.shape[0] < 1:
        raise ValueError("bootstrap_ci: no samples")
    idx = np.random.default_rng(seed).integers(0, x.shape[0], (num_boot, x.shape[0]))
    boots = np.stack([stat(x[i], axis=0) for i in idx])
    a = (1.0 - level) / 2
    return stat(x, axis=0), np.quantile(boots, a, axis=0), np.quantile(boots, 1 - a, axis=0)


def median_ci(losses: np.ndarray, num_boot: int = 1000, seed: int = 0):
    """Median over episodes per timestep with a 95% bootstrap band: ``[N, T]`` -> 3 x ``[T]``."""
    return bootstrap_ci(losses, np.median, num_boot, 0.95, seed)


def prob_better(baseline: np.ndarray, diagnostic: np.ndarray) -> np.ndarray:
    """Per timestep, the fraction of episodes where the baseline's loss is strictly lower.

    Args: ``baseline``, ``diagnostic``: ``[N, T]`` on the same episodes. Returns ``[T]``.
    """
    b, d = np.asarray(baseline), np.asarray(diagnostic)
    if b.shape != d.shape:
        raise ValueError(f"prob_better: shapes differ, {b.shape} vs {d.shape}")
    return np.mean(b < d, axis=0)


def prob_better_ci(baseline, diagnostic, num_boot: int = 1000, seed: int = 0):
    """``prob_better`` with a 95% bootstrap band over episodes: 3 x ``[T]``."""
    wins = (np.asarray(baseline) < np.asarray(diagnostic)).astype(np.float64)
    return bootstrap_ci(wins, np.mean, num_boot, 0.95, seed)


def ecdf(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF of ``values [N]``: sorted values and ``(i + 1) / N``."""
    v = np.sort(np.asarray(values, np.float64))
    return v, np.arange(1, v.size + 1) / v.size


def modal_phase(phase: np.ndarray) -> np.ndarray:
    """The most common phase index over episodes at each timestep: ``[N, T]`` -> ``[T]``."""
    p = np.asarray(phase, np.int64)
    counts = np.stack([(p == k).sum(0) for k in range(len(PHASES))])
    return np.argmax(counts, 0)


def phase_markers(modal: np.ndarray) -> dict[str, list[int]]:
    """Centres of the contiguous runs of modal phase ``open`` and ``closed``."""
    out: dict[str, list[int]] = {"open": [], "closed": []}
    t, n = 0, len(modal)
    while t < n:
        e = t
        while e + 1 < n and modal[e + 1] == modal[t]:
            e += 1
        name = PHASES[int(modal[t])]
        if name in out:
            out[name].append((t + e) // 2)
        t = e + 1
    return out


def _py(x):
    a = np.asarray(x, np.float64)
    return [None if not np.isfinite(v) else float(v) for v in a.ravel()] if a.ndim else float(a)


def summarize(
    results: Mapping[str, Mapping[str, np.ndarray]],
    shape_class: np.ndarray,
    phase: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
    class_names: Sequence[str] = ("box", "cylinder", "ellipsoid"),
) -> dict:
    """All plotted numbers. ``results[kind]`` holds ``[N, T]`` arrays ``ce, correct, size_se,
    yaw_se`` of probe ``kind`` on the test episodes; ``shape_class [N]``, ``phase [N, T]``.
    """
    modal = modal_phase(phase)
    markers = phase_markers(modal)
    out = {
        "num_episodes": int(np.asarray(shape_class).shape[0]),
        "phase": [PHASES[int(k)] for k in modal],
        "markers": markers,
        "models": {},
    }
    for kind, r in results.items():
        m = {}
        for key in ("ce", "size_se", "yaw_se"):
            med, lo, hi = median_ci(r[key], num_boot, seed)
            m[key] = {"median": _py(med), "lo": _py(lo), "hi": _py(hi)}
        acc, alo, ahi = bootstrap_ci(r["correct"], np.mean, num_boot, 0.95, seed)
        m["accuracy"] = {"mean": _py(acc), "lo": _py(alo), "hi": _py(ahi)}
        m["by_shape"] = {}
        for c, name in enumerate(class_names):
            sel = np.asarray(shape_class) == c
            if sel.any():
                m["by_shape"][name] = {
                    "num_episodes": int(sel.sum()),
                    "ce_median": _py(np.median(r["ce"][sel], 0)),
                    "accuracy": _py(np.mean(r["correct"][sel], 0)),
                }
        out["models"][kind] = m
    if "diagnostic" in results:
        out["prob_better"] = {}
        for kind in BASELINES:
            if kind in results:
                p, lo, hi = prob_better_ci(
                    results[kind]["ce"], results["diagnostic"]["ce"], num_boot, seed
                )
                out["prob_better"][kind] = {"p": _py(p), "lo": _py(lo), "hi": _py(hi)}
    out["open_exact"] = open_episode_summary(results, phase, num_boot, seed)
    cdf_t = sorted(markers["open"][:3] + markers["closed"][:2])
    out["cdf"] = {
        str(t): {
            k: dict(zip(("x", "F"), map(_py, ecdf(r["ce"][:, t])), strict=True))
            for k, r in results.items()
        }
        for t in cdf_t
    }
    return out


def open_phase_summary(summary: dict) -> dict:
    """Headline numbers over the timesteps whose modal phase is ``open`` after the first
    grasp (the open run before any contact carries no shape information for anyone):
    each model's mean of the per-timestep median CE and mean accuracy, and for each
    baseline the fraction of those timesteps where the diagnostic's CI lies entirely below
    (above) the baseline's, and the mean P(baseline better)."""
    phase = np.array(summary["phase"])
    first_grasp = int(np.argmax(phase != "open")) if np.any(phase != "open") else len(phase)
    is_open = (phase == "open") & (np.arange(len(phase)) >= first_grasp)
    models = summary["models"]
    out = {"num_open_timesteps": int(is_open.sum()), "mean_median_ce": {}}
    if not is_open.any():
        return out
    for k, m in models.items():
        out["mean_median_ce"][k] = float(np.mean(np.asarray(m["ce"]["median"], float)[is_open]))
        out.setdefault("mean_accuracy", {})[k] = float(
            np.mean(np.asarray(m["accuracy"]["mean"], float)[is_open])
        )
    if "diagnostic" in models:
        d = models["diagnostic"]["ce"]
        dlo, dhi = (np.asarray(d[k], float)[is_open] for k in ("lo", "hi"))
        for k in BASELINES:
            if k in models:
                b = models[k]["ce"]
                blo, bhi = (np.asarray(b[q], float)[is_open] for q in ("lo", "hi"))
                out.setdefault("diag_ci_below", {})[k] = float(np.mean(dhi < blo))
                out.setdefault("diag_ci_above", {})[k] = float(np.mean(dlo > bhi))
                out.setdefault("mean_prob_better", {})[k] = float(
                    np.mean(np.asarray(summary["prob_better"][k]["p"], float)[is_open])
                )
    return out


def open_after_grasp_mask(phase: np.ndarray) -> np.ndarray:
    """``[N, T]`` bool: steps where that episode's own phase is ``open`` after its first
    non-open step (the exact, per-episode version of the modal-phase headline window)."""
    p = np.asarray(phase)
    open_k = PHASES.index("open")
    not_open = p != open_k
    first = np.where(not_open.any(1), np.argmax(not_open, 1), p.shape[1])
    return (p == open_k) & (np.arange(p.shape[1])[None] >= first[:, None])


def open_episode_summary(
    results: Mapping[str, Mapping[str, np.ndarray]],
    phase: np.ndarray,
    num_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """Headline from each episode's own open-after-grasp steps (``open_after_grasp_mask``).

    Per model, each test episode's mean CE over its masked steps; reported as the median
    over episodes with a 95% bootstrap band, and for each baseline P(its episode mean <
    the diagnostic's), episode by episode, with a band. Episodes without such a step are
    left out; ``num_episodes`` counts the ones used."""
    mask = open_after_grasp_mask(phase)
    has = mask.any(1)
    out = {"num_episodes": int(has.sum()), "num_steps": int(mask.sum()), "median_ce": {}}
    if not has.any():
        return out
    m = mask[has].astype(np.float64)
    per_ep = {
        k: (np.asarray(r["ce"], np.float64)[has] * m).sum(1) / m.sum(1) for k, r in results.items()
    }
    for k, v in per_ep.items():
        med, lo, hi = bootstrap_ci(v, np.median, num_boot, 0.95, seed)
        out["median_ce"][k] = {"median": float(med), "lo": float(lo), "hi": float(hi)}
    if "diagnostic" in per_ep:
        for k in BASELINES:
            if k in per_ep:
                p, lo, hi = prob_better_ci(per_ep[k][:, None], per_ep["diagnostic"][:, None],
                                           num_boot, seed)  # fmt: skip
                out.setdefault("prob_better", {})[k] = {
                    "p": float(p[0]), "lo": float(lo[0]), "hi": float(hi[0])
                }  # fmt: skip
    return out


def _mark(ax, markers):
    for t in markers["open"]:
        ax.axvline(t, color="k", lw=0.8, ls="-")
    for t in markers["closed"]:
        ax.axvline(t, color="k", lw=0.8, ls="--")


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def plot_fig4(summary: dict, path: str, title: str = "") -> None:
    """Fig. 4: median CE with CI (top), CDFs at marked timesteps (middle), P(baseline
    better) (bottom). Writes ``path`` (PNG) and ``path`` with ``.json`` of the numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    cdf_t = sorted(summary["cdf"], key=int)
    fig = plt.figure(figsize=(10, 9))
    gs = fig.add_gridspec(3, max(1, len(cdf_t)))
    ax = fig.add_subplot(gs[0, :])
    for k, m in models.items():
        med = np.asarray(m["ce"]["median"], float)
        t = np.arange(med.size)
        ax.plot(t, med, color=COLORS.get(k), label=LABELS.get(k, k))
        ax.fill_between(t, np.asarray(m["ce"]["lo"], float), np.asarray(m["ce"]["hi"], float),
                        color=COLORS.get(k), alpha=0.25, lw=0)  # fmt: skip
    _mark(ax, markers)
    ax.set_ylabel("shape CE (nats), median")
    ax.set_xlabel("timestep")
    ax.legend(fontsize=8, ncol=4, loc="upper center")
    ax.set_title(title)
    for i, ts in enumerate(cdf_t):
        a = fig.add_subplot(gs[1, i])
        for k, c in summary["cdf"][ts].items():
            a.step(np.asarray(c["x"], float), np.asarray(c["F"], float), where="post",
                   color=COLORS.get(k))  # fmt: skip
        phase = summary["phase"][int(ts)]
        a.set_title(f"t={ts} ({phase})", fontsize=9)
        a.set_xscale("symlog", linthresh=1e-2)
        a.set_xlabel("CE", fontsize=8)
        if i == 0:
            a.set_ylabel("CDF")
    ax3 = fig.add_subplot(gs[2, :])
    for k, p in summary.get("prob_better", {}).items():
        pv = np.asarray(p["p"], float)
        t = np.arange(pv.size)
        ax3.plot(t, pv, color=COLORS.get(k), label=LABELS.get(k, k))
        ax3.fill_between(t, np.asarray(p["lo"], float), np.asarray(p["hi"], float),
                         color=COLORS.get(k), alpha=0.25, lw=0)  # fmt: skip
    ax3.axhline(0.5, color="gray", lw=0.5)
    _mark(ax3, markers)
    ax3.set_ylim(0, 1)
    ax3.set_ylabel("P(baseline CE < diagnostic CE)")
    ax3.set_xlabel("timestep")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    keys = ("phase", "markers", "cdf", "prob_better", "num_episodes")
    _write_json(
        os.path.splitext(path)[0] + ".json",
        {**{k: summary[k] for k in keys if k in summary},
         "ce": {k: m["ce"] for k, m in models.items()}},
    )  # fmt: skip


def plot_accuracy(summary: dict, path: str, title: str = "") -> None:
    """Accuracy per timestep (all episodes, then split by shape), median size and yaw
    errors; writes ``path`` (PNG) and its ``.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models, markers = summary["models"], summary["markers"]
    shapes = sorted({s for m in models.values() for s in m["by_shape"]})
    fig, axes = plt.subplots(3 + len(shapes), 1, figsize=(10, 2.2 * (3 + len(shapes))), sharex=True)
    for k, m in models.items():
        a = np.asarray(m["accuracy"]["mean"], float)
        t = np.arange(a.size)
        axes[0].plot(t, a, color=COLORS.get(k), label=LABELS.get(k, k))
        axes[0].fill_between(t, np.asarray(m["accuracy"]["lo"], float),
                             np.asarray(m["accuracy"]["hi"], float), color=COLORS.get(k), alpha=0.2, lw=0)  # fmt: skip
        axes[1].plot(t, np.asarray(m["size_se"]["median"], float), color=COLORS.get(k))
        axes[2].plot(t, np.asarray(m["yaw_se"]["median"], float), color=COLORS.get(k))
        for i, s in enumerate(shapes):
            if s in m["by_shape"]:
                axes[3 + i].plot(
                    t, np.asarray(m["by_shape"][s]["accuracy"], float), color=COLORS.get(k)
                )
    axes[0].set_ylabel("accuracy")
    axes[0].legend(fontsize=8, ncol=4)
    axes[0].set_title(title)
    axes[1].set_ylabel("size SE\n(median, std units)")
    axes[2].set_ylabel("yaw SE (median)")
    for i, s in enumerate(shapes):
        axes[3 + i].set_ylabel(f"accuracy\n{s}")
    for a in axes:
        _mark(a, markers)
    axes[-1].set_xlabel("timestep")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    _write_json(
        os.path.splitext(path)[0] + ".json",
        {"phase": summary["phase"], "markers": markers,
         "models": {k: {q: m[q] for q in ("accuracy", "size_se", "yaw_se", "by_shape")}
                    for k, m in models.items()}},
    )  # fmt: skip
