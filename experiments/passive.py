"""The passive awareness experiment (paper Section 6.2, Fig. 4), end to end.

    python -m experiments.passive --config=small --workdir=runs/passive_small
    python -m experiments.passive --config=small --workdir=runs/p3 --seeds=0,1,2
    python -m experiments.passive --config=paper --workdir=runs/paper --time_budget_s=3600
    python -m experiments.passive --config=paper --workdir=runs/paper_k45 --seeds=0,1,2 \
        --config.preco.num_overshoot_steps=45   # an ablation, labelled as such in the report

Per seed: collect grasp data; then every seed's PreCo trains as one program, and so does
each probe (the diagnostic and its baselines); per seed: evaluate on the test split ->
figures; then ``report.html`` (one self-contained page: open it in a browser),
``report.md`` and ``metrics.json`` across seeds (``preco_jax/passive/stages.py`` says what
each stage writes). Rerunning the same command skips finished stages and resumes an
interrupted one. Exit status 0 when finished, 75 when ``--time_budget_s`` was reached
(rerun to continue), 2 for bad flags, 1 for other failures.

Several hosts (``experiments/distributed_flags.py``): PreCo training spans every host's
devices; the other stages run whole on each process, so give each its own ``--workdir``.
"""

from __future__ import annotations

from absl import flags

from experiments import cli, distributed_flags
from preco_jax.passive.sizes import SIZES

_CONFIG = cli.config_flag(SIZES, "small", "experiment size (preco_jax/passive/sizes.py)")
_WORKDIR = cli.workdir_flag()
_SEEDS = cli.seeds_flag()
_BUDGET = cli.time_budget_flag("chunk")
_UNROLL = flags.DEFINE_integer(
    "scan_unroll",
    1,
    "PreCo and LSTM scan steps per loop iteration: speed only, a run may "
    "resume under another value",
    lower_bound=1,
)
_SEED_BATCHING = flags.DEFINE_enum(
    "seed_batching",
    "vmap",
    ["vmap", "map"],
    "PreCo seeds batched in one program (vmap) or "
    "one after another inside it (map, bitwise the single-seed runs); speed only",
)
_RENDER = flags.DEFINE_bool(
    "render",
    False,
    "render the first test episode to WORKDIR/episode0.gif, shown in "
    "report.html (needs OpenGL, e.g. MUJOCO_GL=egl)",
)


def main(argv) -> None:
    del argv
    distributed_flags.initialize()
    from preco_jax import budget
    from preco_jax.passive import pipeline, report, sizes

    name = _CONFIG.value
    _, deviations = cli.resolve_size(sizes, name)  # checked before any work
    workdir = cli.require(_WORKDIR.value, "workdir")
    seeds = cli.parse_seeds(_SEEDS.value)
    log = lambda m: print(m, flush=True)  # noqa: E731
    metrics = pipeline.run(
        name,
        workdir,
        seeds,
        log,
        budget.Deadline.after(_BUDGET.value),
        _UNROLL.value,
        _SEED_BATCHING.value,
        _RENDER.value,
        deviations,
    )
    for s in seeds:
        o = metrics["per_seed"][str(s)]
        ce = (o["open_exact"] or {}).get("median_ce", {})
        log(
            f"seed {s}, open hand after a grasp, median CE: "
            + (
                ", ".join(f"{k} {report.fmt(v['median'])}" for k, v in ce.items())
                or "none (no test episode reaches rest after a grasp at this size)"
            )
        )
        log(f"seed {s}: {o['verdict']['sentence']}")


if __name__ == "__main__":
    cli.run(main)
