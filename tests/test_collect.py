"""Collection: deterministic per episode, chunk-size independent, resumable, and the binary."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import envs
from preco_jax import data
from preco_jax.collection import collect


@pytest.fixture(scope="module")
def env():
    return envs.make("mpl_hand")


def _run(env, out, chunk, n=6, t=20, log=lambda s: None):
    return collect.collect(env, "grasp", n, t, "mujoco", 3, str(out), chunk_size=chunk, log=log)


def test_chunking_does_not_change_data(env, tmp_path):
    a = _run(env, tmp_path / "a.npz", chunk=6)
    b = _run(env, tmp_path / "b.npz", chunk=4)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.labels["shape_class"], b.labels["shape_class"])
    assert not os.path.exists(str(tmp_path / "a.npz") + ".parts")
    loaded = data.load(tmp_path / "a.npz")
    assert loaded.meta["policy"] == "grasp" and loaded.meta["seed"] == 3 and loaded.meta["backend"] == "mujoco"
    assert loaded.observations.shape == (6, 20, 132) and loaded.labels["phase"].shape == (6, 20)
    assert loaded.sensor_names == env.sensor_names


def test_resume_after_kill(env, tmp_path):
    ref = _run(env, tmp_path / "ref.npz", chunk=2)
    out = str(tmp_path / "run.npz")
    # A killed run: the spec and the first chunk are on disk, nothing else.
    parts = out + ".parts"
    os.makedirs(parts)
    meta = {
        "env": "mpl_hand", "env_config": repr(env.config), "policy": "grasp", "seed": 3, "backend": "mujoco",
        "episode_length": 20, "num_episodes": 6, "chunk_size": 2, "control_period_s": env.dt,
    }  # fmt: skip
    with open(os.path.join(parts, "spec.json"), "w") as f:
        json.dump(meta, f)
    data.save(os.path.join(parts, "chunk_00000.npz"), collect.collect_chunk(env, "grasp", "mujoco", 3, 0, 2, 20))
    lines = []
    resumed = _run(env, out, chunk=2, log=lines.append)
    assert any("already done" in s for s in lines)
    np.testing.assert_array_equal(resumed.observations, ref.observations)


def test_resume_refuses_other_collection(env, tmp_path):
    out = str(tmp_path / "x.npz")
    os.makedirs(out + ".parts")
    with open(out + ".parts/spec.json", "w") as f:
        json.dump({"policy": "indnoise"}, f)
    with pytest.raises(ValueError, match="different collection"):
        _run(env, out, chunk=2)


def test_damaged_chunk_is_reported(env, tmp_path):
    out = str(tmp_path / "y.npz")
    _run(env, tmp_path / "warm.npz", chunk=2)  # nothing shared, just the same env
    os.makedirs(out + ".parts")
    meta = {
        "env": "mpl_hand", "env_config": repr(env.config), "policy": "grasp", "seed": 3, "backend": "mujoco",
        "episode_length": 20, "num_episodes": 6, "chunk_size": 2, "control_period_s": env.dt,
    }  # fmt: skip
    with open(out + ".parts/spec.json", "w") as f:
        json.dump(meta, f)
    with open(out + ".parts/chunk_00000.npz", "wb") as f:
        f.write(b"PK\x03\x04 truncated")
    with pytest.raises(data.DatasetError, match="chunk_00000"):
        _run(env, out, chunk=2)


def test_collect_binary_rejects_bad_flags(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "experiments.collect", "--policy=dance", f"--out={tmp_path}/z.npz"],
        capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)),
    )  # fmt: skip
    assert r.returncode != 0 and "policy" in r.stderr
