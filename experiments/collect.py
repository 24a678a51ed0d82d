"""Collects a passive dataset on the simulated MPL hand, optionally rendering episode 0.

  python -m experiments.collect --config=grasp --config.num_episodes=12 --out=runs/grasp.npz
  python -m experiments.collect --config=cornoise --backend=mjx --out=runs/cornoise.npz

``--config`` names the policy (``grasp``, ``indnoise``, ``cornoise``); its fields
(``num_episodes``, ``episode_length``, ``num_cycles``, ``chunk_size``:
``preco_jax/collection/collect.py: CollectConfig``) change with ``--config.PATH=VALUE``.
Rerunning the same command resumes a killed collection (finished chunks are kept). With
``--time_budget_s`` it stops after the chunk that crosses the budget and exits with status
75; rerun the same command to continue. Bad flags or input: one ``error:`` line, status 2
(flags) or 1.

Several hosts (``experiments/distributed_flags.py``): run the same command on each with
``--coordinator_address=host0:1234 --num_processes=P --process_id=i``; process i collects
its ``sharding.process_shard`` of the episodes (global episode indices) into
``<out stem>.proc<i>of<P>.npz``. Then, where all P files are visible, join them into the
one-process dataset:

  python -m experiments.collect --out=runs/grasp.npz --merge_processes=P
"""

from __future__ import annotations

from absl import flags

from experiments import cli, distributed_flags

_CONFIG = cli.config_flag(
    ("grasp", "indnoise", "cornoise"),
    "grasp",
    "collection policy and sizes (preco_jax/collection/collect.py: CollectConfig)",
    example="num_episodes=600",
)
_BACKEND = flags.DEFINE_enum(
    "backend", "mujoco", ["mujoco", "mjx"], "mujoco: C MuJoCo (fast on CPU); mjx: JAX."
)
_OUT = flags.DEFINE_string("out", None, "Output dataset path (.npz); required.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of targets and policy noise.")
_RENDER = flags.DEFINE_string(
    "render", None, "If set, render episode 0 to this .gif (+ a .png contact sheet)."
)
_BUDGET = cli.time_budget_flag("chunk")
_MERGE = flags.DEFINE_integer(
    "merge_processes",
    None,
    "Instead of collecting, join the P files <out stem>.proc<i>of<P>.npz into --out.",
    lower_bound=2,
)
# The flat flags an older command line used.
_RENAMED = {
    "policy": "--config=NAME",
    **{f: f"--config.{f}=VALUE" for f in ("num_episodes", "episode_length", "chunk_size")},
}


def main(argv):
    del argv
    distributed_flags.initialize()
    # Imports after flag parsing so --help is fast and bad flags fail before JAX starts.
    import jax
    import numpy as np

    import envs
    from envs.mpl_hand_model import SHAPE_NAMES
    from preco_jax import budget, sharding
    from preco_jax.collection import collect
    from preco_jax.collection.render import render_episode

    config, _ = cli.resolve_config(collect.CONFIGS[_CONFIG.value])
    out_path = cli.require(_OUT.value, "out")
    deadline = budget.Deadline.after(_BUDGET.value)
    if _MERGE.value:
        collect.merge_process_files(out_path, _MERGE.value)
        return
    if _RENDER.value:  # before collecting, not after an hour of it
        from envs import render

        ok, reason = render.gl_available()
        if not ok:
            cli.fail(f"--render: {reason}")
    env = envs.make("mpl_hand")
    index, count = jax.process_index(), jax.process_count()
    out = collect.process_path(out_path, index, count)  # --out itself with one process
    episodes = sharding.process_shard(config.num_episodes, index, count)
    ds = collect.collect(
        env,
        config.policy,
        config.num_episodes,
        config.episode_length,
        _BACKEND.value,
        _SEED.value,
        out,
        chunk_size=config.chunk_size,
        episodes=episodes,
        deadline=deadline,
        num_cycles=config.num_cycles,
    )
    touch = ds.observations[..., env.sensor_slices["touch"]]
    per_shape = np.bincount(ds.labels["shape_class"], minlength=len(SHAPE_NAMES)).tolist()
    print(
        f"contact in {ds.contact.mean():.1%} of steps; max touch {touch.max():.2f}; "
        f"episodes per shape {dict(zip(SHAPE_NAMES, per_shape, strict=True))}"
    )
    if _RENDER.value and index == 0:
        try:
            sheet = render_episode(
                env,
                config.policy,
                _SEED.value,
                int(ds.labels["episode_index"][0]),
                config.episode_length,
                _RENDER.value,
                num_cycles=config.num_cycles,
            )
        except RuntimeError as e:
            cli.fail(f"--render: {e}")
        print(f"rendered {_RENDER.value} and {sheet}")


if __name__ == "__main__":
    cli.run(main, renamed=_RENAMED)
