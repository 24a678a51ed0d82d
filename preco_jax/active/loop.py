"""Active collection as one compiled program per iteration (paper Section 5.2).

The paper runs actors and a learner asynchronously; on one device they alternate inside
one jitted call, ``iteration(state) -> (state, metrics)``:

    learner: M overshooting steps on windows sampled from the buffer
    actors:  B hands x E episodes with the params the learner just produced
    buffer:  the B x E new episodes are added (the oldest overwritten when full)

so the actors always plan with the newest params, and each iteration costs the same
``B * E * T`` environment steps. Before the first iteration, ``init`` runs one warm-up
round of the same size with the strategy's noise (IndNoise for ``indnoise``, CorNoise for
the others: the planners' own noise, without a plan from an untrained model); it fills
the buffer's first slots and fixes the normaliser the model keeps for the whole run.
Every strategy of a comparison therefore spends ``(1 + num_iterations) * B * E * T``
steps (``ActiveConfig.env_step_budget``) and takes ``num_iterations * M`` learner steps.

``ActiveState`` holds everything that decides the rest of a run (learner, buffer, rng,
counters), so a run checkpointed after iteration i and restored continues exactly as it
would have (bitwise on CPU: ``tests/test_active.py``). Several local devices: the actors'
targets and keys and the learner's batches are split over a ``sharding.data_mesh``; the
buffer and params are replicated.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

import envs
from envs.mpl_hand import MplHand
from preco_jax import sharding
from preco_jax.active import actors as actors_lib
from preco_jax.active.buffer import BufferConfig, Episodes, make_buffer
from preco_jax.active.learner import LearnerState, make_learner
from preco_jax.collection import policies
from preco_jax.config import PreCoConfig
from preco_jax.model.preco import compute_normalizer, make_preco
from preco_jax.training import program

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class ActiveConfig:
    """Static settings of one active run (hashable: one compiled program per value).

    Attributes:
      model: the PreCo config (``observation_size`` / ``action_size`` of the hand).
      actors: the actors' config (strategy, B, E, T, planner).
      learner_steps: M per iteration. The actor/learner ratio, environment steps per
        learner step, is ``actor_learner_ratio`` = B E T / M.
      num_iterations: iterations after the warm-up.
      buffer_capacity: episodes the buffer keeps (a multiple of B).
      window: steps per sampled sub-trajectory (<= T).
      shape_classes: the target classes the hands face (``envs.make("mpl_hand",
        shape_classes=...)``); tests use one, which compiles a smaller program.
    """

    model: PreCoConfig
    actors: actors_lib.ActorConfig
    learner_steps: int
    num_iterations: int
    buffer_capacity: int
    window: int
    shape_classes: tuple[int, ...] = (0, 1, 2)

    def __post_init__(self):
        if self.learner_steps < 1 or self.num_iterations < 1:
            raise ValueError(f"learner_steps and num_iterations must be >= 1: {self}")
        if self.window <= 1:
            raise ValueError(f"window must be >= 2, got {self.window}")
        self.buffer_config()  # validates capacity and window
        if not self.shape_classes or set(self.shape_classes) - {0, 1, 2}:
            raise ValueError(f"shape_classes must be a non-empty subset of (0, 1, 2): {self}")

    def make_env(self) -> MplHand:
        return envs.make("mpl_hand", shape_classes=tuple(self.shape_classes))

    @property
    def env_steps_per_iteration(self) -> int:
        a = self.actors
        return a.num_actors * a.episodes_per_actor * a.episode_length

    @property
    def env_step_budget(self) -> int:
        """Environment steps of the whole run, warm-up included."""
        return (1 + self.num_iterations) * self.env_steps_per_iteration

    @property
    def actor_learner_ratio(self) -> float:
        return self.env_steps_per_iteration / self.learner_steps

    @property
    def warmup_strategy(self) -> str:
        """The passive strategies warm up with their own policy, the planners with CorNoise."""
        s = self.actors.strategy
        return s if s in ("indnoise", "cornoise", "grasp") else "cornoise"

    def buffer_config(self) -> BufferConfig:
        a, m = self.actors, self.model
        return BufferConfig(
            num_actors=a.num_actors,
            episodes_per_add=a.episodes_per_actor,
            episode_length=a.episode_length,
            capacity=self.buffer_capacity,
            batch_size=m.batch_size,
            window=self.window,
            observation_size=m.observation_size,
            action_size=m.action_size,
        )


@flax.struct.dataclass
class ActiveState:
    """Carry of the run: ``learner`` (params, Adam, step), ``buffer`` (flashbax state),
    ``rng`` [2], ``iteration`` and ``env_steps`` (int32 [], warm-up counted)."""

    learner: LearnerState
    buffer: Any
    rng: Array
    iteration: Array
    env_steps: Array


class Program(NamedTuple):
    """``init(seed) -> ActiveState`` (runs the warm-up), ``iteration`` (jitted, see the
    module docstring) returning metrics: ``loss [M]``, ``grad_norm [M]``,
    ``nll_per_horizon [M, K]``, ``contact``, ``fingertip``, ``objective``, ``unstable``
    (each ``[B, E]``), ``buffer_size []``; ``template()`` the state's shapes (to restore into)."""

    init: Callable[[int], ActiveState]
    iteration: Callable[[ActiveState], tuple[ActiveState, dict[str, Array]]]
    template: Callable[[], ActiveState]
    config: ActiveConfig


