"""The learner: overshooting steps on sub-trajectories sampled from the shared buffer.

Each step draws ``batch_size`` windows from the buffer (``buffer.sample``) and takes the
passive trainer's own step (``training.program.step_fn``: overshoot loss -> grads ->
global-norm clip -> Adam), so active and passive models differ only in their data. M steps
are one ``lax.scan``; with a mesh of several devices each batch is split over it, as in
``program.make_chunk``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from preco_jax import sharding
from preco_jax.active.buffer import EpisodeBuffer
from preco_jax.model.preco import Params, PreCo
from preco_jax.training import program

Array = jax.Array


@flax.struct.dataclass
class LearnerState:
    """What the learner carries: ``params``, Adam's ``opt_state``, ``step`` (int32 [])."""

    params: Any
    opt_state: Any
    step: Array


class Learner(NamedTuple):
    """``init(params) -> LearnerState`` and ``learn(state, buffer_state, rng [2]) -> (state,
    metrics)``, unjitted; metrics per step: ``loss [M]``, ``grad_norm [M]``,
    ``nll_per_horizon [M, K]``."""

    init: Callable[[Params], LearnerState]
    learn: Callable[[LearnerState, Any, Array], tuple[LearnerState, dict[str, Array]]]


def make_learner(model: PreCo, buffer: EpisodeBuffer, num_steps: int, mesh: Mesh) -> Learner:
    """M = ``num_steps`` learner steps per call, batches from ``buffer``."""
    if num_steps < 0:
        raise ValueError(f"learner steps must be >= 0, got {num_steps}")
    step = program.step_fn(model)
    optimizer = program.make_optimizer(model.config)
    split = NamedSharding(mesh, P(sharding.AXIS))

    def init(params):
        return LearnerState(params, optimizer.init(params), jnp.zeros((), jnp.int32))

    def learn(state, buffer_state, rng):
        def body(st, k):
            xs, us = buffer.sample(buffer_state, k)
            xs = jax.lax.with_sharding_constraint(xs, split)
            us = jax.lax.with_sharding_constraint(us, split)
            return step(st, xs, us)

        return jax.lax.scan(body, state, jax.random.split(rng, num_steps))

    return Learner(init, learn)
