"""The active experiment: every (strategy, seed) run of a size, then their comparison.

Layout of a workdir:

  <strategy>/seed_<s>/    one run (``run.py``): run.json, checkpoints/, metrics.jsonl,
                          done.json once finished
  comparison/             the evaluation of every finished run (``compare``)
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

from preco_jax import budget, io
from preco_jax.active import run as run_lib
from preco_jax.active import sizes

Log = Callable[[str], None]


def run_dir(workdir: str, strategy: str, seed: int) -> str:
    return os.path.join(workdir, strategy, f"seed_{seed}")


def run_all(size_name: str, workdir: str, strategies: Sequence[str], seeds: Sequence[int],
            log: Log = print, deadline: budget.Deadline = budget.NO_DEADLINE,
            devices=None) -> dict:  # fmt: skip
    """Trains every (strategy, seed) of ``size_name`` not yet finished; returns
    ``{(strategy, seed): last metrics record}``."""
    size = sizes.get_size(size_name)
    out = {}
    for strategy in strategies:
        config = size.active_config(strategy)
        for seed in seeds:
            wd = run_dir(workdir, strategy, seed)
            done = os.path.join(wd, "done.json")
            if os.path.exists(done):
                run_lib.check_run_file(wd, run_lib.run_info(config, seed))
                out[strategy, seed] = io.read_json(done)
                log(f"{strategy} seed {seed}: finished earlier ({wd})")
                continue
            log(f"{strategy} seed {seed}: {config.num_iterations} iterations of "
                f"{config.actors.num_actors}x{config.actors.episodes_per_actor} episodes of "
                f"{config.actors.episode_length} steps, {config.learner_steps} learner steps each "
                f"({config.actor_learner_ratio:.1f} env steps per learner step); budget "
                f"{config.env_step_budget} env steps")  # fmt: skip
            rec = run_lib.train(config, seed, wd, checkpoint_every=size.checkpoint_every,
                                log=log, deadline=deadline, devices=devices)  # fmt: skip
            io.write_json(done, rec)
            out[strategy, seed] = rec
            deadline.check()
    return out
