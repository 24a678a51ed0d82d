"""Dataset format: round trip, atomic writes, and one clear error per malformed input."""

import dataclasses
import io
import json
import os
import warnings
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
            "phase": rng.integers(0, 4, (n, t)).astype(np.int8),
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
    assert back.labels.keys() == ds.labels.keys()
    for k, v in ds.labels.items():
        np.testing.assert_array_equal(back.labels[k], v)
        assert back.labels[k].dtype == v.dtype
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
        (lambda d: dict(sensor_names=tuple(range(6))), "sensor_names must be strings, got int"),
        (
            lambda d: dict(labels={**d.labels, "shape_class": np.array([0, 1, 2, 3], np.int32)}),
            "outside 0..2",
        ),
        (
            lambda d: dict(labels={**d.labels, "phase": d.labels["phase"][:, :-1]}),
            r"'phase' must be \[4, 5\]",
        ),
        (lambda d: dict(labels={**d.labels, "phase": d.labels["phase"] - 1}), "outside 0..3"),
        (lambda d: dict(meta={"format_version": 99}), "format_version 99"),
        (lambda d: dict(meta={"format_version": "1"}), "format_version '1'"),
        (lambda d: dict(meta={"format_version": 1.0}), "format_version 1.0"),
        (lambda d: dict(meta={"format_version": True}), "format_version True"),
        (
            lambda d: dict(
                observations=d.observations[:0],
                actions=d.actions[:0],
                contact=d.contact[:0],
                labels={k: v[:0] for k, v in d.labels.items()},
            ),
            "no episodes",
        ),
        (
            lambda d: dict(
                observations=d.observations[:, :0],
                actions=d.actions[:, :0],
                contact=d.contact[:, :0],
                labels={"shape_class": d.labels["shape_class"]},
            ),
            "episodes of zero time steps",
        ),
        (lambda d: dict(observations=d.observations[..., :0], sensor_names=()), "no sensor values"),
    ],
)
def test_validation_errors(tmp_path, change, message):
    ds = _dataset()
    bad = dataclasses.replace(ds, **change(ds))
    with pytest.raises(data.DatasetError, match=message):
        data.save(tmp_path / "bad.npz", bad)
    assert not os.path.exists(tmp_path / "bad.npz")


def _good_file(tmp_path):
    path = tmp_path / "good.npz"
    data.save(path, _dataset())
    return path


def _arrays(tmp_path, **changes):
    """A dataset file of the good arrays with ``changes`` (key -> array, or None to drop)."""
    with np.load(_good_file(tmp_path)) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays) if callable(v) else v
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def _meta(**changes):
    return lambda a: np.asarray(json.dumps({**json.loads(str(a["meta"])), **changes}))


def _bytes(content):
    def write(tmp_path):
        path = tmp_path / "bad.npz"
        path.write_bytes(content(_good_file(tmp_path).read_bytes()))
        return path

    return write


def _zip(*members, replace=True):
    """The good file's members plus ``members`` (name, bytes), replacing those of the same
    name unless not ``replace``."""

    def write(tmp_path):
        path = tmp_path / "bad.npz"
        replaced = {name for name, _ in members} if replace else set()
        with zipfile.ZipFile(_good_file(tmp_path)) as z, zipfile.ZipFile(path, "w") as out:
            for item in z.namelist():
                if item not in replaced:
                    out.writestr(item, z.read(item))
            with warnings.catch_warnings():  # zipfile warns on the duplicate-name case
                warnings.simplefilter("ignore")
                for name, content in members:
                    out.writestr(name, content)
        return path

    return write


def _npy_header(shape, descr="<f4", payload=b"\0" * 16):
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + payload


