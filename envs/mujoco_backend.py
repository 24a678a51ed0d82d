"""C MuJoCo fast path: the same hand, targets and sensor layout as ``MplHand``, rolled out
open-loop by ``mujoco.rollout`` across all cores.

On a CPU, MJX is far slower than C MuJoCo (measured ~25x on the 2-core dev machine), so
data collection with open-loop policies goes through here; closed-loop planning stays in
MJX. Each episode gets its own ``MjModel`` copy carrying its target's geometry, built by
the same ``envs.target.model_fields`` as the MJX path.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from envs.mpl_hand import MplHand
from envs.target import Target

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _num_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)))


class MujocoBackend:
    """Open-loop batched rollouts of an ``MplHand`` on C MuJoCo."""

    def __init__(self, env: MplHand, num_threads: int | None = None):
        self.env = env
        self.num_threads = num_threads or _num_threads()
        self._datas = [mujoco.MjData(env.mj_model) for _ in range(self.num_threads)]

    def reset(self, targets: Target) -> tuple[list[mujoco.MjModel], np.ndarray, np.ndarray]:
        """Per-episode models, initial physics states [N, S] and reset observations [N, 132].

        ``targets`` is a batched ``Target`` (leading axis N), e.g. from
        ``jax.vmap(env.sample_target)``; the hand starts at rest with the hand open.
        """
        env = self.env
        t_np = {k: np.asarray(v) for k, v in vars(targets).items()}
        n = t_np["shape_class"].shape[0]
        models, states, obs = [], [], []
        d = self._datas[0]
        ctrl_open = env.action_to_ctrl(np, -np.ones(env.action_size, np.float32))
        for i in range(n):
            target = Target(**{k: v[i] for k, v in t_np.items()})
            m = env.mj_model_for(target)
            mujoco.mj_resetData(m, d)
            d.qpos[:] = env.initial_qpos(np, target)
            d.ctrl[:] = ctrl_open
            mujoco.mj_forward(m, d)
            state = np.empty(mujoco.mj_stateSize(m, _STATE_SPEC))
            mujoco.mj_getState(m, d, state, _STATE_SPEC)
            models.append(m)
            states.append(state)
            obs.append(np.array(d.sensordata))
        return models, np.stack(states), np.stack(obs).astype(np.float32)

    def rollout(self, targets: Target, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Runs ``actions`` [N, T, 13] from reset; returns obs [N, T, 132] and contact [N, T].

        Episodes whose simulation diverged come back with NaN observations.

        ``obs[:, 0]`` is the reset observation and ``obs[:, t + 1]`` follows ``actions[:, t]``,
        matching ``MplHand.step``; the last action's consequence is not returned.
        """
        return self.run(*self.reset(targets), actions)

    def run(self, models, init: np.ndarray, obs0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``rollout`` from the output of ``reset`` (so benchmarks can time stepping alone)."""
        env = self.env
        actions = np.asarray(actions, np.float32)
        n, t, a = actions.shape
        if a != env.action_size or n != len(models):
            raise ValueError(f"actions must be [{len(models)}, T, {env.action_size}], got {actions.shape}")
        ctrl = env.action_to_ctrl(np, actions[:, : t - 1]).astype(np.float64)
        ctrl = np.repeat(ctrl, env.config.substeps, axis=1)  # held over the substeps
        obs = np.empty((n, t, env.observation_size), np.float32)
        obs[:, 0] = obs0
        if t > 1:
            states, sens = mj_rollout.rollout(models, self._datas, init, ctrl)
            # Sensors after physics step k*substeps - 1 are those MplHand.step reports.
            obs[:, 1:] = sens[:, env.config.substeps - 1 :: env.config.substeps]
            # MuJoCo resets a diverging simulation (time jumps back to 0) and warns; mark
            # such episodes non-finite so callers cannot mistake them for data.
            times = np.concatenate([init[:, :1], states[:, :, 0]], axis=1)
            obs[~np.all(np.diff(times, axis=1) > 0, axis=1)] = np.nan
        contact = np.any(obs[..., env.sensor_slices["touch"]] > 0, axis=-1)
        return obs, contact
