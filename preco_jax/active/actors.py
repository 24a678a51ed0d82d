"""The actors: B simulated hands collecting episodes with the current model (Section 5.2).

Strategies (paper Section 6.3):

  indnoise  i.i.d. normal actions, sd 0.2                          (passive: no model)
  cornoise  Ornstein-Uhlenbeck actions, damping 0.2, sd 0.2        (passive: no model)
  axent     MPC maximising the Renyi-2 entropy of the predictions, + CorNoise
  axtask    MPC maximising the predicted fingertip pressure, + CorNoise
  grasp     the scripted grasp of the passive experiment (Section 6.2), one cycle per 66
            steps (3 in the passive datasets' 200): the passive model of Fig. 6, trained
            with the same architecture and budget as the others

The two planning strategies run ``closed_loop.make_controller`` (receding horizon, warm
start, the noise added to each planned action and the result projected onto box 1 and
slew 0.1), with the params passed in, so the learner's newest weights take effect at the
actors' next episode without recompiling. The passive ones roll the existing collection
policies (``collection.policies``) out open loop, as ``experiments.collect`` does: only the
box applies to them, as in the passive datasets.

Every episode faces a fresh random target; actor slot j always gets class
``env.shape_classes[j % n]`` (as ``collect.episode_shape_classes``), so a batch of B actors
is class-balanced whenever n divides B. All B hands are one ``vmap`` of the env holding
every class's geom (one compile; ``MplHand.for_shape`` would be faster per step).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.mpl_hand import MplHand, fingertip_touch_indices
from preco_jax.active.buffer import Episodes
from preco_jax.active.names import PLANNING, STRATEGIES
from preco_jax.collection import policies
from preco_jax.control import closed_loop, objectives
from preco_jax.control.planner import PlannerConfig, make_planner
from preco_jax.model.preco import Params, PreCo

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    """Static actor settings.

    Attributes:
      strategy: one of ``STRATEGIES``.
      num_actors: B hands, simulated in parallel.
      episodes_per_actor: E episodes each per call, one after another.
      episode_length: T control steps per episode.
      planner: the MPC planner's settings (paper: horizon 100, 20 Adam iterations; unused by
        the passive strategies); its ``action_size`` is the hand's.
      noise_damping, noise_sd: CorNoise (paper: 0.2, 0.2).
    """

    strategy: str
    num_actors: int
    episodes_per_actor: int
    episode_length: int
    planner: PlannerConfig = PlannerConfig()
    noise_damping: float = 0.2
    noise_sd: float = 0.2

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(
                f"strategy must be one of {', '.join(STRATEGIES)}, got {self.strategy!r}"
            )
        for name in ("num_actors", "episodes_per_actor"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.episode_length < 2:
            raise ValueError(f"episode_length must be >= 2, got {self.episode_length}")


class ActorStats(NamedTuple):
    """Per call, ``[B, E]``: fraction of steps in contact, mean fingertip pressure of
    x_1..x_{T-1}, (planning strategies; else 0) the mean returned planner objective, and
    whether the simulation went unstable (non-finite sensors; see ``collect``)."""

    contact: Array
    fingertip: Array
    objective: Array
    unstable: Array


class Actors(NamedTuple):
    """``collect(params, rng [2]) -> (Episodes [B, E, T, ...], ActorStats)``, unjitted
    (the iteration program jits it); ``config``."""

    collect: Callable[[Params, Array], tuple[Episodes, ActorStats]]
    config: ActorConfig


def planner_cost(strategy: str, model: PreCo):
    """The planning objective of ``strategy`` as a cost (``objectives``)."""
    if strategy == "axent":
        return objectives.make_max_entropy(model.decode)
    if strategy == "axtask":
        return objectives.make_max_fingertip_pressure(model.decode, fingertip_touch_indices())
    raise ValueError(f"strategy {strategy!r} does not plan")


def actor_classes(env: MplHand, num_actors: int) -> np.ndarray:
    """``[B]`` int32: actor j's target class, ``env.shape_classes[j mod n]``."""
    return np.asarray(env.shape_classes, np.int32)[np.arange(num_actors) % len(env.shape_classes)]


