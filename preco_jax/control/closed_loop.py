"""Receding-horizon control of the simulated hand with a PreCo model (paper Section 5).

Notation (dataset indexing, ``preco_jax.data``): ``x_t`` the observation at control step t,
``u_t`` the action executed after observing it, ``h^p_t`` / ``h^c_t`` the predicted and
corrected PreCo states, ``T`` control steps per episode, ``H`` planning horizon, ``I``
Adam iterations per solve, ``D`` sensors, ``A`` actions, ``S`` hidden state size, ``N``
environments. One control step (``Controller.step``, a ``lax.scan`` cell) is

    h^c_t = Cor(h^p_t, x_t)                          correct with the new observation
    plan, u*_{t:t+H} = argmin eq. (1) from h^c_t      warm-started (``planner.plan``)
    u_t = project(u*_t + n_t; u_{t-1})               n_t OU noise (optional), feasible
    x_{t+1} = env.step(x_t, u_t)                     MJX physics
    h^p_{t+1} = Pred(h^c_t, u_t)                     prediction for the next step
    plan <- shift(plan, u_t)                          warm start of step t+1

with ``h^p_0 = h0`` (no action precedes x_0) and ``u_{-1} = config.initial_action``, the
control ``MplHand.reset_with_target`` holds (-1). The noise is the CorNoise process of
``policies.make_cornoise_policy`` (``n_{t+1} = n_t - damping n_t + sd eps_t``, damping 0.2,
sd 0.2 per action dimension, as the paper adds to its planners for data collection);
executed actions always satisfy the box and slew constraints relative to the previous
executed action. A whole episode is one ``lax.scan`` over time; ``run`` vmaps it over
environments (params shared) under one ``jax.jit``.

The true reward of step t is the fingertip pressure its action produced, ``r_t = sum of the
five distal touch sensors of x_{t+1}`` (paper Section 6.3's evaluation task).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.mpl_hand import MplHand, fingertip_touch_indices
from envs.target import Target
from preco_jax import data as data_lib
from preco_jax.collection import collect, policies
from preco_jax.control.planner import Planner, PlannerConfig, PlannerState, check_finite, project
from preco_jax.model import mdn
from preco_jax.model.preco import Params, PreCo

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """Static closed-loop settings (hashable; each value compiles its own program).

    Attributes:
      num_steps: T, control steps per episode.
      noise: add CorNoise (Ornstein-Uhlenbeck) noise to the planned action before projection.
      noise_damping, noise_sd: its parameters (paper: 0.2, 0.2).
      initial_action: ``u_{-1}``, broadcast to [A]; the first executed action is slew-limited
        relative to it. -1 is the control ``MplHand.reset_with_target`` holds.
      record_plan_means: also return every solve's predicted sensor means [T, H, D]
        (memory N*T*H*D floats; off for large batches).
    """

    num_steps: int = 150
    noise: bool = False
    noise_damping: float = 0.2
    noise_sd: float = 0.2
    initial_action: float = -1.0
    record_plan_means: bool = True

    def __post_init__(self):
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if not (0.0 <= self.noise_damping <= 1.0 and self.noise_sd >= 0.0):
            raise ValueError(f"need 0 <= noise_damping <= 1 and noise_sd >= 0: {self}")
        if not math.isfinite(self.initial_action):
            raise ValueError(f"initial_action must be finite, got {self.initial_action}")


@struct.dataclass
class ControlState:
    """Carry of the control scan (one environment)."""

    env_state: Any  # envs.mpl_hand.State, holding x_t
    h_pred: Array  # [S] h^p_t
    planner_state: PlannerState  # warm start and u_{t-1}
    noise_state: Any  # CorNoise (rng, n_t)


class Trajectory(NamedTuple):
    """One closed-loop episode per environment (leading ``[N]`` from ``run``).

    observations: [T, D] x_t, observed before ``actions[t]`` (dataset convention).
    actions: [T, A] executed u_t (noise included, projected feasible).
    contact: [T] bool, the hand touched the target in x_t.
    final_observation: [D] x_T, the consequence of the last action.
    rewards: [T] fingertip pressure of x_{t+1} (sum of the 5 distal touch sensors).
    objective: [T, I + 1] planner objective per Adam iteration at step t (``[t, 0]`` is the
      warm start's cost, ``[t, -1]`` the returned plan's).
    plan_controls: [T, H, A] plan of step t (``plan_controls[t, 0]`` before noise).
    plan_means: [T, H, D] mixture means of x_{t+1..t+H} predicted under plan t, or None
      unless ``config.record_plan_means``.
    predicted_means: [T, D] one-step prediction of x_t, ``mean Dec(h^p_t)``, before seeing it.
    hidden: [T, S] corrected states h^c_t the plans start from.
    plan_input_finite: [T] bool, the planner's input at step t (h^c_t and the warm start)
      was finite; where not, the planner repaired it (``planner.PlanResult``), e.g. after
      the simulation diverged.
    """

    observations: Array
    actions: Array
    contact: Array
    final_observation: Array
    rewards: Array
    objective: Array
    plan_controls: Array
    plan_means: Array | None
    predicted_means: Array
    hidden: Array
    plan_input_finite: Array


class Controller(NamedTuple):
    """Pure functions of the closed loop (see the module docstring).

    init(params, target, rng [2]) -> ControlState at reset, unbatched (rng drives the noise).
    step(params, state, _) -> (state, Trajectory of step t's [..] entries), the scan cell;
      its ``final_observation`` is None (``episode`` takes x_T from the final carry).
    episode(params, target, rng) -> Trajectory, unbatched.
    run(params, targets [N], rngs [N, 2]) -> Trajectory with leading [N]; jitted.
    config: the ControlConfig.
    """

    init: Callable[[Params, Target, Array], ControlState]
    step: Callable[[Params, ControlState, Any], tuple[ControlState, Trajectory]]
    episode: Callable[[Params, Target, Array], Trajectory]
    run: Callable[[Params, Target, Array], Trajectory]
    config: ControlConfig


def _mixture_means(mix: mdn.Mixture) -> Array:
    """[..., D, K] mixture -> [..., D] means."""
    return jnp.sum(jax.nn.softmax(mix.logits, axis=-1) * mix.means, axis=-1)


def make_controller(
    env: MplHand,
    model: PreCo,
    planner: Planner,
    planner_config: PlannerConfig,
    config: ControlConfig,
) -> Controller:
    """Builds the closed-loop controller.

    Args:
      env: the hand (pure ``reset_with_target``/``step``), e.g. ``env.for_shape(k)``.
      model: PreCo functions; ``model.config`` must match the env's D and A.
      planner: from ``planner.make_planner(planner_config, model.predict, cost)``.
      planner_config: its PlannerConfig (horizon, box, slew are needed here).
      config: closed-loop settings.

    Returns:
      Controller of pure functions.
    """
    d, a = env.observation_size, env.action_size
    mc = model.config
    if (mc.observation_size, mc.action_size) != (d, a) or planner_config.action_size != a:
        raise ValueError(
            f"shape mismatch: env D={d} A={a}, model D={mc.observation_size} "
            f"A={mc.action_size}, planner A={planner_config.action_size}"
        )
    box, slew = planner_config.box, planner_config.slew
    fingertips = jnp.asarray(fingertip_touch_indices(), jnp.int32)
    noise_policy = policies.make_cornoise_policy(a, config.noise_damping, config.noise_sd)

    def init(params: Params, target: Target, rng: Array) -> ControlState:
        chex.assert_shape(rng, (2,))
        env_state = env.reset_with_target(jax.random.PRNGKey(0), target)
        u_init = jnp.full((a,), config.initial_action, jnp.float32)
        return ControlState(
            env_state=env_state,
            h_pred=model.initial_state(params),
            planner_state=planner.init(u_init),
            noise_state=noise_policy.init(rng),
        )

    def step(params: Params, state: ControlState, _=None):
        x_t = state.env_state.obs
        h_c = model.correct(params, state.h_pred, x_t)
        pstate, res = planner.plan(params, state.planner_state, h_c)
        u_t = res.controls[0]
        noise_state = state.noise_state
        if config.noise:
            noise_state, n_t = noise_policy.act(noise_state, jnp.zeros(()))
            u_t = u_t + n_t
        u_t = project(u_t[None], pstate.u_prev, box, slew)[0]
        env_state = env.step(state.env_state, u_t)
        h_p = model.predict(params, h_c, u_t)
        plan_means = None
        if config.record_plan_means:
            plan_means = _mixture_means(
                jax.vmap(model.decode, (None, 0))(params, res.hidden_states)
            )
        out = Trajectory(
            observations=x_t,
            actions=u_t,
            contact=state.env_state.contact,
            final_observation=None,
            rewards=jnp.sum(env_state.obs[fingertips]),
            objective=res.objective,
            plan_controls=res.controls,
            plan_means=plan_means,
            predicted_means=_mixture_means(model.decode(params, state.h_pred)),
            hidden=h_c,
            plan_input_finite=res.finite_state & (res.repaired == 0),
        )
        new_state = ControlState(env_state, h_p, planner.shift(pstate, u_t), noise_state)
        return new_state, out

    def episode(params: Params, target: Target, rng: Array) -> Trajectory:
        state = init(params, target, rng)
        state, traj = jax.lax.scan(lambda s, x: step(params, s, x), state, None, config.num_steps)
        return traj._replace(final_observation=state.env_state.obs)

    def run(params: Params, targets: Target, rngs: Array) -> Trajectory:
        n = rngs.shape[0]
        chex.assert_shape(rngs, (n, 2))
        chex.assert_shape(targets.shape_class, (n,))
        traj = jax.vmap(episode, in_axes=(None, 0, 0))(params, targets, rngs)
        t, h = config.num_steps, planner_config.horizon
        chex.assert_shape(traj.observations, (n, t, d))
        chex.assert_shape(traj.actions, (n, t, a))
        chex.assert_shape(traj.plan_controls, (n, t, h, a))
        return traj

    return Controller(init, step, episode, jax.jit(run), config)


_cached_controller = functools.lru_cache(maxsize=8)(make_controller)  # one compile per shape


def to_dataset(
    env: MplHand, traj: Trajectory, targets: Target, episode_index: np.ndarray, meta: dict
) -> data_lib.Dataset:
    """The executed episodes in ``preco_jax.data`` format, as ``collect.collect_chunk`` makes.

    ``observations[n, t]`` is x_t, ``actions[n, t]`` the action executed after it; episodes
    with a non-finite observation (unstable simulation) are dropped and counted in
    ``meta["num_unstable_dropped"]``.
    """
    obs = np.asarray(traj.observations, np.float32)
    labels = {
        "shape_class": np.asarray(targets.shape_class, np.int32),
        "size": np.asarray(targets.size, np.float32),
        "yaw": np.asarray(targets.yaw, np.float32),
        "position": np.asarray(targets.position, np.float32),
        "episode_index": np.asarray(episode_index, np.int64),
    }
    ok = np.all(np.isfinite(obs), axis=(1, 2)) & np.all(np.isfinite(traj.final_observation), -1)
    ds = data_lib.Dataset(
        observations=obs,
        actions=np.asarray(traj.actions, np.float32),
        contact=np.asarray(traj.contact, bool),
        labels=labels,
        sensor_names=env.sensor_names,
        meta={**meta, "num_unstable_dropped": int((~ok).sum())},
    )
    return ds.select(np.flatnonzero(ok))


def run_episodes(
    env: MplHand,
    model: PreCo,
    planner: Planner,
    planner_config: PlannerConfig,
    config: ControlConfig,
    params: Params,
    seed: int,
    num_episodes: int,
    start: int = 0,
) -> tuple[Target, Trajectory]:
    """Episodes ``start..start+num_episodes-1`` of ``seed``, each class through its own
    single-shape env (one compile per class present).

    Targets and noise keys are those of ``collect.episode_keys``/``episode_shape_classes``,
    so episode i faces the same target as in a passive collection with the same seed.
    Compiled controllers are cached per (env, model, planner, configs).

    Returns:
      (targets [N], Trajectory [N, ...] as numpy), in episode order.

    Raises:
      ValueError: ``params`` hold NaN or inf (the plans would be meaningless).
    """
    check_finite(params, "model params")
    target_keys, noise_keys = collect.episode_keys(seed, start, num_episodes)
    classes = collect.episode_shape_classes(env, start, num_episodes)
    targets = jax.jit(jax.vmap(env.sample_target))(target_keys, jnp.asarray(classes))
    parts = {}
    for k in np.unique(classes):
        idx = np.flatnonzero(classes == k)
        ctl = _cached_controller(env.for_shape(int(k)), model, planner, planner_config, config)
        sub = jax.tree.map(lambda x, idx=idx: x[idx], targets)
        parts[int(k)] = (idx, jax.device_get(ctl.run(params, sub, noise_keys[idx])))

    def gather(*leaves):
        out = np.empty((num_episodes,) + leaves[0].shape[1:], leaves[0].dtype)
        for (idx, _), leaf in zip(parts.values(), leaves, strict=True):
            out[idx] = leaf
        return out

    traj = jax.tree.map(gather, *[p[1] for p in parts.values()])
    return jax.device_get(targets), traj
