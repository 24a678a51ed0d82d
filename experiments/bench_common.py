"""Pieces the benchmark binaries share: progress on stderr, incremental JSON results and
train-step timing.

A benchmark's JSON result goes to ``--out`` (rewritten after every row, so a run cut short
keeps what it measured) or, without ``--out``, alone on stdout at the end
(``cli.emit_json``); progress lines and tables go to stderr so stdout stays parseable.
"""

from __future__ import annotations

import sys
import time


def log(*args, **kwargs) -> None:
    """``print`` to stderr (flushed): human-readable progress, never mixed into the JSON."""
    kwargs.pop("flush", None)
    print(*args, file=sys.stderr, flush=True, **kwargs)


def preset(name: str, **overrides):
    """``config.get_preset``; a bad name or value is a usage error (exit 2)."""
    from experiments import cli
    from preco_jax.config import ConfigError, get_preset

    try:
        return get_preset(name, **overrides)
    except ConfigError as e:
        raise cli.UsageError(str(e)) from None


def write_json(path: str | None, obj) -> None:
    """Rewrites ``path`` (if given) atomically after every row."""
    if path:
        from preco_jax import io

        io.write_json(path, obj)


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
