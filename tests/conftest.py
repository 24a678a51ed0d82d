"""Test setup: the CPU backend with 4 fake devices, and objects shared between test files.

The device count is set here, once, before anything imports JAX: ``test_sharding.py``
checks the sharded paths in-process on these devices. Subprocesses the tests start inherit
it. Code that uses every local device by default (``training.train.train``,
``collection.rollout.mjx_rollout_by_shape``) then splits over 4 devices; tests that are not
about sharding pass the ``one_device`` fixture.
"""

import os

N_DEVICES = 4

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
_xla_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _xla_flags:
    _xla_flags = f"{_xla_flags} --xla_force_host_platform_device_count={N_DEVICES}".strip()
# Compiling dominates the suite's time; XLA's backend optimisations halve it and matter for
# no property tested here (the tests compare runs of one process, or with tolerances).
if "xla_backend_optimization_level" not in _xla_flags:
    _xla_flags += " --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = _xla_flags

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def one_device():
    """``[jax.devices()[0]]``: the ``devices`` argument of a run that is not about sharding."""
    import jax

    return jax.devices()[:1]


@pytest.fixture(scope="session")
def env():
    """The MPL hand, all three shapes (``envs.make`` caches it per config, so every test
    file gets this object and shares its jitted programs)."""
    import envs

    return envs.make("mpl_hand")


@pytest.fixture(scope="session")
def grasp_chunk(env):
    """24 scripted-grasp episodes of 200 steps on C MuJoCo (seed 0): a small grasp dataset."""
    from preco_jax.collection import collect

    return collect.collect_chunk(env, "grasp", "mujoco", 0, 0, 24, 200)
