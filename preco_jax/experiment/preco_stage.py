"""The PreCo-training stage every recipe runs: train (or resume) every seed's model in
``workdir/preco`` as one program, and the stage's record.

``oracle=True`` trains each seed's PreCo and the same PreCo told the shape as lanes of
one program (``training/lanes.py``, the passive recipe); otherwise one lane per seed (the
turntable). Either way a run that reaches its last step leaves ``preco/final/`` (its params
alone, ``train.py``), which the later stages read first.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from preco_jax import budget
from preco_jax.data import Dataset
from preco_jax.experiment.stages import Log


def log_every(chunk: int) -> int:
    """Progress about 3-4 times per checkpoint, at a divisor of it: each host visit ends a
    call of the compiled program, and one call length compiles once."""
    return max([d for d in range(1, chunk // 3 + 1) if chunk % d == 0], default=chunk)


def train_preco(
    preco,
    splits: Sequence[tuple[Dataset, Dataset]],
    workdir: str,
    num_steps: int,
    chunk: int,
    seeds: Sequence[int],
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    *,
    oracle: bool = False,
    eval_every: int | None = None,
    seed_batching: str = "vmap",
):
    """Trains, resumes or (when finished) loads the PreCo of every seed in
    ``workdir/preco``; ``splits``: per seed ``(train, test)``, or one pair for all seeds.
    Checkpoints every ``chunk`` steps, evaluates every ``eval_every`` (default: ``chunk``).
    Returns ``train.train``'s ``TrainResult``, lanes in ``lanes.lane_names`` order with
    ``oracle``."""
    from preco_jax.training import lanes
    from preco_jax.training.train import train

    kw = {
        "checkpoint_every": chunk,
        "eval_every": eval_every or chunk,
        "log_every": log_every(chunk),
        "seed_batching": seed_batching,
        "log": log,
        "deadline": deadline,
    }
    out = os.path.join(workdir, "preco")
    if oracle:
        return lanes.train_plain_and_oracle(preco, list(seeds), splits, out, num_steps, **kw)
    if len(splits) == 1:
        train_ds, test_ds = splits[0]
    else:
        train_ds, test_ds = (list(x) for x in zip(*splits, strict=True))
    return train(preco, train_ds, test_ds, out, num_steps, seeds=list(seeds), **kw)


def preco_record(result) -> dict:
    """The stage's record: steps, seeds, lanes (when named) and each lane's test loss."""
    named = {} if result.lanes is None else {"lanes": list(result.lanes)}
    return {
        "steps": result.step,
        "seeds": list(result.seeds),
        **named,
        "test_loss": [m.get("loss") for m in result.test_metrics],
    }
