"""Sharding: the 4-device sharded train program and ``train.train`` match one device; the
sharded collection path pads and unpads; process shares and errors.

The suite runs on 4 fake CPU devices (``tests/conftest.py`` sets
``--xla_force_host_platform_device_count`` before JAX starts), so these run in-process.

By default the MJX hand rollout is NOT run: its two compiles (sharded and plain) take
~130 s on a 2-core CPU. The sharded-vs-unsharded rollout checks run
``sharded_mjx_rollout`` with a cheap stand-in rollout function (a vmapped linear
``lax.scan``), which exercises the same placing, jit and gather code but no physics. Set
``PRECO_TEST_MJX_SHARDING=1`` to also compare the real MJX rollout (4 episodes, 6 steps),
and ``rollout.mjx_rollout_by_shape`` on 3 of them (padded to 4).
"""

import dataclasses
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from preco_jax import data, sharding, synthetic
from preco_jax.collection import rollout
from preco_jax.config import get_preset
from preco_jax.model.preco import make_preco
from preco_jax.training import program, seeds, train

N_DEV = 4
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# test_train.py's model and data shapes.
CFG = get_preset("tiny")
PRECO = make_preco(CFG)  # jitted steps are cached per model object: they compile once here


@pytest.fixture(scope="module")
def splits():
    ds = synthetic.generate(synthetic.SyntheticConfig(num_episodes=40, episode_length=20), seed=3)
    return data.split(ds, 0.1, seed=0)


@pytest.fixture(scope="module")
def mesh():
    assert jax.device_count() == N_DEV, (
        f"expected {N_DEV} fake CPU devices from tests/conftest.py, got {jax.devices()}"
    )
    return sharding.data_mesh()


def _initial_state(ds):
    from preco_jax.model.preco import compute_normalizer

    return train.init_state(PRECO, 0, compute_normalizer(ds.observations, ds.actions))


def _standin_rollout(decay, targets, actions):
    """Stand-in for ``rollout.mjx_rollout``: x_{t+1} = decay x_t + u_t from x_0 = target."""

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


def test_shard_batch_puts_one_slice_on_each_device(mesh, splits):
    xs = splits[0].observations[: 2 * N_DEV]
    placed = sharding.shard_batch(xs, mesh)
    assert placed.sharding.spec == P("data"), placed.sharding
    shards = placed.addressable_shards
    assert len({s.device for s in shards}) == N_DEV
    assert all(s.data.shape == (2,) + xs.shape[1:] for s in shards)
    with pytest.raises(ValueError, match="does not divide over 4 devices"):
        sharding.shard_batch(xs[:3], mesh)


def test_sharded_train_program_matches_one_device(mesh, splits):
    """A call of 3 steps with each batch split over 4 devices ends where one device does,
    with the state replicated on every device."""
    train_ds = splits[0]
    state = seeds.stack([_initial_state(train_ds)])
    data = program.TrainData(
        train_ds.observations, train_ds.actions, np.asarray([train_ds.num_episodes], np.int32)
    )
    one = sharding.data_mesh(jax.devices()[:1])
    runs = {}
    for name, m in (("one", one), ("all", mesh)):
        chunk = program.make_chunk(PRECO, 3, True, m)
        runs[name] = chunk(sharding.replicate(state, m), sharding.replicate(data, m))
    (s_1, m_1), (s_4, m_4) = runs["one"], runs["all"]
    np.testing.assert_allclose(m_4["loss"], m_1["loss"], rtol=1e-5)
    leaves = jax.tree.leaves(s_4.params)
    assert all(
        x.sharding.is_fully_replicated and len(x.sharding.device_set) == N_DEV for x in leaves
    )
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
        jax.device_get(s_4.params),
        jax.device_get(s_1.params),
    )
    assert np.asarray(s_4.step).tolist() == [3]
    # The update moved the params (else equality above would be vacuous).
    p0 = jax.device_get(state.params)
    assert any(
        not np.allclose(a, b)
        for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(s_1.params), strict=True)
    )


