"""C MuJoCo fast path: the same model, targets and sensor layout as an environment's MJX
path (``MplHand``, ``ShadowTurntable``), rolled out open-loop by ``mujoco.rollout`` across
all cores.

On a CPU, MJX is far slower than C MuJoCo (measured ~25x on a 2-core x86 CPU), so
data collection with open-loop policies goes through here; closed-loop planning stays in
MJX. Each episode gets its own ``MjModel`` copy carrying its target (``env.mj_model_for``,
built by the same model-field code as the MJX path); ``env.observe`` turns the held
controls and sensor readings into observations and the contact flag, as in ``env.step``.
"""

from __future__ import annotations

import os

import jax
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _num_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)))


class MujocoBackend:
    """Open-loop batched rollouts of an environment (``MplHand``, ``ShadowTurntable``)."""

    def __init__(self, env, num_threads: int | None = None):
        self.env = env
        self.num_threads = num_threads or _num_threads()
        self._datas = [mujoco.MjData(env.mj_model) for _ in range(self.num_threads)]

    def reset(self, targets) -> tuple[list[mujoco.MjModel], np.ndarray, np.ndarray]:
        """Per-episode models, initial physics states [N, S] and reset observations [N, D].

        ``targets`` is the env's batched target (leading axis N), e.g. from
        ``jax.vmap(env.sample_target)``; the hand starts at rest with the hand open
        (``env.initial_qpos``, ``env.initial_action``).
        """
        env = self.env
        t_np = jax.tree.map(np.asarray, targets)
        n = jax.tree.leaves(t_np)[0].shape[0]
        models, states, obs = [], [], []
        d = self._datas[0]
        ctrl_open = env.action_to_ctrl(np, np.asarray(env.initial_action, np.float32))
        for i in range(n):
            target = jax.tree.map(lambda v, i=i: v[i], t_np)
            m = env.mj_model_for(target)
            mujoco.mj_resetData(m, d)
            d.qpos[:] = env.initial_qpos(np, target)
            d.ctrl[:] = ctrl_open
            mujoco.mj_forward(m, d)
            state = np.empty(mujoco.mj_stateSize(m, _STATE_SPEC))
            mujoco.mj_getState(m, d, state, _STATE_SPEC)
            models.append(m)
            states.append(state)
            obs.append(env.observe(np, d.ctrl, d.sensordata)[0])
        return models, np.stack(states), np.stack(obs).astype(np.float32)

    def rollout(self, targets, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Runs ``actions`` [N, T, A] from reset; returns obs [N, T, D] and contact [N, T].

        Episodes whose simulation diverged come back with NaN observations.

        ``obs[:, 0]`` is the reset observation and ``obs[:, t + 1]`` follows ``actions[:, t]``,
        matching ``env.step``; the last action's consequence is not returned.
        """
        return self.run(*self.reset(targets), actions)

    def run(
        self, models, init: np.ndarray, obs0: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``rollout`` from the output of ``reset`` (so benchmarks can time stepping alone)."""
        env = self.env
        actions = np.asarray(actions, np.float32)
        n, t, a = actions.shape
        if a != env.action_size or n != len(models):
            raise ValueError(
                f"actions must be [{len(models)}, T, {env.action_size}], got {actions.shape}"
            )
        ctrl = env.action_to_ctrl(np, actions[:, : t - 1]).astype(np.float64)
        ctrl = np.repeat(ctrl, env.config.substeps, axis=1)  # held over the substeps
        obs = np.empty((n, t, env.observation_size), np.float32)
        contact = np.empty((n, t), bool)
        obs[:, 0] = obs0
        contact[:, 0] = self._reset_contact(models, init)
        if t > 1:
            states, sens = mj_rollout.rollout(models, self._datas, init, ctrl)
            # Sensors after physics step k*substeps - 1 are those env.step reports.
            every = env.config.substeps
            obs[:, 1:], contact[:, 1:] = env.observe(
                np, ctrl[:, every - 1 :: every], sens[:, every - 1 :: every]
            )
            # MuJoCo resets a diverging simulation (time jumps back to 0) and warns; mark
            # such episodes non-finite so callers cannot mistake them for data.
            times = np.concatenate([init[:, :1], states[:, :, 0]], axis=1)
            obs[~np.all(np.diff(times, axis=1) > 0, axis=1)] = np.nan
        return obs, contact

    def _reset_contact(self, models, init: np.ndarray) -> np.ndarray:
        """The contact flag [N] at the reset states (from all of the env's sensors, which
        the observations may not include)."""
        d = self._datas[0]
        out = np.empty(len(models), bool)
        for i, m in enumerate(models):
            mujoco.mj_setState(m, d, init[i], _STATE_SPEC)
            mujoco.mj_forward(m, d)
            out[i] = self.env.observe(np, d.ctrl, d.sensordata)[1]
        return out
