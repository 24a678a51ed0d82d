"""Sizes of the active-collection experiment (paper Sections 5.2, 6.3).

A size fixes everything but the strategy and the seed: the model (the paper's ``active``
preset of Table 2 with overrides), the actors (B hands, E episodes each per iteration, T
steps, the planner's horizon and Adam iterations), the learner (M steps per iteration),
the buffer, the run's length, and the evaluation by MPC on fingertip pressure.

  smoke   seconds: the tests' pipeline check
  small   minutes on a 2-core CPU: a 32-unit PreCo, horizon 8; a pipeline check, its
          numbers say nothing about the paper's finding
  paper   the paper's planner (horizon 100, 20 Adam iterations) and ``active`` preset
          (128 units, K = 30); a GPU run. The paper does not give its actor count, buffer
          size or run length: these are our choices.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from preco_jax.active.actors import ActorConfig
from preco_jax.active.loop import ActiveConfig
from preco_jax.active.names import SIZE_NAMES
from preco_jax.config import ConfigError, get_preset


@dataclasses.dataclass(frozen=True)
class ActiveSize:
    """One row of the size table; see the module docstring."""

    preco: dict[str, Any]  # overrides of the paper's ``active`` model preset
    num_actors: int
    episodes_per_actor: int
    episode_length: int
    horizon: int
    planner_iterations: int
    learner_steps: int
    num_iterations: int
    buffer_capacity: int
    window: int
    checkpoint_every: int  # iterations between checkpoints (and budget checks)
    # Evaluation (Fig. 5): MPC on max fingertip pressure, no noise, held-out targets.
    eval_episodes: int
    eval_steps: int
    eval_horizon: int
    eval_iterations: int
    num_boot: int = 1000
    shape_classes: tuple[int, ...] = (0, 1, 2)

    def active_config(self, strategy: str) -> ActiveConfig:
        actors = ActorConfig(
            strategy=strategy,
            num_actors=self.num_actors,
            episodes_per_actor=self.episodes_per_actor,
            episode_length=self.episode_length,
            horizon=self.horizon,
            iterations=self.planner_iterations,
        )
        return ActiveConfig(
            model=get_preset("active", **self.preco),
            actors=actors,
            learner_steps=self.learner_steps,
            num_iterations=self.num_iterations,
            buffer_capacity=self.buffer_capacity,
            window=self.window,
            shape_classes=self.shape_classes,
        )


_TINY = dict(
    control_embed_hidden_size=16,
    control_embed_size=16,
    sensor_embed_hidden_size=16,
    sensor_embed_size=16,
    preco_hidden_size=16,
    mean_hidden_size=16,
    stddev_depth=0,
    stddev_hidden_size=16,
    likelihood_mixture_hidden_size=16,
    num_overshoot_steps=3,
    batch_size=4,
    adam_learning_rate=3e-3,
)
_SMALL = dict(
    control_embed_hidden_size=32,
    control_embed_size=16,
    sensor_embed_hidden_size=64,
    sensor_embed_size=32,
    preco_hidden_size=32,
    mean_hidden_size=64,
    stddev_depth=0,
    stddev_hidden_size=16,
    likelihood_mixture_hidden_size=32,
    num_overshoot_steps=6,
    batch_size=8,
    adam_learning_rate=2e-3,
)

SIZES: dict[str, ActiveSize] = {
    "smoke": ActiveSize(
        preco=_TINY,
        num_actors=3,
        episodes_per_actor=1,
        episode_length=12,
        horizon=3,
        planner_iterations=1,
        learner_steps=2,
        num_iterations=2,
        buffer_capacity=9,
        window=10,
        checkpoint_every=1,
        eval_episodes=3,
        eval_steps=10,
        eval_horizon=3,
        eval_iterations=1,
        num_boot=200,
        shape_classes=(0,),
    ),
    "small": ActiveSize(
        preco=_SMALL,
        num_actors=6,
        episodes_per_actor=1,
        episode_length=50,
        horizon=8,
        planner_iterations=4,
        learner_steps=25,
        num_iterations=12,
        buffer_capacity=78,
        window=50,
        checkpoint_every=4,
        eval_episodes=12,
        eval_steps=50,
        eval_horizon=8,
        eval_iterations=4,
    ),
    "paper": ActiveSize(
        preco={},
        num_actors=256,
        episodes_per_actor=1,
        episode_length=150,
        horizon=100,
        planner_iterations=20,
        learner_steps=50,
        num_iterations=200,
        buffer_capacity=256 * 40,
        window=150,
        checkpoint_every=10,
        eval_episodes=60,
        eval_steps=150,
        eval_horizon=100,
        eval_iterations=20,
    ),
}
if tuple(SIZES) != SIZE_NAMES:  # the binaries offer SIZE_NAMES before this module loads
    raise ImportError(f"active sizes {tuple(SIZES)} are not names.SIZE_NAMES {SIZE_NAMES}")


def get_size(name: str) -> ActiveSize:
    if name not in SIZES:
        raise ConfigError(f"unknown size {name!r}; choose one of {', '.join(SIZES)}")
    return SIZES[name]
