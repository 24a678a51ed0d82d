"""Sharding: the 4-device sharded train step and ``train.train`` match one device; the
sharded collection path pads and unpads; process shares and errors.

The multi-device checks need ``--xla_force_host_platform_device_count=4`` before JAX starts,
but pytest's process already has JAX up with one CPU device, so they run in a subprocess:
this file run as a script (``python tests/test_sharding.py``) does them and prints ``OK``.

By default the MJX hand rollout is NOT run: its two compiles (sharded and plain) take
~130 s on a 2-core CPU. The default sharded-vs-unsharded rollout check runs
``sharded_mjx_rollout`` with a cheap stand-in rollout function (a vmapped linear
``lax.scan``), which exercises the same placing, jit and gather code but no physics. Set
``PRECO_TEST_MJX_SHARDING=1`` to also compare the real MJX rollout (4 episodes, 6 steps),
and ``rollout.mjx_rollout_by_shape`` on 3 of them (padded to 4).
"""

import dataclasses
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

    from preco_jax.model.preco import compute_normalizer
    from preco_jax.training import train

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
    """Stand-in for ``rollout.mjx_rollout``: x_{t+1} = decay x_t + u_t from x_0 = target."""
    import jax

    def one(x0, us):
        def body(x, u):
            x = decay * x + u
            return x, x

        return jax.lax.scan(body, x0, us)[1]

    return jax.vmap(one)(targets, actions)


@dataclasses.dataclass(frozen=True)
class _FakeHand:
    """What ``rollout.mjx_rollout_by_shape`` uses of the hand, for a stand-in rollout."""

    shape: int = -1
    observation_size: int = 2

    def for_shape(self, k):
        return dataclasses.replace(self, shape=k)


def _standin_hand_rollout(env, targets, actions):
    """Stand-in for ``rollout.mjx_rollout``: obs [N, T, 2] depend on the class model used."""
    obs = _standin_rollout(0.9, targets, actions) + env.shape
    return obs, obs[..., 0] > 0


def _train_checks():
    """``train.train`` on all 4 devices ends where the same run on one device does."""
    import tempfile

    import jax

    from preco_jax import data, synthetic
    from preco_jax.config import get_preset
    from preco_jax.training import train

    config = get_preset("tiny", batch_size=N_DEV)  # the config _multi_device_checks compiled
    ds = synthetic.generate(synthetic.SyntheticConfig(num_episodes=12, episode_length=12))
    train_ds, test_ds = data.split(ds, 0.25, seed=0)
    kw = {"num_steps": 3, "checkpoint_every": 3, "eval_every": 3, "log_every": 3}
    with tempfile.TemporaryDirectory() as tmp:
        runs, logs = {}, {}
        for name, devices in (("one", jax.devices()[:1]), ("all", None)):
            logs[name] = []
            runs[name] = train.train(config, train_ds, test_ds, os.path.join(tmp, name),
                                     log=logs[name].append, devices=devices, **kw)  # fmt: skip
        assert "training on 1 device (cpu)" in logs["one"], logs["one"]
        assert "training on 4 devices (cpu)" in logs["all"], logs["all"]
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
            runs["all"].params,
            runs["one"].params,
        )
        np.testing.assert_allclose(
            runs["all"].test_metrics["loss"], runs["one"].test_metrics["loss"], rtol=1e-5
        )
        try:
            train.train(get_preset("tiny", batch_size=6), train_ds, test_ds,
                        os.path.join(tmp, "bad"), num_steps=1)  # fmt: skip
        except train.TrainingError as e:
            assert "batch_size=6" in str(e) and "4 devices" in str(e) and "\n" not in str(e), e
        else:
            raise AssertionError("train.train accepted batch_size=6 on 4 devices")
        assert not os.path.exists(os.path.join(tmp, "bad"))  # refused before writing


