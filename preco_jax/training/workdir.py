"""The files of a training workdir besides its checkpoints: ``run.json`` and ``metrics.jsonl``.

``run.json`` names the run: the model config (without ``EXECUTION_FIELDS``, which change
speed only), the seeds and the ids of each seed's training and test data (shape and
fingerprint).
A rerun in the same workdir must match it, so a resumed run is the same run.
``metrics.jsonl`` holds one JSON object per line and seed (``{"step", "split":
"train"|"test", "seed", ...}``); on resume the lines past the restored step are dropped, so the file always
describes one run, and a line cut by a kill is skipped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

from preco_jax import data as data_lib
from preco_jax import identity, io
from preco_jax.config import EXECUTION_FIELDS, PreCoConfig


class TrainingError(ValueError):
    """Bad training input (data, config, workdir); the message says what to fix."""


def data_ids(train_ds: data_lib.Dataset, test_ds: data_lib.Dataset) -> dict[str, str]:
    """How ``run.json`` names the data a run trains and evaluates on; resuming on data with
    other ids is refused."""
    return {
        "train_data": f"{train_ds.observations.shape} {data_lib.fingerprint(train_ds)}",
        "test_data": f"{test_ds.observations.shape} {data_lib.fingerprint(test_ds)}",
    }


def run_info(config: PreCoConfig, seeds, train_sets, test_sets, lanes=None) -> dict[str, Any]:
    """What ``run.json`` records of a run of ``seeds`` (one train and test set per seed),
    with the lanes' names when the run names them."""
    model = {k: v for k, v in json.loads(config.to_json()).items() if k not in EXECUTION_FIELDS}
    ids = [data_ids(tr, te) for tr, te in zip(train_sets, test_sets, strict=True)]
    named = {} if lanes is None else {"lanes": list(lanes)}
    return {
        "config": model,
        "seeds": list(seeds),
        **named,
        "train_data": [i["train_data"] for i in ids],
        "test_data": [i["test_data"] for i in ids],
    }


def check_run_file(workdir: str, run_info: dict[str, Any], upgrade=None) -> None:
    """Writes ``run.json`` for a new run; else raises TrainingError unless it matches
    (``upgrade``: an older layout of the file as this version writes it)."""
    identity.claim(
        os.path.join(workdir, "run.json"), run_info, error=TrainingError, upgrade=upgrade
    )


def read_run_config(workdir: str) -> PreCoConfig:
    """The model config a ``train`` workdir was trained with (its ``run.json``).

    Execution-only fields (``EXECUTION_FIELDS``) are not recorded and take their defaults.
    Raises FileNotFoundError (no ``run.json``) or TrainingError (unreadable).
    """
    path = os.path.join(workdir, "run.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{workdir}: no run.json (not a train_preco workdir)")
    try:
        return PreCoConfig.from_dict(io.read_json(path)["config"])
    except (ValueError, KeyError, TypeError) as e:
        raise TrainingError(f"{path}: unreadable run description ({e})") from None


def truncate_jsonl(path: str, keep: Callable[[dict[str, Any]], bool]) -> list[dict[str, Any]]:
    """Rewrites the JSON-lines file ``path`` with the records ``keep`` accepts (a line cut by
    a crash is dropped); returns them. A missing file stays missing."""
    if not os.path.exists(path):
        return []
    lines, records = [], []
    with open(path) as f:
        for line in f:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
            if keep(record):
                lines.append(line if line.endswith("\n") else line + "\n")
                records.append(record)
    io.write_text(path, "".join(lines))
    return records


def truncate_metrics(
    path: str, step: int, ids, key: str = "seed", keep_test_at: bool = True
) -> tuple[list[dict], list[dict]]:
    """Drops the lines past ``step`` (and, unless ``keep_test_at``, the test lines at it);
    returns the last kept train and test records of each of ``ids`` (``{}`` where none):
    seeds, or lane names with ``key="lane"``."""

    def keep(r):
        at = r.get("step", 0)
        return at < step or (at == step and (keep_test_at or r.get("split") != "test"))

    last = {(split, s): {} for split in ("train", "test") for s in ids}
    for record in truncate_jsonl(path, keep):
        last[record.get("split", "train"), record.get(key)] = record
    return [last["train", s] for s in ids], [last["test", s] for s in ids]
