"""The comparison of collection strategies alone (paper Section 6.3, Fig. 5; Section 6.4).

    python -m experiments.compare_strategies --config=small --workdir=runs/active_small

Evaluates every finished run of ``experiments.active`` in ``--workdir``
(``<strategy>/seed_<s>/``) by MPC on max fingertip pressure, with no added noise, on the
same held-out targets, beside the scripted grasp on those targets; then plans max entropy,
min entropy and max fingertip with the first AxEnt model. Writes
``WORKDIR/comparison/report.html`` (and report.md, comparison.json, behaviours.json, the
figures). ``experiments.active`` runs this at its end unless ``--nocompare``. Exit status
0 done, 2 bad flags, 1 other failures (no finished run, runs of different budgets).
"""

from __future__ import annotations

import os

from experiments import cli
from preco_jax.active.names import SIZE_NAMES

_CONFIG = cli.config_flag(
    SIZE_NAMES,
    "small",
    "the size the runs were made at, with their --config.PATH=VALUE",
    example="eval_planner.horizon=20",
)
_WORKDIR = cli.workdir_flag("the experiments.active workdir")


def main(argv) -> None:
    del argv
    from preco_jax.active import sizes

    name = _CONFIG.value
    _, deviations = cli.resolve_size(sizes, name)
    workdir = cli.require(_WORKDIR.value, "workdir")
    if not os.path.isdir(workdir):
        raise cli.UsageError(f"--workdir={workdir}: no such folder")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from preco_jax.active import experiment

    experiment.compare(name, workdir, lambda m: print(m, flush=True), deviations)


if __name__ == "__main__":
    cli.run(main)
