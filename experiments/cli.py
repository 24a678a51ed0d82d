"""What every binary shares: one-line errors, exit statuses, and machine-readable output.

Exit statuses: 0 finished (or ``--help`` shown); ``budget.EXIT_RERUN`` (75) stopped at ``--time_budget_s``,
rerun the same command to continue; 2 bad flags or arguments; 1 any other failure (bad
data, a corrupt checkpoint, a non-finite loss...). A failure prints one line, ``error:
...``, on stderr, never a traceback: the exceptions below are the project's way of saying
what is wrong with the input. Anything else is a bug and keeps its traceback.

    from experiments import cli

    def main(argv):
        ...  # parse flags into a config, call one library function, print

    if __name__ == "__main__":
        cli.run(main)
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable, Iterable
from typing import Any

from absl import app, flags

EXIT_ERROR = 1
EXIT_USAGE = 2


class UsageError(ValueError):
    """A flag or argument is wrong; the message says which and how to fix it."""


def _expected_errors() -> tuple[type[BaseException], ...]:
    # Read from the loaded modules: an exception cannot come from a module never imported,
    # and importing them here would start JAX and orbax for a run that never needed them.
    found = [
        getattr(sys.modules.get(module), name, None)
        for module, name in (
            ("preco_jax.training.checkpoint", "CheckpointError"),
            ("preco_jax.training.train", "NonFiniteError"),
        )
    ]
    return (ValueError, OSError, FloatingPointError, *(e for e in found if e is not None))


def fail(message: str, status: int = EXIT_ERROR) -> None:
    """Prints ``error: message`` (first line only) on stderr and exits with ``status``."""
    line = str(message).strip().splitlines()[0] if str(message).strip() else "failed"
    print(f"error: {line}", file=sys.stderr, flush=True)
    sys.exit(status)


_HELP_FLAGS = ("-h", "-?", "--help", "--helpshort", "--helpfull", "--helpxml")


# Flags an older command line used, and what says the same now.
_RENAMED = {
    "size": "--config=NAME",
    "preset": "--config=NAME",
    "deviation": "--config.PATH=VALUE",
    "override": "--config.PATH=VALUE",
}
_CONFIG_OVERRIDES: list[str] = []  # this process's --config.PATH=VALUE items, in order


def _take_config_overrides(argv: list[str], renamed: dict[str, str] | None = None) -> list[str]:
    """``argv`` without its ``--config.PATH=VALUE`` items, which go to ``_CONFIG_OVERRIDES``
    (absl cannot declare a flag per path of a config it has not chosen yet)."""
    rest, items = [], []
    for a in argv:
        name = a.lstrip("-")
        if a.startswith("-") and name.startswith("config."):
            path, sep, value = name[len("config.") :].partition("=")
            if not sep or not path:
                fail(f"{a}: expected --config.PATH=VALUE (see --help)", EXIT_USAGE)
            items.append(f"{path}={value}")
        else:
            rest.append(a)
    if items and "config" not in flags.FLAGS:
        fail(f"--config.{items[0]}: this binary takes no --config", EXIT_USAGE)
    hints = {**_RENAMED, **(renamed or {})}
    for a in rest[1:]:
        name = a.lstrip("-").split("=")[0]
        if a.startswith("-") and name in hints and name not in flags.FLAGS:
            fail(f"--{name} is now {hints[name]} (see --help)", EXIT_USAGE)
    _CONFIG_OVERRIDES[:] = items
    return rest


def _parse_flags(argv: list[str], renamed: dict[str, str] | None = None) -> list[str]:
    argv = _take_config_overrides(argv, renamed)
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        fail(f"{e} (see --help)", EXIT_USAGE)
        raise  # unreachable: fail exits
    except SystemExit as e:
        if e.code == 1 and any(a.split("=")[0] in _HELP_FLAGS for a in argv[1:]):
            sys.exit(0)  # absl exits 1 after printing the help a user asked for
        raise


def run(main: Callable[[list[str]], Any], renamed: dict[str, str] | None = None) -> None:
    """``absl.app.run(main)`` with the project's exit statuses and one-line errors;
    ``renamed``: ``{old flag: what says the same now}`` for this binary's retired flags."""

    def wrapped(argv):
        from absl import logging

        from preco_jax import budget

        logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint at INFO
        if len(argv) > 1:
            fail(f"unexpected arguments {' '.join(argv[1:])} (flags are --name=value)", EXIT_USAGE)
        try:
            main(argv)
        except budget.BudgetExceeded:
            print("time budget reached; rerun the same command to continue", flush=True)
            sys.exit(budget.EXIT_RERUN)
        except UsageError as e:
            fail(str(e), EXIT_USAGE)
        except _expected_errors() as e:
            fail(str(e))

    app.run(wrapped, flags_parser=functools.partial(_parse_flags, renamed=renamed))


