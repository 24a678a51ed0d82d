"""Active collection and the comparison of collection strategies (paper Sections 5.2, 6.3).

    python -m experiments.active --config=small --workdir=runs/active_small
    python -m experiments.active --config=paper --strategy=axent --seeds=0,1,2 \
        --workdir=runs/active_paper --time_budget_s=3600
    python -m experiments.active --config=small --config.planner.horizon=16 --workdir=runs/h16

For each strategy and seed, actors collect episodes (IndNoise, CorNoise, or MPC on the
current model for max entropy, AxEnt, or max fingertip pressure, AxTask) and a learner
trains a PreCo from the shared buffer, in ``WORKDIR/<strategy>/seed_<s>/``
(``preco_jax/active/run.py`` says what each holds). Every strategy of a size spends the
same environment steps and learner steps. Then, unless ``--nocompare``, every finished
run in WORKDIR is evaluated by MPC on fingertip pressure on the same held-out targets
(``experiments/compare_strategies.py``). Rerunning the same command skips finished runs and
resumes an interrupted one. Exit status 0 when finished, 75 when ``--time_budget_s`` was
reached (rerun to continue), 2 for bad flags, 1 for other failures.
"""

from __future__ import annotations

from absl import flags

from experiments import cli
from preco_jax.active.names import SIZE_NAMES, STRATEGIES

_CONFIG = cli.config_flag(
    SIZE_NAMES,
    "small",
    "experiment size (preco_jax/active/sizes.py)",
    example="planner.horizon=20",
)
_WORKDIR = cli.workdir_flag()
_STRATEGY = flags.DEFINE_list("strategy", list(STRATEGIES), "strategies to run, in order")
_SEEDS = cli.seeds_flag()
_COMPARE = flags.DEFINE_bool("compare", True, "evaluate every finished run in --workdir at the end")
_BUDGET = cli.time_budget_flag("iteration")


def main(argv) -> None:
    del argv
    from preco_jax.active import sizes

    name = _CONFIG.value
    _, deviations = cli.resolve_size(sizes, name)
    workdir = cli.require(_WORKDIR.value, "workdir")
    bad = [s for s in _STRATEGY.value if s not in STRATEGIES]
    if bad or not _STRATEGY.value:
        raise cli.UsageError(
            f"--strategy: unknown {', '.join(bad) or '(none given)'}; "
            f"choose from {', '.join(STRATEGIES)}"
        )
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # the behaviours' GIFs
    from preco_jax import budget
    from preco_jax.active import experiment

    seeds = cli.parse_seeds(_SEEDS.value)
    log = lambda m: print(m, flush=True)  # noqa: E731
    deadline = budget.Deadline.after(_BUDGET.value)
    strategies = tuple(_STRATEGY.value)
    experiment.run_all(name, workdir, strategies, seeds, log, deadline, deviations=deviations)
    if _COMPARE.value:
        experiment.compare(name, workdir, log, deviations)


if __name__ == "__main__":
    cli.run(main)
