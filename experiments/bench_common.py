"""Pieces the benchmark binaries share: progress on stderr, incremental JSON results,
compile and train-step timing, and device memory.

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


def positive_ints(values: list[str], name: str) -> list[int]:
    """A list flag's entries as ints >= 1; a usage error naming ``--name`` otherwise."""
    from experiments import cli

    try:
        out = [int(v) for v in values]
    except ValueError:
        raise cli.UsageError(f"--{name}={','.join(values)}: expected integers") from None
    if not out or min(out) < 1:
        raise cli.UsageError(f"--{name}={','.join(values)}: expected integers >= 1")
    return out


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


def compile_timed(fn, *args):
    """``(fn.lower(*args).compile(), seconds)``: the compiled program and its trace +
    compile time."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_chunks(compiled, state, data, warmup: int, calls: int):
    """``calls`` calls of ``compiled(state, data) -> (state, metrics)`` after ``warmup``
    untimed ones, the state fed back each time and synchronised once at the end; returns
    ``(seconds, state, last_metrics)``."""
    import jax

    out = None
    for _ in range(warmup):
        state, out = compiled(state, data)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(calls):
        state, out = compiled(state, data)
    jax.block_until_ready((state, out))
    return time.perf_counter() - t0, state, out


_MIB = 2.0**20


def device_memory_mib(device) -> dict[str, float | None]:
    """``peak_mib``: the most device memory the process has held so far (cumulative: never
    reset, so it only grows from row to row); ``in_use_mib``: held now. Both ``None`` where
    the backend keeps no statistics (CPU)."""
    try:
        stats = device.memory_stats()
    except Exception:  # backends without the statistics raise or return None
        stats = None
    stats = stats or {}
    peak, in_use = stats.get("peak_bytes_in_use"), stats.get("bytes_in_use")
    return {"peak_mib": None if peak is None else peak / _MIB,
            "in_use_mib": None if in_use is None else in_use / _MIB}  # fmt: skip


def program_mib(compiled) -> float | None:
    """XLA's estimate of one compiled program's device memory: arguments + outputs +
    temporaries - aliased (donated) buffers, in MiB; ``None`` if the backend gives none."""
    try:
        m = compiled.memory_analysis()
    except Exception:
        return None
    if m is None:
        return None
    total = (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
             - m.alias_size_in_bytes)  # fmt: skip
    return total / _MIB
