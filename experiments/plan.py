"""Closed-loop MPC on the simulated hand with a trained PreCo model (paper Sections 5, 6.3).

  python -m experiments.plan --workdir=runs/active --config=paper --out_dir=runs/plan_fingertip
  python -m experiments.plan --workdir=runs/active --out_dir=runs/plan_entropy \
      --config.objective=max_entropy --config.planner.horizon=40 --config.render=false

  python -m experiments.plan --workdir=runs/p/preco --out_dir=runs/plan_identify \
      --config.objective=min_shape_entropy --config.diagnostic=runs/p_diag

Loads the newest good checkpoint of a ``train_preco`` workdir, runs the episodes in MJX
(one compiled program per target class present) and writes to ``--out_dir``:

  trajectories.npz          executed episodes, ``preco_jax.data`` format (atomic)
  reward.json               true fingertip pressure per episode and step, planner objective
  episode0.gif              episode 0 re-simulated on C MuJoCo (skipped without GL)
  planned_vs_realised.png   episode 0: realised sensors, plans from t=0 and t=T/2, and
                            one-step predictions
  identification.json       with ``--config.diagnostic`` (an ``experiments.diagnose`` workdir
                            of this PreCo, diagnosed with ``--config.probe_standardise=global``):
                            its shape accuracy every ``identify_every`` steps against the
                            scripted grasp on the same targets

``min_shape_entropy`` plans to make that diagnostic sure of the shape (paper Section 5);
with a diagnostic, ``--workdir`` may also be a passive run's ``preco/`` (the diagnosed lane).

Exit status 0 done, 2 bad flags (a missing --workdir or --out), 1 other failures (no
checkpoint, non-finite model params), each with one line on stderr.
"""

from __future__ import annotations

import os

from absl import flags

from experiments import cli

_WORKDIR = cli.workdir_flag("train_preco workdir holding the checkpoint")
_OUT = flags.DEFINE_string("out_dir", None, "output folder (created)")
_CONFIG = cli.config_flag(
    ("short", "paper"),
    "short",
    "short: 2 episodes of 50 steps, H = 20, 10 iterations; paper: 4 of 150, H = 100, 20 "
    "(preco_jax/control/mpc_run.py's MpcRunConfig: objective, diagnostic, num_episodes, "
    "num_steps, planner.horizon, noise, shape_class, seed, model_seed, render, ...)",
    example="planner.horizon=50",
)


def main(argv) -> None:
    del argv
    from preco_jax.control import mpc_run

    fixed = {"planner.action_size": "the hand's actuators fix it"}
    config, _ = cli.resolve_config(mpc_run.CONFIGS[_CONFIG.value], fixed)
    workdir = cli.require(_WORKDIR.value, "workdir")
    out = cli.require(_OUT.value, "out_dir")
    if not os.path.isdir(workdir):
        raise cli.UsageError(f"--workdir={workdir}: no such folder")
    os.environ.setdefault("MUJOCO_GL", "egl")
    mpc_run.run(workdir, out, config, log=lambda m: print(m, flush=True))


if __name__ == "__main__":
    cli.run(main)