@functools.lru_cache(maxsize=8)
def make_program(env: MplHand, config: ActiveConfig, mesh: Mesh) -> Program:
    """The active run of ``config`` on ``env`` over ``mesh`` (e.g. ``sharding.data_mesh()``).
    Cached: a rerun in the same process (a resumed run, the tests) reuses its compiled
    iteration."""
    n_dev = mesh.devices.size
    a = config.actors
    if a.num_actors % n_dev or config.model.batch_size % n_dev:
        raise ValueError(
            f"num_actors={a.num_actors} and batch_size={config.model.batch_size} "
            f"must be multiples of the {n_dev} devices"
        )
    model = make_preco(config.model)
    buffer = make_buffer(config.buffer_config())
    actors = actors_lib.make_actors(env, model, a)
    learner = make_learner(model, buffer, config.learner_steps, mesh)
    rep, split = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    per_iter = config.env_steps_per_iteration

    def init(seed: int) -> ActiveState:
        k_init, k_run = jax.random.split(jax.random.PRNGKey(seed))
        episodes = warmup_episodes(env, config, seed)
        obs, act = (x.reshape(-1, *x.shape[2:]) for x in episodes)
        params = program.jitted_init(model)(k_init, compute_normalizer(obs, act))
        buf = jax.jit(buffer.add)(buffer.init(), Episodes(*map(jnp.asarray, episodes)))
        return ActiveState(
            learner=learner.init(params),
            buffer=buf,
            rng=k_run,
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.asarray(per_iter, jnp.int32),
        )

    def iteration(state: ActiveState):
        rng, k_learn, k_act = jax.random.split(state.rng, 3)
        lstate, lmetrics = learner.learn(state.learner, state.buffer, k_learn)
        params = jax.lax.with_sharding_constraint(lstate.params, rep)
        episodes, stats = actors.collect(params, k_act)
        episodes = jax.lax.with_sharding_constraint(episodes, split)
        buf = buffer.add(state.buffer, episodes)
        new = ActiveState(
            learner=lstate,
            buffer=buf,
            rng=rng,
            iteration=state.iteration + 1,
            env_steps=state.env_steps + per_iter,
        )
        # The state comes in replicated (``sharding.replicate``) and must leave so: with the
        # output layouts the partitioner chooses on several devices, the next call saw new
        # input shardings and compiled the iteration a second time.
        new = jax.lax.with_sharding_constraint(new, rep)
        metrics = {
            **lmetrics,
            "contact": stats.contact,
            "fingertip": stats.fingertip,
            "objective": stats.objective,
            "unstable": stats.unstable,
            "buffer_size": buffer.size(buf),
        }
        return new, metrics

    def template() -> ActiveState:
        def shapes():
            return ActiveState(
                learner=learner.init(model.init(jax.random.PRNGKey(0))),
                buffer=buffer.init(),
                rng=jax.random.PRNGKey(0),
                iteration=jnp.zeros((), jnp.int32),
                env_steps=jnp.zeros((), jnp.int32),
            )

        return jax.eval_shape(shapes)

    return Program(
        init, jax.jit(iteration, donate_argnums=program.donate_state()), template, config
    )


def warmup_episodes(env: MplHand, config: ActiveConfig, seed: int) -> Episodes:
    """The warm-up round, ``[B, E, T, ...]`` numpy: the warm-up strategy's open-loop policy
    (``actors.passive_policy``) rolled out on C MuJoCo (the passive collections' fast path:
    no MJX program to compile for it). Actor j faces a class ``j mod n`` target, as in the
    iterations. An episode whose simulation went unstable is drawn again."""
    from envs.mujoco_backend import MujocoBackend

    a = dataclasses.replace(config.actors, strategy=config.warmup_strategy)
    b, e, t = a.num_actors, a.episodes_per_actor, a.episode_length
    policy = actors_lib.passive_policy(env, a)
    classes = jnp.asarray(actors_lib.actor_classes(env, b))

    @jax.jit
    def draw(key):
        k_t, k_a = jax.random.split(key)
        targets = jax.vmap(env.sample_target)(jax.random.split(k_t, b), classes)
        return targets, jax.vmap(lambda k: policies.actions(policy, k, t))(jax.random.split(k_a, b))

    backend, base = MujocoBackend(env), jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    obs, act = (
        np.zeros((b, e, t, env.observation_size), np.float32),
        np.zeros((b, e, t, env.action_size), np.float32),
    )
    todo, attempt = np.ones((b, e), bool), 0
    while todo.any():
        if attempt > 10:
            raise RuntimeError(
                f"warm-up: {int(todo.sum())} episodes unstable after {attempt} draws"
            )
        for j in range(e):
            if not todo[:, j].any():
                continue
            targets, us = jax.device_get(draw(jax.random.fold_in(base, attempt * e + j)))
            xs, _ = backend.rollout(targets, np.asarray(us))
            ok = todo[:, j] & np.all(np.isfinite(xs), axis=(1, 2))
            obs[ok, j], act[ok, j] = xs[ok], us[ok]
            todo[ok, j] = False
        attempt += 1
    return Episodes(obs, act)
