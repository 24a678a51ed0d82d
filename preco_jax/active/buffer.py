"""The episode buffer the actors write and the learner samples (paper Section 5.2).

A thin layer over flashbax's trajectory buffer (on-device, pure, jit-compatible; the state
is a pytree that orbax checkpoints as it is). Each of the ``B`` actors owns one row, a ring
of ``capacity / B`` episodes laid end to end on the time axis; an ``add`` appends each
actor's ``E`` new episodes to its row and overwrites the oldest once the row is full.

Sampling: flashbax draws a row and a start uniformly among the whole-episode slots that
hold written data (``period = sequence_length = T`` keeps every draw aligned to an
episode), so with every row equally full each written episode is equally likely and no
draw reaches an unwritten slot or straddles two episodes. A sub-trajectory of ``window``
steps is then cut from each drawn episode at a uniform start, inside the episode, so the
learner never sees the end of one episode glued to the start of another (a window that
flashbax cut itself could, since a row's episodes are contiguous).

Shapes: ``T`` episode length, ``D`` sensors, ``A`` actions, ``L`` = ``window``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import flashbax
import jax
import jax.numpy as jnp

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class BufferConfig:
    """Static buffer settings.

    Attributes:
      num_actors: B, rows (one per actor); every ``add`` brings B x E episodes.
      episodes_per_add: E, episodes each actor adds per call.
      episode_length: T.
      capacity: episodes held in all (a multiple of B); the oldest are overwritten.
      batch_size: sub-trajectories per ``sample``.
      window: L <= T, steps per sampled sub-trajectory (T: whole episodes).
      observation_size, action_size: D, A.
    """

    num_actors: int
    episodes_per_add: int
    episode_length: int
    capacity: int
    batch_size: int
    window: int
    observation_size: int
    action_size: int

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"buffer {f.name} must be an int >= 1, got {v!r}")
        b, e = self.num_actors, self.episodes_per_add
        if self.capacity % b or self.capacity // b < e:
            raise ValueError(
                f"buffer capacity={self.capacity} must be a multiple of "
                f"num_actors={b} holding at least {e} episodes per actor"
            )
        if self.window > self.episode_length:
            raise ValueError(f"window={self.window} exceeds episode_length={self.episode_length}")


class Episodes(NamedTuple):
    """New episodes: ``observations [B, E, T, D]``, ``actions [B, E, T, A]`` (dataset
    convention: ``actions[.., t]`` is applied after ``observations[.., t]``)."""

    observations: Array
    actions: Array


class EpisodeBuffer(NamedTuple):
    """Pure functions of the buffer.

    init() -> state, empty.
    add(state, Episodes) -> state.
    sample(state, rng [2]) -> (xs [batch, L, D], us [batch, L, A]); needs ``can_sample``.
    can_sample(state) -> [] bool, every row holds at least one episode.
    size(state) -> [] int32, episodes held (at most ``capacity``).
    config: the BufferConfig.
    """

    init: Callable[[], Any]
    add: Callable[[Any, Episodes], Any]
    sample: Callable[[Any, Array], tuple[Array, Array]]
    can_sample: Callable[[Any], Array]
    size: Callable[[Any], Array]
    config: BufferConfig


def make_buffer(config: BufferConfig) -> EpisodeBuffer:
    """Builds the episode buffer for ``config``."""
    b, e, t, win = config.num_actors, config.episodes_per_add, config.episode_length, config.window
    d, a = config.observation_size, config.action_size
    per_row = config.capacity // b
    fbx = flashbax.make_trajectory_buffer(
        add_batch_size=b,
        sample_batch_size=config.batch_size,
        sample_sequence_length=t,
        period=t,
        min_length_time_axis=t,
        max_length_time_axis=per_row * t,
    )

    def init():
        return fbx.init({"observations": jnp.zeros((d,)), "actions": jnp.zeros((a,))})

    def add(state, episodes: Episodes):
        chex.assert_shape(episodes.observations, (b, e, t, d))
        chex.assert_shape(episodes.actions, (b, e, t, a))
        flat = {
            "observations": episodes.observations.reshape(b, e * t, d),
            "actions": episodes.actions.reshape(b, e * t, a),
        }
        return fbx.add(state, jax.tree.map(lambda x: x.astype(jnp.float32), flat))

    def sample(state, rng):
        k_draw, k_start = jax.random.split(rng)
        exp = fbx.sample(state, k_draw).experience  # [batch, T, ...], whole episodes
        starts = jax.random.randint(k_start, (config.batch_size,), 0, t - win + 1)

        def cut(x, s):
            return jax.lax.dynamic_slice_in_dim(x, s, win, axis=0)

        xs = jax.vmap(cut)(exp["observations"], starts)
        us = jax.vmap(cut)(exp["actions"], starts)
        chex.assert_shape(xs, (config.batch_size, win, d))
        return xs, us

    def size(state):
        steps = jnp.where(state.is_full, per_row * t, state.current_index)
        return (steps // t * b).astype(jnp.int32)

    return EpisodeBuffer(init, add, sample, fbx.can_sample, size, config)
