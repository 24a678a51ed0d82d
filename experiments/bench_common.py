"""Pieces the benchmark binaries share: progress on stderr, incremental JSON results, flag
checks, and the train-step loops (timed by ``preco_jax/benchmarking.py``, which also
measures compile time and device memory).

A benchmark's JSON result goes to ``--out`` (rewritten after every row, so a run cut short
keeps what it measured) or, without ``--out``, alone on stdout at the end
(``cli.emit_json``); progress lines and tables go to stderr so stdout stays parseable.
"""

from __future__ import annotations

import sys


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


class _Fed:
    """``step(state, *args) -> (state, out)`` called ``n`` times at a go, the state fed back."""

    def __init__(self, step, state, *args):
        self.step, self.args, self.state, self.out = step, args, state, None

    def __call__(self, n: int = 1):
        for _ in range(n):
            self.state, self.out = self.step(self.state, *self.args)
        return self.state, self.out


def time_train_steps(compiled, state, xs, us, warmup: int, repeats: int, steps: int):
    """Best of ``repeats`` runs of ``steps`` calls of ``compiled(state, xs, us)`` after
    ``warmup`` untimed ones; returns ``(steps_per_s, state, last_metrics)``."""
    from preco_jax import benchmarking

    fed = _Fed(compiled, state, xs, us)
    t = benchmarking.time_calls(lambda: fed(steps), repeats, warmup=0, setup=lambda: fed(warmup))
    return steps / t.best_s, fed.state, fed.out


def time_chunks(compiled, state, data, warmup: int, calls: int):
    """``calls`` calls of ``compiled(state, data) -> (state, metrics)`` after ``warmup``
    untimed ones, the state fed back each time and synchronised once at the end; returns
    ``(seconds, state, last_metrics)``."""
    from preco_jax import benchmarking

    fed = _Fed(compiled, state, data)
    t = benchmarking.time_calls(lambda: fed(calls), 1, warmup=0, setup=lambda: fed(warmup))
    return t.best_s, fed.state, fed.out