def passive_policy(env: MplHand, config: ActorConfig) -> policies.Policy:
    """The open-loop policy of a passive strategy."""
    if config.strategy == "indnoise":
        return policies.make_indnoise_policy(env.action_size, config.noise_sd)
    if config.strategy == "cornoise":
        return policies.make_cornoise_policy(env.action_size, config.noise_damping, config.noise_sd)
    if config.strategy == "grasp":
        cycles = max(1, config.episode_length // 66)
        return policies.make_grasp_policy(
            policies.hand_grasp_config(env, config.episode_length, cycles)
        )
    raise ValueError(f"strategy {config.strategy!r} plans")


def make_actors(env: MplHand, model: PreCo, config: ActorConfig) -> Actors:
    """The actors of ``config.strategy`` on ``env`` (the MPL hand) with ``model``."""
    b, e, t = config.num_actors, config.episodes_per_actor, config.episode_length
    d, a = env.observation_size, env.action_size
    classes = jnp.asarray(actor_classes(env, b))
    tips = jnp.asarray(fingertip_touch_indices(), jnp.int32)

    if config.strategy in PLANNING:
        pcfg = config.planner
        if pcfg.action_size != a:
            raise ValueError(f"planner.action_size is {pcfg.action_size}; the hand has {a}")
        planner = make_planner(pcfg, model.predict, planner_cost(config.strategy, model))
        ccfg = closed_loop.ControlConfig(
            num_steps=t,
            noise=True,
            noise_damping=config.noise_damping,
            noise_sd=config.noise_sd,
            record_plan_means=False,
        )
        controller = closed_loop.make_controller(env, model, planner, pcfg, ccfg)

        def one_episode(params, target, rng):
            traj = controller.episode(params, target, rng)
            return traj.observations, traj.actions, traj.contact, jnp.mean(traj.objective[:, -1])

    else:
        policy = passive_policy(env, config)

        def one_episode(params, target, rng):
            del params
            us = policies.actions(policy, rng, t)
            state = env.reset_with_target(jax.random.PRNGKey(0), target)

            def body(s, u):
                s = env.step(s, u)
                return s, (s.obs, s.contact)

            _, (obs, con) = jax.lax.scan(body, state, us[:-1])
            xs = jnp.concatenate([state.obs[None], obs])
            return xs, us, jnp.concatenate([state.contact[None], con]), jnp.zeros(())

    def one_round(params, rng):
        k_target, k_act = jax.random.split(rng)
        targets = jax.vmap(env.sample_target)(jax.random.split(k_target, b), classes)
        xs, us, con, obj = jax.vmap(one_episode, in_axes=(None, 0, 0))(
            params, targets, jax.random.split(k_act, b)
        )
        return xs, us, con, obj

    def collect(params: Params, rng: Array):
        _, (xs, us, con, obj) = jax.lax.scan(
            lambda c, k: (c, one_round(params, k)), None, jax.random.split(rng, e)
        )  # [E, B, ...]
        xs, us, con, obj = (jnp.swapaxes(x, 0, 1) for x in (xs, us, con, obj))
        chex.assert_shape(xs, (b, e, t, d))
        chex.assert_shape(us, (b, e, t, a))
        # A diverged simulation cannot be dropped from a fixed-size batch, and its NaNs would
        # stop the learner: it is replaced by the call's first stable episode, and counted.
        unstable = ~jnp.all(jnp.isfinite(xs), axis=(-2, -1))
        first = jnp.argmin(unstable.reshape(-1))
        xs, us, con = (
            jnp.where(
                unstable.reshape(b, e, *[1] * (x.ndim - 2)),
                x.reshape(b * e, *x.shape[2:])[first],
                x,
            )
            for x in (xs, us, con)
        )
        stats = ActorStats(
            contact=jnp.mean(con, axis=-1),
            fingertip=jnp.mean(jnp.sum(xs[..., 1:, tips], -1), -1),
            objective=obj,
            unstable=unstable,
        )
        return Episodes(xs, us), stats

    return Actors(collect, config)
