"""Sizes of the active-collection experiment (paper Sections 5.2, 6.3).

A size fixes everything but the strategy and the seed: the model (``preco``: the paper's
``active`` preset of Table 2, changed where a size says so), the actors (B hands, E episodes each per iteration, T
steps, the planner's horizon and Adam iterations), the learner (M steps per iteration),
the buffer, the run's length, and the evaluation by MPC on fingertip pressure.

  smoke   seconds: the tests' pipeline check
  small   minutes on a 2-core CPU: a 32-unit PreCo, horizon 8; a pipeline check, its
          numbers say nothing about the paper's finding
  medium  hours on a 2-core CPU (all strategies, 3 seeds, about 4-6 h estimated from
          ``small``'s wall times): ``small``'s model, actors and planner, run 4x as many
          iterations with 2x the learner steps each (14,700 environment and 2,400 learner
          steps), and evaluated on 24 targets. At ``small`` the spread of Fig. 5 rewards is
          between trained models (AxEnt's seed means 10.6 to 1452.8 on the same targets),
          so what a comparison needs is models that have converged further, not more
          evaluation episodes; the planner stays cheap so the budget goes to training
  paper   the paper's planner (horizon 100, 20 Adam iterations) and ``active`` preset
          (128 units, K = 30); a GPU run. The paper does not give its actor count, buffer
          size or run length: these are our choices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from preco_jax import overrides
from preco_jax.active.actors import ActorConfig
from preco_jax.active.loop import ActiveConfig
from preco_jax.active.names import SIZE_NAMES, STRATEGIES
from preco_jax.config import ConfigError, PreCoConfig, get_preset
from preco_jax.control.planner import PlannerConfig


@dataclasses.dataclass(frozen=True)
class ActiveSize:
    """One row of the size table; see the module docstring."""

    preco: PreCoConfig  # the paper's ``active`` model preset, changed where the size says
    num_actors: int
    episodes_per_actor: int
    episode_length: int
    planner: PlannerConfig  # the planning actors' MPC (AxEnt, AxTask)
    learner_steps: int
    num_iterations: int
    buffer_capacity: int
    window: int
    checkpoint_every: int  # iterations between checkpoints (and budget checks)
    # Evaluation (Fig. 5): MPC on max fingertip pressure, no noise, held-out targets.
    eval_episodes: int
    eval_steps: int
    eval_planner: PlannerConfig
    num_boot: int = 1000
    shape_classes: tuple[int, ...] = (0, 1, 2)

    def active_config(self, strategy: str) -> ActiveConfig:
        actors = ActorConfig(
            strategy=strategy,
            num_actors=self.num_actors,
            episodes_per_actor=self.episodes_per_actor,
            episode_length=self.episode_length,
            planner=self.planner,
        )
        return ActiveConfig(
            model=self.preco,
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
        preco=get_preset("active", **_TINY),
        num_actors=3,
        episodes_per_actor=1,
        episode_length=12,
        planner=PlannerConfig(horizon=3, iterations=1),
        learner_steps=2,
        num_iterations=2,
        buffer_capacity=9,
        window=10,
        checkpoint_every=1,
        eval_episodes=3,
        eval_steps=10,
        eval_planner=PlannerConfig(horizon=3, iterations=1),
        num_boot=200,
        shape_classes=(0,),
    ),
    "small": ActiveSize(
        preco=get_preset("active", **_SMALL),
        num_actors=6,
        episodes_per_actor=1,
        episode_length=50,
        planner=PlannerConfig(horizon=8, iterations=4),
        learner_steps=25,
        num_iterations=12,
        buffer_capacity=78,
        window=50,
        checkpoint_every=4,
        eval_episodes=12,
        eval_steps=50,
        eval_planner=PlannerConfig(horizon=8, iterations=4),
    ),
    "medium": ActiveSize(
        preco=get_preset("active", **_SMALL),
        num_actors=6,
        episodes_per_actor=1,
        episode_length=50,
        planner=PlannerConfig(horizon=8, iterations=4),
        learner_steps=50,
        num_iterations=48,
        buffer_capacity=294,  # every episode of the run, warm-up included
        window=50,
        checkpoint_every=8,
        eval_episodes=24,
        eval_steps=50,
        eval_planner=PlannerConfig(horizon=8, iterations=4),
    ),
    "paper": ActiveSize(
        preco=get_preset("active"),
        num_actors=256,
        episodes_per_actor=1,
        episode_length=150,
        planner=PlannerConfig(horizon=100, iterations=20),
        learner_steps=50,
        num_iterations=200,
        buffer_capacity=256 * 40,
        window=150,
        checkpoint_every=10,
        eval_episodes=60,
        eval_steps=150,
        eval_planner=PlannerConfig(horizon=100, iterations=20),
    ),
}
if tuple(SIZES) != SIZE_NAMES:  # the binaries offer SIZE_NAMES before this module loads
    raise ImportError(f"active sizes {tuple(SIZES)} are not names.SIZE_NAMES {SIZE_NAMES}")


def get_size(name: str) -> ActiveSize:
    if name not in SIZES:
        raise ConfigError(f"unknown size {name!r}; choose one of {', '.join(SIZES)}")
    return SIZES[name]


# Fields an override may not change, and why.
FIXED = {
    "preco.observation_size": "the hand's sensors fix it",
    "preco.action_size": "the hand's actuators fix it",
    "planner.action_size": "the hand's actuators fix it",
    "eval_planner.action_size": "the hand's actuators fix it",
}


def resolve(name: str, deviations: Mapping[str, Any] | None = None) -> ActiveSize:
    """The size ``name`` with the leaves of ``deviations`` (``{path: value}``, e.g.
    ``{"planner.horizon": 20}``) replaced, checked by building every strategy's config;
    ConfigError naming the field."""
    size = overrides.replace(get_size(name), deviations or {}, FIXED)
    overrides.check_counts(size)
    try:
        for strategy in STRATEGIES:
            size.active_config(strategy)
    except ValueError as e:
        raise ConfigError(str(e).splitlines()[0]) from None
    return size