def require(flag_value: Any, name: str) -> Any:
    """``flag_value`` unless it is unset; else a ``UsageError`` naming ``--name``."""
    if flag_value is None or flag_value == "":
        raise UsageError(f"--{name} is required")
    return flag_value


def input_file(path: str | None, name: str) -> str:
    """Checks that the file flag ``--name`` is set and names an existing file."""
    path = require(path, name)
    if not os.path.isfile(path):
        raise UsageError(f"--{name}={path}: no such file")
    return path


def emit_json(obj: Any, out: str | None) -> None:
    """Machine-readable results: to ``out`` (atomically) if given, else alone on stdout."""
    from preco_jax import io

    if out:
        io.write_json(out, obj)
        print(f"wrote {out}", flush=True)
    else:
        print(json.dumps(io.to_jsonable(obj), indent=1, sort_keys=True), flush=True)


def parse_seeds(text: str) -> list[int]:
    """``--seeds=0,1,2`` -> ``[0, 1, 2]``: distinct non-negative integers, else a
    ``UsageError`` naming the flag."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"--seeds must be distinct non-negative integers, got {text!r}")
    return seeds


# The flags every resumable binary shares, one meaning each. A binary's ``--help`` lists its
# key flags, which absl takes to be those its own module defines: disclaimed here, the flags
# these functions define count as the calling binary's.
flags.disclaim_key_flags()


def workdir_flag(help: str = "output directory (created; resumed if present)"):
    """``--workdir``: where the run writes and, rerun, resumes (required: ``require``)."""
    return flags.DEFINE_string("workdir", None, help)


def seeds_flag(help: str = "comma-separated seeds, e.g. 0,1,2"):
    """``--seeds``: a string that ``parse_seeds`` reads."""
    return flags.DEFINE_string("seeds", "0", help)


def time_budget_flag(unit: str = "chunk"):
    """``--time_budget_s``: stop after the ``unit`` (a chunk, an iteration, a checkpoint)
    that crosses this many seconds, with exit status 75 (rerun to continue); 0: no limit."""
    return flags.DEFINE_float(
        "time_budget_s",
        0.0,
        f"stop after the {unit} that crosses this many seconds (0: no "
        "limit); exit status 75, rerun the same command to continue",
        lower_bound=0.0,
    )


def config_flag(
    names: Iterable[str],
    default: str,
    help: str,
    example: str = "preco.num_overshoot_steps=48",
):
    """``--config=NAME``: one of a binary's named configs (its sizes or presets), changed
    field by field with ``--config.PATH=VALUE`` (repeatable; ``preco_jax/overrides.py``;
    ``example`` is one such ``PATH=VALUE`` of this binary's config), and ``--print_config``.
    ``resolve_config`` applies the overrides to the chosen config."""
    flags.DEFINE_bool(
        "print_config", False, "print every field of the resolved config (PATH = VALUE) and exit"
    )
    return flags.DEFINE_enum(
        "config",
        default,
        list(names),
        f"{help}; change any field with --config.PATH=VALUE (repeatable), e.g. --config.{example}",
    )


def resolve_size(sizes_module, name: str) -> tuple[Any, dict[str, Any]]:
    """``resolve_config`` of an experiment's size ``name`` (``sizes_module``: the
    experiment's ``sizes``, with ``get_size``, ``FIXED`` and ``resolve``, which checks the
    deviations)."""
    return resolve_config(
        sizes_module.get_size(name),
        sizes_module.FIXED,
        lambda changed: sizes_module.resolve(name, changed),
    )


def resolve_config(
    base: Any,
    fixed: dict[str, str] | None = None,
    check: Callable[[dict[str, Any]], Any] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """``base`` (the config ``--config`` named) with the command line's overrides applied,
    and the leaves they change (``{path: value}``, the run's deviations); a ``UsageError``
    naming the override for an unknown path, a path in ``fixed``, a bad value, or one that
    ``check(deviations)`` (the library's own resolver) refuses with a ValueError. With
    ``--print_config``: prints every leaf, marks the changed ones, and exits 0."""
    from preco_jax import overrides

    try:
        config = overrides.apply(base, _CONFIG_OVERRIDES, fixed)
    except overrides.ConfigError as e:
        raise UsageError(f"--config.{e}") from None
    changed = overrides.changed(base, config)
    if check is not None:
        try:
            check(changed)
        except ValueError as e:
            raise UsageError(f"--config: {str(e).splitlines()[0]}") from None
    if flags.FLAGS["print_config"].value:
        was = overrides.leaves(base)
        name = flags.FLAGS["config"].value
        for path, value in overrides.leaves(config).items():
            note = f"  # changed ({name}: {was[path]!r})" if path in changed else ""
            print(f"{path} = {value!r}{note}")
        sys.exit(0)
    return config, changed
