"""S seeds as one program: pytrees stacked on a leading seed axis, and per-seed data.

Training S seeds at once (PreCo in ``train.py``, the probes in ``diagnostics/probe_training.py``)
vmaps one step over a leading seed axis of the params, optimizer state and rng. Each seed
keeps its own data; datasets of unequal length are padded to the longest, and every
random choice of a seed depends only on its key and its own episode count, never on the
padding or on the other seeds. So seed s trained beside others is seed s trained alone.

Shapes: ``S`` seeds, ``N`` episodes (``N_max`` after padding), ``T`` steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def stack(trees: Sequence[Any]) -> Any:
    """``[tree_0, ..., tree_{S-1}]`` -> one tree whose leaves are ``[S, ...]`` (host numpy)."""
    if not trees:
        raise ValueError("stack needs at least one tree")
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree: Any, i: int) -> Any:
    """Seed ``i``'s slice of a tree stacked by ``stack``."""
    return jax.tree.map(lambda x: x[i], tree)


def num_seeds(tree: Any) -> int:
    """The leading (seed) size shared by every leaf; ValueError if they disagree."""
    sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the seed axis: sizes {sorted(sizes)}")
    return sizes.pop()


class SeedData(NamedTuple):
    """Per-seed arrays padded to one length.

    ``arrays``: a tree of ``[S, N_max, ...]`` arrays (zeros past each seed's end);
    ``num_episodes``: ``[S]`` int32, the real count per seed.
    """

    arrays: Any
    num_episodes: np.ndarray


def pad_stack(per_seed: Sequence[Any]) -> SeedData:
    """Stacks per-seed trees of ``[N_s, ...]`` arrays, zero-padding each to ``max N_s``."""
    counts = []
    for tree in per_seed:
        sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(tree)}
        if len(sizes) != 1:
            raise ValueError(f"a seed's arrays disagree on the episode count: {sorted(sizes)}")
        counts.append(sizes.pop())
    n_max = max(counts)

    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.zeros((n_max - x.shape[0], *x.shape[1:]), x.dtype)])

    padded = [jax.tree.map(pad, tree) for tree in per_seed]
    return SeedData(stack(padded), np.asarray(counts, np.int32))


def episode_order(key: jax.Array, num_valid: jax.Array, num_max: int) -> jax.Array:
    """A random order of ``range(num_max)`` whose first ``num_valid`` entries are a
    permutation of ``range(num_valid)``; ``[num_max]`` int32.

    Each index draws its sort key from ``fold_in(key, index)``, so the valid prefix depends
    on ``key`` and ``num_valid`` only: padding a seed's data longer, or vmapping it beside
    other seeds, does not change its order. ``num_valid`` may be traced.
    """
    idx = jnp.arange(num_max, dtype=jnp.int32)
    bits = jax.vmap(lambda i: jax.random.bits(jax.random.fold_in(key, i), (), jnp.uint32))(idx)
    # Padding sorts last; argsort is stable, so equal keys keep index order.
    valid = idx < num_valid
    order = jnp.lexsort((idx, bits, ~valid))
    return order.astype(jnp.int32)
