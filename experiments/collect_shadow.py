"""Collects the turntable rig's grasp datasets (train and test splits of the paper's sizes).

  python -m experiments.collect_shadow --config=paper --workdir=runs/shadow_data [--slip]
  python -m experiments.collect_shadow --config=small --config.num_train=400 --workdir=runs/d

Writes ``episodes.npz``, ``train.npz`` and ``test.npz`` under ``--workdir``
(``preco_jax/collection/shadow_data.py``). Rerunning the same command resumes a killed
collection; with ``--time_budget_s`` it stops after the chunk crossing the budget and
exits with status 75. Bad flags or input: one ``error:`` line, status 2 (flags) or 1.
"""

from __future__ import annotations

from absl import flags

from experiments import cli

_CONFIG = cli.config_flag(
    ("tiny", "small", "paper"),
    "paper",
    "dataset size (preco_jax/collection/shadow_data.py)",
    example="num_train=400",
)
_WORKDIR = cli.workdir_flag("output folder (created; resumed if present)")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of orientations and grasps.")
_SLIP = flags.DEFINE_bool("slip", False, "Let the turntable slip under a firm grasp.")
_BACKEND = flags.DEFINE_enum(
    "backend", "mujoco", ["mujoco", "mjx"], "mujoco: C MuJoCo (fast on CPU); mjx: JAX."
)
_BUDGET = cli.time_budget_flag("chunk")


def main(argv):
    del argv
    import envs
    from preco_jax import budget
    from preco_jax.collection import shadow_data

    size, _ = cli.resolve_config(shadow_data.get_size(_CONFIG.value))
    if min(size.num_train, size.num_test, size.chunk_size) < 1:
        raise cli.UsageError(f"--config: num_train, num_test and chunk_size must be >= 1: {size}")
    workdir = cli.require(_WORKDIR.value, "workdir")
    env = envs.make("shadow_turntable", slip=_SLIP.value)
    train, test = shadow_data.collect_splits(
        env,
        size,
        _SEED.value,
        workdir,
        _BACKEND.value,
        deadline=budget.Deadline.after(_BUDGET.value),
    )
    pressures = train.observations[..., env.sensor_slices["pressures"]]
    print(
        f"contact in {train.contact.mean():.1%} of training steps; max pad pressure "
        f"{pressures.max():.1f} N; {len(set(train.labels['orientation'].tolist()))} distinct "
        f"orientations in training"
    )


if __name__ == "__main__":
    cli.run(main)