def _collect_checks():
    """``rollout.mjx_rollout_by_shape`` on 4 devices: sub-batches of 3, 2, 2 episodes are
    padded to 4, and the output is each episode's own rollout through its class's model."""
    from preco_jax.collection import rollout

    rng = np.random.default_rng(1)
    classes = np.array([0, 1, 2, 0, 1, 2, 0])
    x0 = rng.normal(size=(7, 2)).astype(np.float32)
    u = rng.normal(size=(7, 5, 2)).astype(np.float32)
    real = rollout.mjx_rollout
    rollout.mjx_rollout = _standin_hand_rollout  # the sharded path looks it up per call
    try:
        obs, con = rollout.mjx_rollout_by_shape(_FakeHand(), x0, u, classes)
    finally:
        rollout.mjx_rollout = real
    want = np.concatenate(
        [
            np.asarray(_standin_hand_rollout(_FakeHand(int(k)), x0[i : i + 1], u[i : i + 1])[0])
            for i, k in enumerate(classes)
        ]
    )
    assert obs.shape == (7, 5, 2) and con.shape == (7, 5), (obs.shape, con.shape)
    np.testing.assert_allclose(obs, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(con, obs[..., 0] > 0)


def _multi_device_checks():
    import jax
    from jax.sharding import PartitionSpec as P

    from preco_jax import synthetic
    from preco_jax.config import get_preset
    from preco_jax.training import train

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

    plain, sharded = train.make_train_step(config), train.make_sharded_train_step(config, mesh)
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

    from preco_jax.collection import rollout

    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(8, 3)).astype(np.float32)
    u = rng.normal(size=(8, 5, 3)).astype(np.float32)
    got = rollout.sharded_mjx_rollout(0.9, x0, u, mesh, rollout_fn=_standin_rollout)
    want = np.asarray(jax.jit(_standin_rollout, static_argnums=0)(0.9, x0, u))
    assert isinstance(got, np.ndarray)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    _train_checks()
    _collect_checks()
    if "--mjx" in sys.argv:
        _mjx_check(mesh)
    print("OK")


def _mjx_check(mesh):
    import jax

    import envs
    from preco_jax.collection import collect, policies, rollout

    env = envs.make("mpl_hand").for_shape(0)
    targets, acts = collect.draw_episodes(
        env, policies.make_policy("grasp", env, 6), 0, 0, N_DEV, 6
    )
    obs, con = rollout.sharded_mjx_rollout(env, targets, acts, mesh)
    obs_1, con_1 = jax.device_get(rollout.mjx_rollout_jit(env, targets, acts))
    np.testing.assert_allclose(obs, obs_1, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(con, con_1)
    # The collection path: 3 episodes padded to 4 (same shapes, so no new compile).
    first3 = jax.tree.map(lambda x: x[:3], targets)
    classes = collect.episode_shape_classes(env, 0, 3)
    obs_3, con_3 = rollout.mjx_rollout_by_shape(env, first3, acts[:3], classes)
    np.testing.assert_allclose(obs_3, obs_1[:3], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(con_3, con_1[:3])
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


def test_process_shares_of_a_collection_merge_into_the_one_process_dataset(tmp_path):
    import envs
    from preco_jax import data
    from preco_jax.collection import collect

    env = envs.make("mpl_hand")

    def run(out, **kw):  # chunks of 1 episode: one compile of the episode draw
        return collect.collect(env, "grasp", 3, 5, "mujoco", 2, out, chunk_size=1,
                               log=lambda s: None, **kw)  # fmt: skip

    whole = str(tmp_path / "whole.npz")
    run(whole)
    out = str(tmp_path / "x.npz")
    for i in range(2):
        part = run(collect.process_path(out, i, 2), episodes=sharding.process_shard(3, i, 2))
        assert part.meta["episode_range"] == [[0, 1], [1, 3]][i]
        assert part.labels["episode_index"].tolist() == [[0], [1, 2]][i]
    assert collect.process_path(out, 1, 2) == str(tmp_path / "x.proc1of2.npz")
    collect.merge_process_files(out, 2, log=lambda s: None)
    a, b = data.load(out), data.load(whole)
    for k in ("observations", "actions", "contact"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.labels.keys() == b.labels.keys()
    for k in a.labels:
        np.testing.assert_array_equal(a.labels[k], b.labels[k])
    assert a.meta == b.meta


def test_initialize_distributed_is_a_no_op_without_settings(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(k, raising=False)
    assert sharding.initialize_distributed() is False


def test_binaries_can_start_jax_distributed_after_their_imports():
    # jax.distributed.initialize refuses once any JAX computation ran; a module-level jnp
    # constant anywhere in the import graph would break every multi-host launch.
    code = (
        "import socket, envs, preco_jax, experiments.passive, experiments.distributed_flags\n"
        "import preco_jax.collection.collect, preco_jax.diagnostics.probes, preco_jax.control.closed_loop\n"
        "s = socket.socket(); s.bind(('localhost', 0)); port = s.getsockname()[1]; s.close()\n"
        "from preco_jax import sharding\n"
        "assert sharding.initialize_distributed(f'localhost:{port}', 1, 0)\n"
        "import jax; assert jax.process_count() == 1; print('OK')\n"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join(filter(None, (ROOT, os.environ.get("PYTHONPATH"))))}  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-3000:]


if __name__ == "__main__":
    _multi_device_checks()