def test_sharded_rollout_matches_unsharded(mesh):
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(8, 3)).astype(np.float32)
    u = rng.normal(size=(8, 5, 3)).astype(np.float32)
    got = rollout.sharded_mjx_rollout(0.9, x0, u, mesh, rollout_fn=_standin_rollout)
    want = np.asarray(jax.jit(_standin_rollout, static_argnums=0)(0.9, x0, u))
    assert isinstance(got, np.ndarray)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_train_on_4_devices_ends_where_one_device_does(mesh, splits, tmp_path):
    train_ds, test_ds = splits
    kw = {"num_steps": 3, "checkpoint_every": 3, "eval_every": 3, "log_every": 3}
    runs, logs = {}, {}
    for name, devices in (("one", jax.devices()[:1]), ("all", None)):
        logs[name] = []
        runs[name] = train.train(
            PRECO,
            train_ds,
            test_ds,
            str(tmp_path / name),
            log=logs[name].append,
            devices=devices,
            **kw,
        )
    assert any("on 1 device (cpu)" in s for s in logs["one"]), logs["one"]
    assert any("on 4 devices (cpu)" in s for s in logs["all"]), logs["all"]
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
        runs["all"].params,
        runs["one"].params,
    )
    np.testing.assert_allclose(
        runs["all"].test_metrics[0]["loss"], runs["one"].test_metrics[0]["loss"], rtol=1e-5
    )
    with pytest.raises(train.TrainingError) as e:
        train.train(
            make_preco(get_preset("tiny", batch_size=6)),
            train_ds,
            test_ds,
            str(tmp_path / "bad"),
            num_steps=1,
        )
    assert "batch_size=6" in str(e.value) and "4 devices" in str(e.value)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "bad").exists()  # refused before writing


def test_rollout_by_shape_pads_each_class_to_the_devices(mesh, monkeypatch):
    """``rollout.mjx_rollout_by_shape`` on 4 devices: sub-batches of 3, 2, 2 episodes are
    padded to 4, and the output is each episode's own rollout through its class's model."""
    rng = np.random.default_rng(1)
    classes = np.array([0, 1, 2, 0, 1, 2, 0])
    x0 = rng.normal(size=(7, 2)).astype(np.float32)
    u = rng.normal(size=(7, 5, 2)).astype(np.float32)
    want = np.concatenate(
        [
            np.asarray(_standin_hand_rollout(_FakeHand(int(k)), x0[i : i + 1], u[i : i + 1])[0])
            for i, k in enumerate(classes)
        ]
    )
    monkeypatch.setattr(rollout, "mjx_rollout", _standin_hand_rollout)  # looked up per call
    obs, con = rollout.mjx_rollout_by_shape(_FakeHand(), x0, u, classes)
    assert obs.shape == (7, 5, 2) and con.shape == (7, 5), (obs.shape, con.shape)
    np.testing.assert_allclose(obs, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(con, obs[..., 0] > 0)


@pytest.mark.skipif(
    os.environ.get("PRECO_TEST_MJX_SHARDING") != "1",
    reason="two MJX hand compiles (~130 s on a 2-core CPU); set PRECO_TEST_MJX_SHARDING=1",
)
def test_sharded_mjx_rollout_matches_one_device(mesh):
    import envs
    from preco_jax.collection import collect, policies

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
    from preco_jax.collection import collect

    env = envs.make("mpl_hand")

    def run(out, **kw):  # chunks of 1 episode: one compile of the episode draw
        return collect.collect(
            env, "grasp", 3, 5, "mujoco", 2, out, chunk_size=1, log=lambda s: None, **kw
        )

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
        "import preco_jax.collection.collect, preco_jax.diagnostics.probe_training, preco_jax.control.closed_loop\n"
        "s = socket.socket(); s.bind(('localhost', 0)); port = s.getsockname()[1]; s.close()\n"
        "from preco_jax import sharding\n"
        "assert sharding.initialize_distributed(f'localhost:{port}', 1, 0)\n"
        "import jax; assert jax.process_count() == 1; print('OK')\n"
    )
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join(filter(None, (ROOT, os.environ.get("PYTHONPATH")))),
    }
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-3000:]
