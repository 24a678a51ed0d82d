"""Pieces the benchmark binaries share: incremental JSON results and train-step timing."""

from __future__ import annotations

import json
import os
import time


def write_json(path: str | None, obj) -> None:
    """Rewrites ``path`` (if given) after every row, so a run cut short keeps what it measured."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(obj, f, indent=1)


def time_train_steps(compiled, state, xs, us, warmup: int, repeats: int, steps: int):
    """Best of ``repeats`` runs of ``steps`` calls of ``compiled(state, xs, us)`` after
    ``warmup`` untimed ones; returns ``(steps_per_s, state, last_metrics)``."""
    import jax

    out = None
    for _ in range(warmup):
        state, out = compiled(state, xs, us)
    jax.block_until_ready(state)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            state, out = compiled(state, xs, us)
        jax.block_until_ready((state, out))
        best = min(best, time.perf_counter() - t0)
    return steps / best, state, out
