"""Multi-host flags shared by the binaries: ``--coordinator_address``, ``--num_processes``,
``--process_id``.

Each binary imports this module and calls ``initialize()`` first in ``main``, before
anything starts a JAX backend. One module defines the flags once per process, so tests
may import several binaries. Launch, with process 0's host reachable as ``host0``:

  # on host i of P (same command everywhere, only --process_id differs)
  python -m experiments.train_preco --coordinator_address=host0:1234 --num_processes=P \\
      --process_id=i ...

With none of the flags (nor ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID``) set, ``initialize()`` does nothing: one process, its local devices.
"""

from __future__ import annotations

from absl import flags

_COORDINATOR = flags.DEFINE_string(
    "coordinator_address", None, "host:port of process 0, for jax.distributed (several hosts)"
)
_NUM_PROCESSES = flags.DEFINE_integer(
    "num_processes", None, "number of processes (hosts) of a multi-host run", lower_bound=1
)
_PROCESS_ID = flags.DEFINE_integer(
    "process_id", None, "this process's index in 0..num_processes-1", lower_bound=0
)


def initialize() -> bool:
    """``sharding.initialize_distributed`` with the flags; returns whether it started."""
    import os

    settings = (_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    names = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
    if all(v is None for v in settings) and not any(os.environ.get(n) for n in names):
        return False  # one process: no need to start JAX before the binary checks its input
    from preco_jax import sharding

    return sharding.initialize_distributed(
        _COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value
    )
