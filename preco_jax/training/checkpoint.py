"""Verified orbax checkpoints of a training-state pytree.

Layout: ``<directory>/<step>/`` per checkpoint, written by an orbax ``CheckpointManager``
(it writes to a temporary folder and renames it on commit, so a step folder is never
overwritten in place or left half-written under its final name) with two items:

  state/   the pytree (params, optimizer state, step, rng, data position), orbax format
  meta/    JSON: step, ``sha256`` of every leaf (path, dtype, shape, bytes), caller's extras

``restore_latest`` recomputes the digest (an end-to-end check on top of orbax's own
read errors) and treats a mismatch like any read error. A corrupt newest
checkpoint is moved to ``<directory>_corrupt/<step>`` (kept for inspection) and the next
older one is used, with a one-line warning; if none verifies, ``CheckpointError`` names
every checkpoint tried. The newest ``max_to_keep`` good checkpoints are kept.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """No usable checkpoint; the message names the checkpoint(s) and the reason."""


class Checkpointer(NamedTuple):
    """``save(step, state, extra)``, ``restore_latest(template) -> (state, meta) | None``,
    ``steps() -> list[int]``, ``close()``; ``directory`` is the checkpoint root."""

    save: Callable[[int, Any, dict[str, Any]], str]
    restore_latest: Callable[[Any], tuple[Any, dict[str, Any]] | None]
    steps: Callable[[], list[int]]
    close: Callable[[], None]
    directory: str


def tree_digest(tree: Any) -> str:
    """sha256 over every leaf's key path, dtype, shape and bytes (host copy)."""
    h = hashlib.sha256()
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    for path, leaf in leaves:
        arr = np.asarray(jax.device_get(leaf))
        h.update(jax.tree_util.keystr(path).encode())
        h.update(f"{arr.dtype.str}{arr.shape}".encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def make_checkpointer(directory: str, max_to_keep: int = 3) -> Checkpointer:
    """A checkpointer rooted at ``directory`` (created if missing)."""
    directory = os.path.abspath(directory)
    os.makedirs(directory, exist_ok=True)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
    )
    holder = {"mgr": ocp.CheckpointManager(directory, options=options)}

    def _reopen():
        holder["mgr"].close()
        holder["mgr"] = ocp.CheckpointManager(directory, options=options)

    def steps() -> list[int]:
        return sorted(holder["mgr"].all_steps())

    def save(step: int, state: Any, extra: dict[str, Any]) -> str:
        """Writes checkpoint ``step``; returns its folder."""
        state = jax.device_get(state)
        meta = {**extra, "step": int(step), "sha256": tree_digest(state)}
        holder["mgr"].save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        holder["mgr"].wait_until_finished()
        return os.path.join(directory, str(step))

    def _restore(step: int, template: Any):
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        out = holder["mgr"].restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        leaves = jax.tree.leaves(out.state)
        treedef = jax.tree.structure(template)
        if len(leaves) != treedef.num_leaves:
            raise ValueError(f"{len(leaves)} leaves, expected {treedef.num_leaves}")
        state = jax.tree.unflatten(treedef, [np.asarray(x) for x in leaves])
        meta = dict(out.meta)
        if meta.get("sha256") != tree_digest(state):
            raise ValueError("content digest mismatch (a data file is truncated or altered)")
        if int(meta.get("step", -1)) != step:
            raise ValueError(f"meta names step {meta.get('step')}")
        return state, meta

    def restore_latest(template: Any):
        """Newest checkpoint that reads and verifies, as ``(state, meta)``; None if none exist.

        ``template`` is a pytree of the state's structure, shapes and dtypes.
        """
        candidates = sorted(steps(), reverse=True)
        if not candidates:
            return None
        failures = []
        for step in candidates:
            path = os.path.join(directory, str(step))
            try:
                state, meta = _restore(step, template)
            except Exception as e:  # orbax raises many types for unreadable files
                failures.append((step, path, f"{type(e).__name__}: {str(e).splitlines()[0]}"))
                continue
            if failures:
                quarantine = directory.rstrip("/") + "_corrupt"
                os.makedirs(quarantine, exist_ok=True)
                for bad_step, bad_path, why in failures:
                    dest = os.path.join(quarantine, str(bad_step))
                    if os.path.exists(dest):
                        shutil.rmtree(dest)
                    shutil.move(bad_path, dest)
                    _warn(
                        f"warning: checkpoint {bad_path} is corrupt ({why}); moved to {dest}, "
                        f"falling back to {path}"
                    )
                _reopen()
            return state, meta
        names = "; ".join(f"{p} ({why})" for _, p, why in failures)
        raise CheckpointError(f"no readable checkpoint in {directory}: {names}")

    def close() -> None:
        holder["mgr"].close()

    return Checkpointer(
        save=save, restore_latest=restore_latest, steps=steps, close=close, directory=directory
    )


def restore_newest(directory: str, template: Any) -> tuple[Any, dict[str, Any]]:
    """``restore_latest`` of a checkpointer opened and closed for this one read: the newest
    checkpoint of ``directory`` that verifies, as ``(state, meta)``. ``CheckpointError``
    (one line) when the folder holds no checkpoint or none that reads."""
    ckpt = make_checkpointer(directory)
    try:
        restored = ckpt.restore_latest(template)
    finally:
        ckpt.close()
    if restored is None:
        raise CheckpointError(f"{directory}: no checkpoint")
    return restored
