"""The turntable orientation experiment (paper Section 7, Fig. 10), end to end.

    python -m experiments.shadow --config=small --workdir=runs/shadow_small
    python -m experiments.shadow --config=paper --workdir=runs/shadow --seeds=0,1,2
    python -m experiments.shadow --config=paper --workdir=runs/shadow_k10 \
        --config.preco.num_overshoot_steps=10   # an ablation, named in the report

Collects the rig's grasps, trains PreCo (the paper's ``shadow`` preset), then probes the
turntable angle from the frozen PreCo states, from the sensors (MLP) and with an LSTM on
the sensors; writes per-seed ``fig10.png``, ``metrics.json`` and ``report.md``
(``preco_jax/shadow/stages.py`` says what each stage writes). Rerunning the same command
skips finished stages and resumes an interrupted one. Exit status 0 when finished, 75 when
``--time_budget_s`` was reached (rerun to continue), 2 for bad flags, 1 for other failures.
"""

from __future__ import annotations

from experiments import cli
from preco_jax.shadow.sizes import SIZES

_CONFIG = cli.config_flag(SIZES, "small", "experiment size (preco_jax/shadow/sizes.py)")
_WORKDIR = cli.workdir_flag()
_SEEDS = cli.seeds_flag("comma-separated model seeds, e.g. 0,1,2")
_BUDGET = cli.time_budget_flag("chunk")


def main(argv) -> None:
    del argv
    from preco_jax import budget
    from preco_jax.shadow import report, sizes, stages

    name = _CONFIG.value
    _, deviations = cli.resolve_size(sizes, name)  # checked before any work
    workdir = cli.require(_WORKDIR.value, "workdir")
    seeds = cli.parse_seeds(_SEEDS.value)
    log = lambda m: print(m, flush=True)  # noqa: E731
    deadline = budget.Deadline.after(_BUDGET.value)
    metrics = stages.run(name, workdir, seeds, log, deadline, deviations)
    for s in seeds:
        log(
            f"seed {s}, step {metrics['per_seed'][str(s)]['polar_step']['step']}: "
            + report.verdict(metrics["per_seed"][str(s)]["polar_step"])
        )


if __name__ == "__main__":
    cli.run(main)