def _npy(array):
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _corrupt_middle(raw):
    raw = bytearray(raw)
    raw[len(raw) // 3] ^= 0xFF  # inside the observations member: its CRC no longer matches
    return bytes(raw)


N, T = 4, 5
LOAD_ERRORS = {
    "missing file": (lambda p: p / "missing.npz", "no such dataset"),
    "truncated": (_bytes(lambda raw: raw[: len(raw) // 2]), "truncated or corrupt"),
    "corrupt member": (_bytes(_corrupt_middle), "truncated or corrupt"),
    "plain .npy": (
        _bytes(lambda raw: _npy(np.zeros((N, T, 6), np.float32))),
        "a single .npy array, not an .npz dataset",
    ),
    "text": (_bytes(lambda raw: b"episode,obs\n0,1.5\n"), "not an .npz dataset"),
    "empty": (_bytes(lambda raw: b""), "not an .npz dataset .*empty"),
    "missing key": (lambda p: _arrays(p, contact=None), "missing required key.*contact"),
    "object member": (
        lambda p: _arrays(p, meta=np.array([{"a": 1}], dtype=object)),
        "'meta.npy' is an object array",
    ),
    "structured member": (
        lambda p: _arrays(p, **{"label/size": np.zeros(N, [("a", "f4"), ("b", "i4")])}),
        "not a plain array",
    ),
    "non-npy member": (_zip(("notes.txt", b"hello")), "'notes.txt' is not a .npy array"),
    "garbage .npy member": (_zip(("contact.npy", b"hello")), "'contact.npy' is not a .npy"),
    "duplicate member": (
        _zip(("contact.npy", _npy(np.zeros((N, T), bool))), replace=False),
        "appears twice",
    ),
    "absurd shape": (
        _zip(("observations.npy", _npy_header((10**6, 10**6)))),
        r"declares shape \(1000000, 1000000\) float32 \(4000000000000 bytes\)",
    ),
    "shape larger than data": (
        _zip(("contact.npy", _npy_header((N, T + 1), "|b1", b"\0" * (N * T)))),
        r"declares shape \(4, 6\)",
    ),
    "int sensor names": (
        lambda p: _arrays(p, sensor_names=np.arange(6)),
        "sensor_names must be a .D. array of strings, got int64",
    ),
    "meta not a string": (lambda p: _arrays(p, meta=np.asarray(3)), "meta must be a JSON string"),
    "meta not an object": (lambda p: _arrays(p, meta=np.asarray("[1]")), "JSON object"),
    "phase [N]": (
        lambda p: _arrays(p, **{"label/phase": np.zeros(N, np.int8)}),
        r"label 'phase' must be \[4, 5\]",
    ),
    "phase [N, T+1]": (
        lambda p: _arrays(p, **{"label/phase": np.zeros((N, T + 1), np.int8)}),
        r"label 'phase' must be \[4, 5\]",
    ),
    "label not leading with N": (
        lambda p: _arrays(p, **{"label/size": np.zeros((3, N), np.float32)}),
        "label 'size' must have leading size 4",
    ),
    "scalar label": (
        lambda p: _arrays(p, **{"label/yaw": np.float32(0.1)}),
        "label 'yaw' must have leading size 4",
    ),
    "shape_class 3": (
        lambda p: _arrays(p, **{"label/shape_class": np.array([0, 1, 3, 2], np.int32)}),
        r"'shape_class' is 3 at index \(2,\), outside 0..2",
    ),
    "shape_class -1": (
        lambda p: _arrays(p, **{"label/shape_class": np.array([0, -1, 1, 2], np.int32)}),
        "'shape_class' is -1 .* outside 0..2",
    ),
    "phase 4": (
        lambda p: _arrays(p, **{"label/phase": np.full((N, T), 4, np.int8)}),
        "'phase' is 4 at index .0, 0., outside 0..3",
    ),
    "float phase": (
        lambda p: _arrays(p, **{"label/phase": np.zeros((N, T), np.float32)}),
        "'phase' must be integer",
    ),
    "no format_version": (
        lambda p: _arrays(p, meta=np.asarray('{"policy": "grasp"}')),
        "lacks format_version",
    ),
    'format_version "1"': (
        lambda p: _arrays(p, meta=_meta(format_version="1")),
        "format_version '1' unsupported",
    ),
    "format_version 1.0": (
        lambda p: _arrays(p, meta=_meta(format_version=1.0)),
        "format_version 1.0 unsupported",
    ),
    "format_version true": (
        lambda p: _arrays(p, meta=_meta(format_version=True)),
        "format_version True unsupported",
    ),
    "format_version 2": (
        lambda p: _arrays(p, meta=_meta(format_version=2)),
        "format_version 2 unsupported",
    ),
}


@pytest.mark.parametrize("case", LOAD_ERRORS, ids=list(LOAD_ERRORS))
def test_load_refuses_malformed_files(tmp_path, case):
    write, message = LOAD_ERRORS[case]
    path = write(tmp_path)
    with pytest.raises(data.DatasetError, match=message) as e:
        data.load(path)
    text = str(e.value)
    assert text.startswith(str(path)) and "\n" not in text  # one line naming the file
    assert "allow_pickle" not in text
    assert isinstance(e.value, ValueError)


def test_label_constants_match_the_hand_and_the_grasp_policy():
    from envs.mpl_hand_model import SHAPE_NAMES
    from preco_jax.collection.policies import PHASES

    assert data.NUM_SHAPE_CLASSES == len(SHAPE_NAMES) and data.NUM_PHASES == len(PHASES)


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


def test_split_is_stratified_by_shape():
    """Classes of 30 / 12 / 18 episodes give 5 / 2 / 3 test episodes at a sixth, whatever
    the seed: the test split's class frequencies are the data's."""
    n = 60
    cls = np.repeat([0, 1, 2], [30, 12, 18]).astype(np.int32)
    ds = _dataset(n=n)
    ds = dataclasses.replace(
        ds, labels={**ds.labels, "shape_class": cls, "episode_index": np.arange(n)}
    )
    for seed in range(5):
        train, test = data.split(ds, 1 / 6, seed)
        assert np.bincount(test.labels["shape_class"], minlength=3).tolist() == [5, 2, 3]
        idx = np.concatenate([train.labels["episode_index"], test.labels["episode_index"]])
        assert sorted(idx.tolist()) == list(range(n))
        assert np.all(np.diff(train.labels["episode_index"]) > 0)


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
