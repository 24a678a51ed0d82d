"""Confidence intervals and paired comparisons of episode rewards over seeds and targets.

Notation: a strategy's rewards are ``R [S, N]``: S training seeds (one model each) by N
evaluation targets, every model facing the same N targets, NaN where an episode was
dropped (unstable simulation). All intervals are 95% percentile bootstraps with a fixed
bootstrap seed, so a result is reproducible.

  mean_ci          the mean over pooled episodes, episodes resampled: the spread that the
                   choice of targets alone causes.
  hierarchical_ci  two-level resampling: draw S seeds with replacement, then within each
                   drawn seed its episodes with replacement; the statistic is the mean of
                   all drawn episodes. It adds the spread over training runs, so it is the
                   interval a claim about a *strategy* (not one trained model) rests on.
                   With one seed it is the episode interval (up to Monte Carlo error).
  prob_better      P(A better than B) = mean over seed pairs (a, b) and targets n kept by
                   both of 1[R_a,n > R_b,n] + 1/2 1[R_a,n = R_b,n]. Targets are paired (same
                   target, two models), ties count one half, so a strategy against itself
                   scores exactly 1/2. Band: targets resampled.
  compare          how two intervals lie: ``above``, ``below`` or ``overlap``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from preco_jax.diagnostics.evaluation import bootstrap_ci

NAN_CI = (float("nan"),) * 3


def kept_mean(x: np.ndarray) -> float:
    """The mean of the finite entries of ``x``; NaN when there are none."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def mean_ci(x: np.ndarray, num_boot: int, seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi) of ``x [M]`` (NaN entries left out), episodes resampled; NaN when
    nothing is left."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return NAN_CI
    est, lo, hi = bootstrap_ci(x, np.mean, num_boot, 0.95, seed)
    return float(est), float(lo), float(hi)


def hierarchical_ci(
    groups: Sequence[np.ndarray], num_boot: int, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(pooled mean, lo, hi) resampling groups (seeds), then members (episodes) within each.

    Args:
      groups: S arrays ``[n_s]`` of finite values, each non-empty (a seed whose episodes
        were all dropped has nothing to resample and must be left out by the caller).
    Returns:
      The mean of all values (seeds weighted by their kept episodes, the same estimate as
      ``mean_ci`` of the pooled values) and the percentile interval of the two-level draws.
    """
    groups = [np.asarray(g, np.float64) for g in groups]
    if not groups:
        return NAN_CI
    if any(g.ndim != 1 or g.size == 0 or not np.all(np.isfinite(g)) for g in groups):
        raise ValueError("hierarchical_ci: every group must be a non-empty 1-D finite array")
    s = len(groups)
    sizes = np.array([g.size for g in groups])
    n_max = int(sizes.max())
    padded = np.zeros((s, n_max))
    for i, g in enumerate(groups):
        padded[i, : g.size] = g
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, s, (num_boot, s))  # [B, S] drawn seeds
    n = sizes[pick]  # [B, S] episodes of each drawn seed
    # Episodes within each drawn seed: floor(u * n_s) is uniform over 0..n_s-1; a padded
    # array lets seeds of different sizes share one draw, the mask drops the padding.
    idx = np.floor(rng.random((num_boot, s, n_max)) * n[..., None]).astype(np.int64)
    vals = padded[pick[..., None], idx]  # [B, S, n_max]
    mask = np.arange(n_max) < n[..., None]
    boots = (vals * mask).sum((1, 2)) / mask.sum((1, 2))
    a = (1.0 - level) / 2
    est = float(np.concatenate(groups).mean())
    return est, float(np.quantile(boots, a)), float(np.quantile(boots, 1 - a))


def prob_better(
    a: np.ndarray, b: np.ndarray, num_boot: int, seed: int = 0
) -> tuple[float, float, float, int]:
    """P(A's episode reward > B's) on paired targets, ties one half, with a band.

    Args:
      a: ``[Sa, N]`` rewards of A's seeds; b: ``[Sb, N]`` of B's, on the same N targets
        (NaN: dropped; a pair counts only where both are finite).
    Returns:
      (p, lo, hi, number of (seed, seed, target) pairs compared); NaN and 0 when none.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"prob_better: need [Sa, N] and [Sb, N], got {a.shape} and {b.shape}")
    ra, rb = a[:, None, :], b[None, :, :]  # [Sa, Sb, N]
    both = np.isfinite(ra) & np.isfinite(rb)
    score = np.where(both, (ra > rb) + 0.5 * (ra == rb), 0.0)
    wins, count = score.sum((0, 1)), both.sum((0, 1))  # [N] per target
    total = int(count.sum())
    if total == 0:
        return float("nan"), float("nan"), float("nan"), 0
    idx = np.random.default_rng(seed).integers(0, wins.size, (num_boot, wins.size))
    cnt = count[idx].sum(1)
    boots = wins[idx].sum(1)[cnt > 0] / cnt[cnt > 0]
    p = float(wins.sum() / total)
    return p, float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975)), total


def compare(ci_a: Sequence[float], ci_b: Sequence[float]) -> str:
    """``above`` when interval ``(lo, hi)`` a lies entirely above b, ``below`` for the
    mirror image, else ``overlap`` (also when either is missing or NaN)."""
    vals = [*ci_a, *ci_b]
    if any(v is None or not np.isfinite(v) for v in vals):
        return "overlap"
    (a_lo, a_hi), (b_lo, b_hi) = ci_a, ci_b
    if a_lo > b_hi:
        return "above"
    if a_hi < b_lo:
        return "below"
    return "overlap"


def fmt_ci(mean, lo, hi, digits: int = 2) -> str:
    """``"m [lo, hi]"``, or ``n/a`` when the mean is missing."""
    if mean is None or not np.isfinite(mean):
        return "n/a"
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
