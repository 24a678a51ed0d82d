"""Dataset format: round trip, atomic writes, and one clear error per malformed input."""

import dataclasses
import os
import zipfile

import numpy as np
import pytest

from preco_jax import data


def _dataset(n=4, t=5, d=6, a=2, seed=0):
    rng = np.random.default_rng(seed)
    return data.Dataset(
        observations=rng.normal(size=(n, t, d)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(n, t, a)).astype(np.float32),
        contact=rng.uniform(size=(n, t)) > 0.5,
        labels={
            "shape_class": rng.integers(0, 3, n).astype(np.int32),
            "size": rng.uniform(size=(n, 3)).astype(np.float32),
        },
        sensor_names=tuple(f"s{i}" for i in range(d)),
        meta={"policy": "grasp", "seed": 3},
    )


def test_round_trip(tmp_path):
    ds = _dataset()
    path = tmp_path / "d.npz"
    data.save(path, ds)
    back = data.load(path)
    np.testing.assert_array_equal(back.observations, ds.observations)
    np.testing.assert_array_equal(back.actions, ds.actions)
    np.testing.assert_array_equal(back.contact, ds.contact)
    np.testing.assert_array_equal(back.labels["size"], ds.labels["size"])
    assert back.sensor_names == ds.sensor_names
    assert back.meta["policy"] == "grasp" and back.meta["format_version"] == data.FORMAT_VERSION
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: dict(observations=d.observations[0]), "observations must be"),
        (lambda d: dict(actions=d.actions[:, :-1]), "actions must be"),
        (lambda d: dict(contact=d.contact[:, :-1]), "contact must be"),
        (lambda d: dict(contact=d.contact.astype(np.int8)), "contact must be bool"),
        (
            lambda d: dict(
                observations=np.where(np.arange(6) == 2, np.nan, d.observations).astype(np.float32)
            ),
            "non-finite",
        ),
        (lambda d: dict(actions=d.actions.astype(np.int32)), "floating point"),
        (lambda d: dict(labels={"size": d.labels["size"]}), "shape_class"),
        (
            lambda d: dict(labels={**d.labels, "shape_class": d.labels["shape_class"][:-1]}),
            "leading size",
        ),
        (
            lambda d: dict(
                labels={**d.labels, "shape_class": d.labels["shape_class"].astype(np.float32)}
            ),
            "integer",
        ),
        (lambda d: dict(sensor_names=d.sensor_names[:-1]), "sensor_names"),
        (lambda d: dict(meta={"format_version": 99}), "format_version 99"),
    ],
)
def test_validation_errors(tmp_path, change, message):
    ds = _dataset()
    bad = dataclasses.replace(ds, **change(ds))
    with pytest.raises(data.DatasetError, match=message):
        data.save(tmp_path / "bad.npz", bad)
    assert not os.path.exists(tmp_path / "bad.npz")


def test_load_errors(tmp_path):
    path = tmp_path / "d.npz"
    data.save(path, _dataset())
    with pytest.raises(data.DatasetError, match="no such dataset"):
        data.load(tmp_path / "missing.npz")
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(data.DatasetError, match="truncated or corrupt"):
        data.load(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(data.DatasetError, match="truncated or corrupt"):
        data.load(tmp_path / "junk.npz")
    # A file missing a required array.
    with zipfile.ZipFile(path) as z, zipfile.ZipFile(tmp_path / "nokey.npz", "w") as out:
        for item in z.namelist():
            if item != "contact.npy":
                out.writestr(item, z.read(item))
    with pytest.raises(data.DatasetError, match="missing required key.*contact"):
        data.load(tmp_path / "nokey.npz")
    # An object array (would need pickle) is refused, not executed.
    arrays = dict(np.load(path))
    arrays["meta"] = np.array([{"a": 1}], dtype=object)
    np.savez(tmp_path / "obj.npz", **arrays)
    with pytest.raises(data.DatasetError):
        data.load(tmp_path / "obj.npz")
    assert isinstance(data.DatasetError("x"), ValueError)


def test_failed_write_keeps_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "d.npz"
    data.save(path, _dataset(seed=1))
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        data.save(path, _dataset(seed=2))
    assert path.read_bytes() == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def test_split_is_by_episode_and_deterministic():
    ds = _dataset(n=20)
    ds = dataclasses.replace(ds, labels={**ds.labels, "episode_index": np.arange(20)})
    train, test = data.split(ds, 0.25, seed=1)
    a, b = set(train.labels["episode_index"]), set(test.labels["episode_index"])
    assert len(b) == 5 and not a & b and a | b == set(range(20))
    train2, _ = data.split(ds, 0.25, seed=1)
    np.testing.assert_array_equal(train.observations, train2.observations)
    with pytest.raises(data.DatasetError, match="test_fraction"):
        data.split(ds, 1.5, seed=0)


def test_concatenate():
    a, b = _dataset(n=2, seed=0), _dataset(n=3, seed=1)
    c = data.concatenate([a, b])
    assert c.num_episodes == 5
    np.testing.assert_array_equal(c.observations[2:], b.observations)
    with pytest.raises(data.DatasetError):
        data.concatenate([a, dataclasses.replace(b, sensor_names=tuple("abcdef"))])
    # As noise-policy data lacks grasp data's phase label: joined for dynamics training, only
    # the common keys stay.
    b_less = dataclasses.replace(b, labels={"shape_class": b.labels["shape_class"]})
    with pytest.raises(data.DatasetError, match="label keys"):
        data.concatenate([a, b_less])
    j = data.concatenate([a, b_less], common_labels=True)
    assert set(j.labels) == {"shape_class"} and j.num_episodes == 5
    short = dataclasses.replace(
        b, observations=b.observations[:, :-1], actions=b.actions[:, :-1], contact=b.contact[:, :-1]
    )
    with pytest.raises(data.DatasetError, match="episode lengths"):
        data.concatenate([a, short])
