"""How many training seeds and evaluation episodes a strategy comparison needs (Fig. 5).

A strategy's Fig. 5 reward varies between its trained models (seeds) and, within a model,
between evaluation targets (episodes). With the rewards ``r [S, N]`` of S seeds on N
targets, the one-way random-effects model ``r_sn = mu + a_s + e_sn`` (``a_s`` the seed's
offset, variance ``between``; ``e_sn`` the episode's, variance ``within``) gives the
method-of-moments estimates

    within  = MSW = sum_sn (r_sn - rbar_s)^2 / (S (N - 1))
    between = max(0, (MSB - MSW) / N),   MSB = N sum_s (rbar_s - rbar)^2 / (S - 1),

and a strategy's mean over S seeds of E episodes each has variance
``between / S + within / (S E)``. A two-sided test at level ``alpha`` tells two strategies
apart by ``difference`` with probability ``power`` once

    (z_{1 - alpha/2} + z_{power}) * sqrt(V_a(S, E) + V_b(S, E)) <= |difference|

(normal approximation, the same S and E for both). ``seeds_needed`` is the smallest such S.
With three seeds the between-seed variance is itself uncertain by a factor of ten or more
(a chi-square with 2 degrees of freedom): read the answer as an order of magnitude.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np


class Components(NamedTuple):
    """Variance components of one strategy's rewards (module docstring)."""

    mean: float
    between: float  # variance of the seeds' offsets
    within: float  # variance of the episodes around their seed's mean
    num_seeds: int
    num_episodes: int  # per seed


def components(rewards: np.ndarray) -> Components:
    """The components of ``rewards [S, N]`` (S >= 2 seeds, N >= 2 episodes each, finite)."""
    r = np.asarray(rewards, np.float64)
    if r.ndim != 2 or r.shape[0] < 2 or r.shape[1] < 2:
        raise ValueError(f"components needs rewards [S >= 2, N >= 2], got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("components needs finite rewards (drop unstable episodes' seeds first)")
    s, n = r.shape
    seed_means = r.mean(1)
    msw = float(((r - seed_means[:, None]) ** 2).sum() / (s * (n - 1)))
    msb = float(n * ((seed_means - seed_means.mean()) ** 2).sum() / (s - 1))
    return Components(float(r.mean()), max(0.0, (msb - msw) / n), msw, s, n)


def from_seed_means(seed_means: Sequence[float], episodes: int) -> Components:
    """Components from each seed's mean reward over ``episodes`` episodes alone: the spread
    of those means (between + within / episodes) is all counted as ``between``, so the
    seeds needed at that episode count are exact and at more episodes an upper bound."""
    m = np.asarray(seed_means, np.float64)
    if m.ndim != 1 or m.size < 2 or not np.all(np.isfinite(m)):
        raise ValueError(f"from_seed_means needs >= 2 finite seed means, got {list(m)}")
    return Components(float(m.mean()), float(m.var(ddof=1)), 0.0, int(m.size), int(episodes))


def variance_of_mean(c: Components, seeds: int, episodes: int) -> float:
    """Variance of the strategy's mean reward over ``seeds`` seeds of ``episodes`` episodes."""
    return c.between / seeds + c.within / (seeds * episodes)


def seeds_needed(
    a: Components,
    b: Components,
    difference: float,
    episodes: int,
    alpha: float = 0.05,
    power: float = 0.8,
    max_seeds: int = 10_000,
) -> int | None:
    """The fewest seeds per strategy (at ``episodes`` each) that tell ``a`` from ``b`` by
    ``difference`` (module docstring); None if more than ``max_seeds`` would be needed."""
    if not 0 < alpha < 1 or not 0 < power < 1:
        raise ValueError(f"alpha and power must lie in (0, 1), got {alpha}, {power}")
    if difference == 0:
        return None
    z = statistics.NormalDist().inv_cdf(1 - alpha / 2) + statistics.NormalDist().inv_cdf(power)
    # V(S) = (between_a + between_b + (within_a + within_b) / E) / S: solve for S directly.
    per_seed = a.between + b.between + (a.within + b.within) / episodes
    s = int(np.ceil(per_seed * (z / difference) ** 2))
    s = max(s, 2)  # a spread over seeds needs two of them
    return s if s <= max_seeds else None


def table(
    comps: dict[str, Components],
    reference: str,
    episodes: Sequence[int],
    alpha: float = 0.05,
    power: float = 0.8,
) -> dict:
    """Seeds needed to tell ``reference`` from each other strategy by their observed mean
    difference, at each episode count: ``{name: {"difference", "seeds": [S or None per
    entry of episodes]}}``."""
    ref = comps[reference]
    out = {}
    for name, c in comps.items():
        if name == reference:
            continue
        d = ref.mean - c.mean
        out[name] = {
            "difference": d,
            "seeds": [seeds_needed(ref, c, d, int(e), alpha, power) for e in episodes],
        }
    return out
