"""Turntable-rig datasets (paper Section 7.2): scripted grasps split into train and test.

The paper collected 1140 trajectories of 81 frames in three sessions and kept the 47 of
the first session for testing, the other 1093 for training. Here one collection of
``num_test + num_train`` episodes (``collect.collect``: C MuJoCo, chunked, resumable) is
split by episode index: episodes ``0..num_test-1`` are the test set, the rest the training
set. The draws of all episodes are independent, so the split is not a shift in the
distribution as the paper's sessions may have been.

  sizes   tiny  (6 train, 3 test)   tests
          small (200 train, 47 test) minutes on a 2-core CPU
          paper (1093 train, 47 test)

Files under ``workdir``: ``episodes.npz`` (all), ``train.npz``, ``test.npz``; each holds
the labels ``orientation`` (int 0..254), ``angle`` (radians), ``slip_limit``, and
``shape_class`` (0: the one wedge) and ``episode_index``.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from preco_jax import budget
from preco_jax import data as data_lib
from preco_jax.collection import collect

EPISODE_LENGTH = 81  # 1 + 2 cycles x (20 closing + 20 opening) control steps


@dataclasses.dataclass(frozen=True)
class ShadowDataSize:
    num_train: int
    num_test: int
    chunk_size: int = 256


SIZES = {
    "tiny": ShadowDataSize(num_train=6, num_test=3, chunk_size=3),
    "small": ShadowDataSize(num_train=200, num_test=47),
    "paper": ShadowDataSize(num_train=1093, num_test=47),
}


def get_size(name: str) -> ShadowDataSize:
    if name not in SIZES:
        raise ValueError(f"unknown shadow data size {name!r}; known: {', '.join(SIZES)}")
    return SIZES[name]


def collect_splits(
    env,
    size: ShadowDataSize,
    seed: int,
    workdir: str,
    backend: str = "mujoco",
    log=print,
    *,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> tuple[data_lib.Dataset, data_lib.Dataset]:
    """Collects (or resumes) the rig's grasps and writes ``train.npz`` and ``test.npz``.

    Args:
      env: a ``ShadowTurntable`` (``envs.make("shadow_turntable", ...)``).
      size: episode counts; the test set is episodes ``0..size.num_test-1``.
    Returns:
      (train, test) datasets, as written.
    Raises:
      ValueError: ``env`` is not the turntable rig, or bad sizes (from ``collect``).
    """
    if getattr(env, "name", None) != "shadow_turntable":
        raise ValueError(
            f"collect_splits: needs the shadow_turntable env, got {type(env).__name__}"
        )
    if size.num_train < 1 or size.num_test < 1:
        raise ValueError(f"collect_splits: num_train and num_test must be >= 1, got {size}")
    os.makedirs(workdir, exist_ok=True)
    full = collect.collect(
        env,
        "grasp",
        size.num_train + size.num_test,
        EPISODE_LENGTH,
        backend,
        seed,
        os.path.join(workdir, "episodes.npz"),
        chunk_size=size.chunk_size,
        log=log,
        deadline=deadline,
    )
    is_test = full.labels["episode_index"] < size.num_test
    splits = []
    for name, mask in (("train", ~is_test), ("test", is_test)):
        part = full.select(np.flatnonzero(mask))
        part = dataclasses.replace(part, meta={**part.meta, "split": name})
        data_lib.save(os.path.join(workdir, f"{name}.npz"), part)
        splits.append(part)
    log(
        f"[shadow] wrote {workdir}/train.npz ({splits[0].num_episodes} episodes) and "
        f"test.npz ({splits[1].num_episodes})"
    )
    return splits[0], splits[1]
