"""Measurement as a library: one best-of-N timer that keeps compile time apart, device
memory, and the benchmark binaries' table.

Every benchmark times the same way: ``warmup`` untimed calls, the first of them timed apart
(it compiles, for a function not yet compiled); then ``repeats`` timed calls, each
synchronised (``jax.block_until_ready`` on its output), and the best stands for the speed:
the least disturbed by the host.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

_MIB = 2.0**20


class Timing(NamedTuple):
    """Seconds of one measured call: ``first_s`` (compile included where it happened; None
    without warm-up calls), ``times_s`` (each timed repeat)."""

    first_s: float | None
    times_s: tuple[float, ...]

    @property
    def best_s(self) -> float:
        return min(self.times_s)

    @property
    def median_s(self) -> float:
        t = sorted(self.times_s)
        return 0.5 * (t[(len(t) - 1) // 2] + t[len(t) // 2])


def _block(out: Any) -> Any:
    import jax

    return jax.block_until_ready(out)


def time_calls(
    call: Callable[[], Any],
    repeats: int,
    warmup: int = 1,
    sync: Callable[[Any], Any] = _block,
    setup: Callable[[], Any] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> Timing:
    """Times ``call()`` (module docstring): ``warmup`` calls before the timed ones, the
    first of them timed apart; ``sync(out)`` waits for a call's work to finish;
    ``setup()``, if given, runs (and is synchronised) untimed before everything."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"time_calls needs repeats >= 1 and warmup >= 0, got {repeats}, {warmup}")
    if setup is not None:
        sync(setup())
    first = None
    for i in range(warmup):
        t0 = clock()
        sync(call())
        if i == 0:
            first = clock() - t0
    times = []
    for _ in range(repeats):
        t0 = clock()
        sync(call())
        times.append(clock() - t0)
    return Timing(first, tuple(times))


def compile_timed(fn, *args) -> tuple[Any, float]:
    """``(fn.lower(*args).compile(), seconds)``: a jitted function's program and its
    trace + compile time."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def device_memory_mib(device) -> dict[str, float | None]:
    """``peak_mib``: the most device memory the process has held so far (never reset, so it
    only grows from row to row); ``in_use_mib``: held now. Both ``None`` where the backend
    keeps no statistics (CPU)."""
    try:
        stats = device.memory_stats()
    except Exception:  # backends without the statistics raise or return None
        stats = None
    stats = stats or {}
    peak, in_use = stats.get("peak_bytes_in_use"), stats.get("bytes_in_use")
    return {
        "peak_mib": None if peak is None else peak / _MIB,
        "in_use_mib": None if in_use is None else in_use / _MIB,
    }


def program_mib(compiled) -> float | None:
    """XLA's estimate of one compiled program's device memory: arguments + outputs +
    temporaries - aliased (donated) buffers, in MiB; ``None`` if the backend gives none."""
    try:
        m = compiled.memory_analysis()
    except Exception:
        return None
    if m is None:
        return None
    total = (
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )
    return total / _MIB


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
    return str(v)


def markdown_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """The rows as a markdown table; ``columns``: ``(key, header)`` pairs; a missing or
    None value shows as ``-``, floats to 3 significant digits (thousands separated above
    100)."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    rule = "|" + "|".join(" --- " for _ in columns) + "|"
    body = ["| " + " | ".join(_cell(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])
