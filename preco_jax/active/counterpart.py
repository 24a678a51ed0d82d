"""The passive counterpart of an active run, for Fig. 6 (paper Section 6.3).

The paper compares the model trained on actively collected data with the passive model of
Section 6.2: a PreCo trained on scripted grasp-release episodes. The counterpart of an
active size has that size's model (``ActiveSize.preco``: architecture, K, batch size,
learning rate) and is trained on scripted grasps of the awareness test's episodes
(``episode_length`` steps, ``num_cycles`` grasp-release cycles: the 3-cycle grasps of 200
steps the diagnostics are tested on), on as many environment steps as one active run
spends (``ActiveConfig.env_step_budget``, warm-up included, rounded up to whole episodes)
and for as many learner steps (``num_iterations * M``). Its episodes are drawn with the
run's seed on C MuJoCo, apart from the awareness episodes (``AwarenessConfig.data_seed``);
a few more episodes of the same seed score its test loss and are not trained on.

What differs from the active learner, by design: it trains on whole episodes, the active
learner on windows of ``ActiveSize.window`` steps cut from its buffer's episodes; and its
normaliser comes from its own data, the active one's from the warm-up round.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable

import numpy as np

from preco_jax import budget, io
from preco_jax.active.sizes import ActiveSize
from preco_jax.config import PreCoConfig

Log = Callable[[str], None]
DONE = "done.json"


@dataclasses.dataclass(frozen=True)
class Counterpart:
    """What the passive counterpart of one active run trains on, and for how long."""

    preco: PreCoConfig
    num_episodes: int  # training episodes
    episode_length: int
    num_cycles: int
    num_steps: int  # learner steps
    shape_classes: tuple[int, ...]
    test_episodes: int

    @property
    def env_steps(self) -> int:
        """Environment steps of the training episodes."""
        return self.num_episodes * self.episode_length


def counterpart(size: ActiveSize, episode_length: int, num_cycles: int = 3) -> Counterpart:
    """The counterpart of every run of ``size`` (all strategies spend the same budget) on
    scripted grasps of ``episode_length`` steps with ``num_cycles`` cycles."""
    if episode_length < 2 or num_cycles < 1:
        raise ValueError("counterpart: episode_length >= 2 and num_cycles >= 1 required")
    env_steps = size.active_config("axent").env_step_budget
    n = math.ceil(env_steps / episode_length)
    return Counterpart(
        preco=size.preco,
        num_episodes=n,
        episode_length=episode_length,
        num_cycles=num_cycles,
        num_steps=size.num_iterations * size.learner_steps,
        shape_classes=tuple(size.shape_classes),
        test_episodes=max(2, n // 10),
    )


def train(
    c: Counterpart,
    seed: int,
    workdir: str,
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
):
    """Collects (or resumes) ``c``'s episodes into ``workdir/data.npz`` and trains (or
    resumes, or loads when finished) its PreCo in ``workdir/preco``; returns ``(preco,
    params, record)``, the record (``workdir/done.json``) naming the environment steps,
    episode length and learner steps it had."""
    import envs
    from preco_jax.collection import collect
    from preco_jax.model.preco import make_preco
    from preco_jax.training import train as train_lib

    env = envs.make("mpl_hand", shape_classes=c.shape_classes)
    total = c.num_episodes + c.test_episodes
    ds = collect.collect(
        env,
        "grasp",
        total,
        c.episode_length,
        "mujoco",
        seed,
        os.path.join(workdir, "data.npz"),
        chunk_size=min(total, 500),
        log=log,
        deadline=deadline,
        num_cycles=c.num_cycles,
    )
    index = np.asarray(ds.labels["episode_index"])
    train_ds = ds.select(np.flatnonzero(index < c.num_episodes))
    test_ds = ds.select(np.flatnonzero(index >= c.num_episodes))
    if not train_ds.num_episodes or not test_ds.num_episodes:
        raise ValueError(f"{workdir}: the counterpart's episodes went unstable")
    preco = make_preco(c.preco)
    every = math.gcd(c.num_steps, 100)
    result = train_lib.train(
        preco,
        train_ds,
        test_ds,
        os.path.join(workdir, "preco"),
        c.num_steps,
        seeds=(seed,),
        checkpoint_every=every,
        eval_every=c.num_steps,
        log_every=every,
        log=log,
        deadline=deadline,
    )
    record = {
        "seed": seed,
        "env_steps": train_ds.num_episodes * c.episode_length,
        "episode_length": c.episode_length,
        "num_cycles": c.num_cycles,
        "learner_steps": result.step,
        "train_episodes": train_ds.num_episodes,
        "test_loss": result.test_metrics[0].get("loss"),
    }
    io.write_json(os.path.join(workdir, DONE), record)
    return preco, result.seed_params(0), record
