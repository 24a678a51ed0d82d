"""Sharding: the 4-device sharded train step matches the unsharded one; shares and errors.

The multi-device checks need ``--xla_force_host_platform_device_count=4`` before JAX starts,
but pytest's process already has JAX up with one CPU device, so they run in a subprocess:
this file run as a script (``python tests/test_sharding.py``) does them and prints ``OK``.

By default the MJX hand rollout is NOT run: its two compiles (sharded and plain) take
~130 s on a 2-core CPU. The default sharded-vs-unsharded rollout check runs
``sharded_mjx_rollout`` with a cheap stand-in rollout function (a vmapped linear
``lax.scan``), which exercises the same placing, jit and gather code but no physics. Set
``PRECO_TEST_MJX_SHARDING=1`` to also compare the real MJX rollout (4 episodes, 6 steps).
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from preco_jax import sharding

N_DEV = 4
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _initial_state(config, ds):
    import jax
    import jax.numpy as jnp

    from preco_jax import train
    from preco_jax.preco import compute_normalizer

    params = train._jitted_init(config)(
        jax.random.PRNGKey(0), compute_normalizer(ds.observations, ds.actions)
    )
    return train.TrainState(
        params=params,
        opt_state=train.make_optimizer(config).init(params),
        step=jnp.asarray(0, jnp.int32),
        rng=jax.random.PRNGKey(1),
        epoch=jnp.asarray(0, jnp.int32),
        position=jnp.asarray(0, jnp.int32),
    )


def _standin_rollout(decay, targets, actions):
    """Stand-in for ``collect.mjx_rollout``: x_{t+1} = decay x_t + u_t from x_0 = target."""
    import jax

    def one(x0, us):
        def body(x, u):
            x = decay * x + u
            return x, x

        return jax.lax.scan(body, x0, us)[1]

    return jax.vmap(one)(targets, actions)


def _multi_device_checks():
    import jax
    from jax.sharding import PartitionSpec as P

    from preco_jax import synthetic, train
    from preco_jax.config import get_preset

    assert jax.device_count() == N_DEV, jax.devices()
    mesh = sharding.data_mesh()
    config = get_preset("tiny", batch_size=N_DEV)
    ds = synthetic.generate(synthetic.SyntheticConfig(num_episodes=N_DEV, episode_length=12))
    xs, us = ds.observations.astype(np.float32), ds.actions.astype(np.float32)

    placed = sharding.shard_batch(xs, mesh)
    assert placed.sharding.spec == P("data"), placed.sharding
    shards = placed.addressable_shards
    assert len({s.device for s in shards}) == N_DEV
    assert all(s.data.shape == (1,) + xs.shape[1:] for s in shards)

    plain, sharded = train.make_train_step(config), sharding.make_sharded_train_step(config, mesh)
    s_plain = _initial_state(config, ds)
    s_shard = sharding.replicate(_initial_state(config, ds), mesh)
    for _ in range(3):
        s_plain, m_plain = plain(s_plain, xs, us)
        s_shard, m_shard = sharded(s_shard, placed, sharding.shard_batch(us, mesh))
        np.testing.assert_allclose(m_shard["loss"], m_plain["loss"], rtol=1e-5)
    leaves = jax.tree.leaves(s_shard.params)
    assert all(
        x.sharding.is_fully_replicated and len(x.sharding.device_set) == N_DEV for x in leaves
    )
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
        jax.device_get(s_shard.params),
        jax.device_get(s_plain.params),
    )
    assert int(s_shard.step) == 3
    # The update moved the params (else equality above would be vacuous).
    p0 = jax.device_get(_initial_state(config, ds).params)
    assert any(
        not np.allclose(a, b)
        for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(s_plain.params), strict=True)
    )

    try:
        sharding.shard_batch(xs[:3], mesh)
    except ValueError as e:
        assert "does not divide over 4 devices" in str(e), e
    else:
        raise AssertionError("shard_batch accepted a batch of 3 on 4 devices")

    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(8, 3)).astype(np.float32)
    u = rng.normal(size=(8, 5, 3)).astype(np.float32)
    got = sharding.sharded_mjx_rollout(0.9, x0, u, mesh, rollout_fn=_standin_rollout)
    want = np.asarray(jax.jit(_standin_rollout, static_argnums=0)(0.9, x0, u))
    assert isinstance(got, np.ndarray)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    if "--mjx" in sys.argv:
        _mjx_check(mesh)
    print("OK")


def _mjx_check(mesh):
    import jax

    import envs
    from preco_jax import collect, policies

    env = envs.make("mpl_hand").for_shape(0)
    targets, acts = collect.draw_episodes(
        env, policies.make_policy("grasp", env, 6), 0, 0, N_DEV, 6
    )
    obs, con = sharding.sharded_mjx_rollout(env, targets, acts, mesh)
    obs_1, con_1 = jax.device_get(collect._mjx_rollout_jit(env, targets, acts))
    np.testing.assert_allclose(obs, obs_1, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(con, con_1)
    print("MJX OK")


def test_sharded_matches_unsharded_on_4_cpu_devices():
    mjx = os.environ.get("PRECO_TEST_MJX_SHARDING") == "1"
    env = {
        **os.environ,
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={N_DEV}",
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join(filter(None, (ROOT, os.environ.get("PYTHONPATH")))),
    }
    r = subprocess.run(
        [sys.executable, os.path.abspath(__file__)] + (["--mjx"] if mjx else []),
        env=env,
        capture_output=True,
        text=True,
        timeout=600 if mjx else 300,
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), (
        r.stdout[-3000:] + r.stderr[-3000:]
    )
    assert ("MJX OK" in r.stdout) == mjx


@pytest.mark.parametrize("n,count", [(0, 3), (7, 1), (10, 3), (2, 4), (64, 8)])
def test_process_shard_partitions_range(n, count):
    parts = [range(n)[sharding.process_shard(n, i, count)] for i in range(count)]
    assert [i for p in parts for i in p] == list(range(n))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_process_shard_rejects_bad_index():
    with pytest.raises(ValueError, match="outside"):
        sharding.process_shard(10, 3, 3)


def test_initialize_distributed_is_a_no_op_without_settings(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(k, raising=False)
    assert sharding.initialize_distributed() is False


if __name__ == "__main__":
    _multi_device_checks()
