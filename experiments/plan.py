"""Closed-loop MPC on the simulated hand with a trained PreCo model (paper Sections 5, 6.3).

  python -m experiments.plan --workdir=runs/active --objective=max_fingertip \
      --num_episodes=4 --episode_length=150 --horizon=100 --iterations=20 --out_dir=runs/plan_fingertip

Loads the newest good checkpoint of a ``train_preco`` workdir, runs the episodes in MJX
(one compiled program per target class present) and writes to ``--out_dir``:

  trajectories.npz          executed episodes, ``preco_jax.data`` format (atomic)
  reward.json               true fingertip pressure per episode and step, planner objective
  episode0.gif              episode 0 re-simulated on C MuJoCo (skipped without GL)
  planned_vs_realised.png   episode 0: realised sensors, plans from t=0 and t=T/2, and
                            one-step predictions

Exit status 0 done, 2 bad flags (a missing --workdir or --out), 1 other failures (no
checkpoint, non-finite model params), each with one line on stderr.
"""

from __future__ import annotations

import os

from absl import flags

from experiments import cli

# Constants only: the module's heavy imports (MJX, orbax) happen when main runs.
OBJECTIVES = ("max_entropy", "min_entropy", "max_fingertip")
DEFAULT_PLOT_SENSORS = (
    "touch_index_distal",
    "touch_thumb_distal",
    "jointpos_index_MCP",
    "jointpos_thumb_MCP",
)

_WORKDIR = cli.workdir_flag("train_preco workdir holding the checkpoint")
_OBJECTIVE = flags.DEFINE_enum("objective", "max_fingertip", list(OBJECTIVES), "planner objective")
_OUT = flags.DEFINE_string("out_dir", None, "output folder (created)")
_NUM_EPISODES = flags.DEFINE_integer("num_episodes", 2, "episodes")
_NUM_STEPS = flags.DEFINE_integer("episode_length", 50, "control steps per episode (50 Hz)")
_HORIZON = flags.DEFINE_integer("horizon", 20, "planning horizon H (paper: 100)")
_ITERATIONS = flags.DEFINE_integer("iterations", 10, "Adam iterations per solve")
_LR = flags.DEFINE_float("learning_rate", 0.1, "planner Adam step size")
_NOISE = flags.DEFINE_bool("noise", False, "add CorNoise to planned actions (data collection)")
_SHAPE = flags.DEFINE_integer("shape_class", -1, "only this target class (0 box, 1 cyl, 2 ell)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of targets and noise (as experiments.collect)")
_MODEL_SEED = flags.DEFINE_integer(
    "model_seed", None, "which seed's PreCo of a multi-seed workdir (e.g. a passive run's preco/)"
)
_RENDER = flags.DEFINE_bool("render", True, "render episode 0 to a GIF")
_SCRIPTED = flags.DEFINE_bool(
    "compare_scripted", True, "also run the scripted grasp on the same targets (C MuJoCo)"
)
_SENSORS = flags.DEFINE_list(
    "plot_sensors", list(DEFAULT_PLOT_SENSORS), "sensors in the planned-vs-realised plot"
)


def main(argv) -> None:
    del argv
    workdir = cli.require(_WORKDIR.value, "workdir")
    out = cli.require(_OUT.value, "out_dir")
    if not os.path.isdir(workdir):
        raise cli.UsageError(f"--workdir={workdir}: no such folder")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from preco_jax.control import mpc_run

    try:
        config = mpc_run.MpcRunConfig(
            objective=_OBJECTIVE.value,
            num_episodes=_NUM_EPISODES.value,
            num_steps=_NUM_STEPS.value,
            horizon=_HORIZON.value,
            iterations=_ITERATIONS.value,
            learning_rate=_LR.value,
            noise=_NOISE.value,
            shape_class=_SHAPE.value,
            seed=_SEED.value,
            model_seed=_MODEL_SEED.value,
            render=_RENDER.value,
            compare_scripted=_SCRIPTED.value,
            plot_sensors=tuple(_SENSORS.value),
        )
    except ValueError as e:
        raise cli.UsageError(str(e)) from None
    mpc_run.run(workdir, out, config, log=lambda m: print(m, flush=True))


if __name__ == "__main__":
    cli.run(main)
