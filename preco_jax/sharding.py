"""Data-parallel sharding over all devices with JAX's own ``jax.sharding``.

One 1-D mesh, axis ``"data"``, over ``jax.devices()`` (every device of every process). The
batch axis of ``xs [B, T, D]``, ``us [B, T, A]``, or of a rollout's targets/actions ``[N, ...]``
is split over it with ``NamedSharding(mesh, P("data"))``; parameters, optimizer state and
everything else is replicated (``P()``). The train step is the unchanged
``train.make_train_step`` jitted again with these shardings: the overshoot loss is one mean
over all valid predictions of the whole batch (``overshoot.finalize``: total / count), so
XLA's SPMD partitioner computes per-device partial sums and all-reduces them, and the
gradient is the gradient of the global mean, i.e. gradients averaged across devices. On one
device the mesh has one entry and everything is exactly the unsharded computation.

Several hosts (the binaries take ``--coordinator_address``, ``--num_processes``,
``--process_id`` from ``experiments/distributed_flags.py``; see ``notes/sharding.md``):

  Every host runs the same command; before any other JAX call each does
  ``initialize_distributed(coordinator_address="host0:1234", num_processes=P,
  process_id=i)`` (or exports ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
  ``JAX_PROCESS_ID`` and calls ``initialize_distributed()``; on SLURM / Cloud TPU / MPI with
  no settings at all, call ``jax.distributed.initialize()`` yourself and JAX auto-detects).
  ``jax.devices()`` then lists all hosts' devices, so ``data_mesh()`` spans them. Each
  process collects or reads only ``process_shard(n, jax.process_index(),
  jax.process_count())`` of the ``n`` episodes, and ``shard_batch`` assembles the global
  array from the process-local rows (``jax.make_array_from_process_local_data``). A mesh
  of one process's devices (``data_mesh(jax.local_devices())``, as collection uses) takes
  the rows as they are.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"


def data_mesh(devices: list[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: ``jax.devices()``, all hosts)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``"data"``, the rest whole."""
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of ``mesh``."""
    return NamedSharding(mesh, P())


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Places every leaf's leading (batch) axis split over ``"data"``.

    Args:
      tree: leaves ``[B, ...]`` (this process's rows when the mesh spans several processes).
      mesh: from ``data_mesh()``.

    Returns:
      The same tree of ``jax.Array``s of leading size ``B`` times the number of processes
      whose devices the mesh holds.

    Raises:
      ValueError: if the global batch does not divide the mesh's device count.
    """
    n_dev = mesh.devices.size
    sharding = batch_sharding(mesh)
    procs = len({d.process_index for d in mesh.devices.flat})

    def place(x):
        b = np.shape(x)[0] * procs
        if b % n_dev:
            raise ValueError(
                f"batch of {b} does not divide over {n_dev} devices; use a multiple of {n_dev}"
            )
        if procs == 1:
            return jax.device_put(x, sharding)
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return jax.tree.map(place, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Places a full copy of every leaf on every device of ``mesh``.

    Goes through a host copy so that, on a mesh over several processes, each process
    supplies its own (equal) value: a leaf already on one local device cannot be spread to
    other hosts' devices.
    """
    return jax.device_put(jax.device_get(tree), replicated(mesh))


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Starts ``jax.distributed`` when settings are given; returns whether it did.

    Settings left ``None`` are read from ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``
    and ``JAX_PROCESS_ID``. With none given, nothing happens (one process, local devices).
    Must run before any other JAX call in the process.
    """
    env = os.environ
    coordinator_address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    if coordinator_address is None and num_processes is None and process_id is None:
        return False
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
    )
    return True


def process_shard(n: int, process_index: int, process_count: int) -> slice:
    """This process's contiguous share of ``range(n)``; shares differ in size by at most 1."""
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} outside 0..{process_count - 1}")
    return slice(n * process_index // process_count, n * (process_index + 1) // process_count)
