"""Closed-loop MPC on the simulated hand with a trained PreCo model (paper Sections 5, 6.3).

  python -m experiments.plan --workdir=runs/active --objective=max_fingertip \
      --num_episodes=4 --num_steps=150 --horizon=100 --iterations=20 --out=runs/plan_fingertip

Loads the newest good checkpoint of a ``train_preco`` workdir, runs the episodes in MJX
(one compiled program per target class present) and writes to ``--out``:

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

_OBJECTIVES = ("max_entropy", "min_entropy", "max_fingertip")
_WORKDIR = flags.DEFINE_string("workdir", None, "train_preco workdir holding the checkpoint")
_OBJECTIVE = flags.DEFINE_string("objective", "max_fingertip", " | ".join(_OBJECTIVES))
_OUT = flags.DEFINE_string("out", None, "output folder (created)")
_NUM_EPISODES = flags.DEFINE_integer("num_episodes", 2, "episodes")
_NUM_STEPS = flags.DEFINE_integer("num_steps", 50, "control steps per episode (50 Hz)")
_HORIZON = flags.DEFINE_integer("horizon", 20, "planning horizon H (paper: 100)")
_ITERATIONS = flags.DEFINE_integer("iterations", 10, "Adam iterations per solve")
_LR = flags.DEFINE_float("learning_rate", 0.1, "planner Adam step size")
_NOISE = flags.DEFINE_bool("noise", False, "add CorNoise to planned actions (data collection)")
_SHAPE = flags.DEFINE_integer("shape_class", -1, "only this target class (0 box, 1 cyl, 2 ell)")
_SEED = flags.DEFINE_integer("seed", 0, "seed of targets and noise (as experiments.collect)")
_RENDER = flags.DEFINE_bool("render", True, "render episode 0 to a GIF")
_SCRIPTED = flags.DEFINE_bool(
    "compare_scripted", True, "also run the scripted grasp on the same targets (C MuJoCo)"
)
_SENSORS = flags.DEFINE_list(
    "plot_sensors",
    ["touch_index_distal", "touch_thumb_distal", "jointpos_index_MCP", "jointpos_thumb_MCP"],
    "sensors in the planned-vs-realised plot",
)


def _plot(traj, names, sensors, path, dt):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t_len, h = traj.plan_controls.shape[1:3]
    mid = t_len // 2
    real = np.concatenate([traj.observations[0], traj.final_observation[0][None]])
    fig, axes = plt.subplots(len(sensors), 1, figsize=(8, 2.2 * len(sensors)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), sensors, strict=True):
        i = names.index(name)
        ax.plot(np.arange(t_len + 1) * dt, real[:, i], "k", label="realised")
        for s, c in ((0, "tab:blue"), (mid, "tab:orange")):
            ts = (s + 1 + np.arange(h)) * dt
            ax.plot(
                ts, traj.plan_means[0, s, :, i], "--", color=c, label=f"plan at t={s * dt:.2f}s"
            )
        ax.plot(np.arange(t_len) * dt, traj.predicted_means[0, :, i], ":", color="tab:green",
                label="one-step prediction")  # fmt: skip
        ax.set_ylabel(name, fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="best")
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def _scripted_reference(env, rewards, finite) -> dict:
    """The scripted grasp (the passive data's policy) on the same targets, as a reference.

    Its episodes hold x_0..x_{T-1}, so both rewards are summed over x_1..x_{T-1}."""
    import numpy as np

    from envs.mpl_hand import fingertip_touch_indices
    from preco_jax.collection import collect

    n, t = rewards.shape
    ref = collect.collect_chunk(env, "grasp", "mujoco", _SEED.value, 0, n, t)
    scripted = np.full(n, np.nan)
    idx = np.asarray(ref.labels["episode_index"])
    scripted[idx] = ref.observations[:, 1:, fingertip_touch_indices()].sum((1, 2))
    mpc = np.where(finite, rewards[:, : t - 1].sum(1), np.nan)
    both = np.isfinite(scripted) & np.isfinite(mpc)

    return {
        "reference": "scripted grasp on the same targets; rewards over x_1..x_{T-1}",
        "mpc_reward_per_episode_to_T-1": mpc,
        "scripted_reward_per_episode": scripted,
        "mean_mpc_over_scripted": float(mpc[both].mean() / scripted[both].mean())
        if both.any()
        else None,
    }


def main(argv) -> None:
    del argv
    workdir = cli.require(_WORKDIR.value, "workdir")
    out = cli.require(_OUT.value, "out")
    if not os.path.isdir(workdir):
        raise cli.UsageError(f"--workdir={workdir}: no such folder")
    if _OBJECTIVE.value not in _OBJECTIVES:
        raise cli.UsageError(
            f"--objective must be one of {', '.join(_OBJECTIVES)}, got {_OBJECTIVE.value!r}"
        )
    if _NUM_EPISODES.value < 1:
        raise cli.UsageError(f"--num_episodes must be >= 1, got {_NUM_EPISODES.value}")
    if _SHAPE.value not in (-1, 0, 1, 2):
        raise cli.UsageError(f"--shape_class must be -1 (all), 0, 1 or 2, got {_SHAPE.value}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import dataclasses
    import time

    import jax
    import numpy as np

    import envs
    from envs.mpl_hand import fingertip_touch_indices
    from preco_jax import data as data_lib
    from preco_jax import io
    from preco_jax.control import closed_loop as control
    from preco_jax.control import objectives
    from preco_jax.control.planner import PlannerConfig, make_planner
    from preco_jax.model.preco import make_preco
    from preco_jax.training import train as train_lib

    model = make_preco(train_lib.read_run_config(workdir))
    params, step = train_lib.load_params(model, workdir)
    env_kw = {} if _SHAPE.value < 0 else {"shape_classes": (_SHAPE.value,)}
    env = envs.make("mpl_hand", **env_kw)
    unknown = [s for s in _SENSORS.value if s not in env.sensor_names]
    if unknown:
        raise cli.UsageError(f"--plot_sensors: unknown sensor(s) {', '.join(unknown)}")
    pcfg = PlannerConfig(horizon=_HORIZON.value, action_size=env.action_size,
                         iterations=_ITERATIONS.value, learning_rate=_LR.value)  # fmt: skip
    ccfg = control.ControlConfig(num_steps=_NUM_STEPS.value, noise=_NOISE.value)
    cost = {
        "max_entropy": lambda: objectives.make_max_entropy(model.decode),
        "min_entropy": lambda: objectives.make_min_entropy(model.decode),
        "max_fingertip": lambda: objectives.make_max_fingertip_pressure(
            model.decode, fingertip_touch_indices()
        ),
    }[_OBJECTIVE.value]()
    planner = make_planner(pcfg, model.predict, cost)
    print(f"checkpoint step {step} of {workdir}; objective {_OBJECTIVE.value}; "
          f"{_NUM_EPISODES.value} episodes x {_NUM_STEPS.value} steps, H={pcfg.horizon}, "
          f"{pcfg.iterations} iterations", flush=True)  # fmt: skip

    t0 = time.perf_counter()
    targets, traj = control.run_episodes(
        env, model, planner, pcfg, ccfg, params, _SEED.value, _NUM_EPISODES.value
    )
    wall = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    meta = {
        "env": "mpl_hand", "env_config": repr(env.config), "policy": f"mpc:{_OBJECTIVE.value}",
        "seed": _SEED.value, "backend": "mjx", "episode_length": _NUM_STEPS.value,
        "num_episodes": _NUM_EPISODES.value, "control_period_s": env.dt,
        "checkpoint": os.path.abspath(workdir), "checkpoint_step": step,
        "planner_config": dataclasses.asdict(pcfg), "control_config": dataclasses.asdict(ccfg),
    }  # fmt: skip
    ds = control.to_dataset(env, traj, targets, np.arange(_NUM_EPISODES.value), meta)
    data_lib.save(os.path.join(out, "trajectories.npz"), ds)

    rewards = np.asarray(traj.rewards, np.float64)  # [N, T]
    finite = np.all(np.isfinite(rewards), axis=1)
    summary = {
        "objective": _OBJECTIVE.value, "checkpoint": meta["checkpoint"], "checkpoint_step": step,
        "num_episodes": _NUM_EPISODES.value, "num_steps": _NUM_STEPS.value,
        "horizon": pcfg.horizon, "iterations": pcfg.iterations, "noise": _NOISE.value,
        "reward": "sum of the 5 distal touch sensors of x_{t+1}, summed over t (per episode)",
        "reward_per_episode": np.where(finite, rewards.sum(1), np.nan),
        "mean_reward_per_episode": float(rewards[finite].sum(1).mean()) if finite.any() else None,
        "mean_reward_per_step": float(rewards[finite].mean()) if finite.any() else None,
        "contact_fraction": float(np.mean(traj.contact)),
        "planner_objective_mean_first_iterate": float(np.nanmean(traj.objective[..., 0])),
        "planner_objective_mean_returned": float(np.nanmean(traj.objective[..., -1])),
        "num_unstable_dropped": ds.meta["num_unstable_dropped"],
        "steps_with_non_finite_planner_input": int((~traj.plan_input_finite).sum()),
        "shape_class": np.asarray(targets.shape_class).tolist(), "wall_s_incl_compile": wall,
    }  # fmt: skip
    if _SCRIPTED.value:
        summary.update(_scripted_reference(env, rewards, finite))
    summary = io.to_jsonable(summary)  # NaN (an unstable episode) -> null
    io.write_json(os.path.join(out, "reward.json"), summary)
    print(f"fingertip reward per episode {summary['reward_per_episode']} (mean per step "
          f"{summary['mean_reward_per_step']}); contact in {summary['contact_fraction']:.1%} of "
          f"steps; {wall:.1f} s incl. compile -> {out}", flush=True)  # fmt: skip
    if _SCRIPTED.value:
        print(f"scripted grasp on the same targets: {summary['scripted_reward_per_episode']}; "
              f"mean MPC / scripted (x_1..x_T-1) {summary['mean_mpc_over_scripted']}")  # fmt: skip

    png = os.path.join(out, "planned_vs_realised.png")
    _plot(traj, list(env.sensor_names), _SENSORS.value, png, env.dt)
    print(f"wrote {png}")
    if _RENDER.value:
        from envs import render

        ok, reason = render.gl_available()
        if not ok:
            print(f"skipping the GIF: {reason}")
        else:
            target = jax.tree.map(lambda x: x[0], targets)
            frames = render.episode_frames(env, target, np.asarray(traj.actions[0]), every=2)
            gif = os.path.join(out, "episode0.gif")
            render.write_gif(gif, frames, fps=1 / (2 * env.dt))
            print(f"wrote {gif} (C MuJoCo replay of episode 0's executed actions)")


if __name__ == "__main__":
    cli.run(main)
