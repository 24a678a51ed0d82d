"""Trajectory datasets: the on-disk format shared by collection, training and diagnostics.

Notation: ``N`` episodes of ``T`` control steps, ``D`` sensor values, ``A`` actions.
``observations[n, t]`` is the sensor reading x_t; ``actions[n, t]`` is the action u_t applied
after x_t was observed (so x_{t+1} is its consequence); ``contact[n, t]`` says whether the
hand touched the target while producing x_t.

Format (version 1): one ``.npz`` file (a zip of ``.npy`` arrays) holding

  observations   float32 [N, T, D]
  actions        float32 [N, T, A]
  contact        bool    [N, T]
  label/<name>   [N, ...] hidden target properties, at least ``label/shape_class`` int32 [N]
                 in 0..NUM_SHAPE_CLASSES-1; ``label/phase`` (scripted grasps) int [N, T]
                 in 0..NUM_PHASES-1
  sensor_names   unicode [D]
  meta           unicode scalar: JSON with format_version (the integer 1), env_config,
                 policy, seed, ...

``load`` reads the zip member by member: each must be a ``.npy`` array of plain numbers,
booleans or strings (never pickled objects, so a file can never run code) whose header
agrees with the bytes stored, checked before anything is allocated, so a forged header
cannot ask for terabytes.

Writes go to a temporary file in the same directory followed by ``os.replace``, so a reader
sees either the old file or the complete new one, never a partial write.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import zipfile
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

FORMAT_VERSION = 1
_REQUIRED = ("observations", "actions", "contact", "sensor_names", "meta", "label/shape_class")

# The hand's target shapes (``envs.mpl_hand_model.SHAPE_NAMES``: box, cylinder, ellipsoid)
# and grasp phases (``collection.policies.PHASES``: open, closing, closed, opening). Copies,
# because importing either module starts JAX and MuJoCo and this one must stay light;
# tests/test_data.py checks that they agree.
NUM_SHAPE_CLASSES = 3
NUM_PHASES = 4

# dtype kinds a member may have: bool, integers, floats, complex, unicode. Anything else
# (objects, which need pickle; structured records; bytes; datetimes) is not dataset data.
_PLAIN_KINDS = "biufcU"
# Deflate cannot expand data by more than about 1032:1; a member claiming more is forged.
_MAX_DEFLATE_RATIO = 1100


class DatasetError(ValueError):
    """A dataset file or object is malformed; the message names the problem."""


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A batch of episodes. Shapes as in the module docstring."""

    observations: np.ndarray
    actions: np.ndarray
    contact: np.ndarray
    labels: Mapping[str, np.ndarray]
    sensor_names: tuple[str, ...]
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_episodes(self) -> int:
        return int(self.observations.shape[0])

    @property
    def episode_length(self) -> int:
        return int(self.observations.shape[1])

    def select(self, index: np.ndarray) -> Dataset:
        """The episodes at ``index`` (an int array or boolean mask over N)."""
        return dataclasses.replace(
            self,
            observations=self.observations[index],
            actions=self.actions[index],
            contact=self.contact[index],
            labels={k: v[index] for k, v in self.labels.items()},
        )


def _is_format_version(v: Any) -> bool:
    return type(v) is int and v == FORMAT_VERSION  # not True, 1.0 or "1"


def validate(ds: Dataset, where: str = "dataset") -> Dataset:
    """Checks shapes, dtypes, finiteness, label ranges and metadata; raises DatasetError
    naming the problem."""
    obs, act, con = ds.observations, ds.actions, ds.contact
    if obs.ndim != 3:
        raise DatasetError(f"{where}: observations must be [N, T, D], got shape {obs.shape}")
    n, t, d = obs.shape
    for count, what in (
        (n, "no episodes"),
        (t, "episodes of zero time steps"),
        (d, "no sensor values"),
    ):
        if count == 0:
            raise DatasetError(f"{where}: {what} (observations have shape {obs.shape})")
    if act.ndim != 3 or act.shape[:2] != (n, t):
        raise DatasetError(f"{where}: actions must be [{n}, {t}, A], got shape {act.shape}")
    if con.shape != (n, t):
        raise DatasetError(f"{where}: contact must be [{n}, {t}], got shape {con.shape}")
    for name, arr in (("observations", obs), ("actions", act)):
        if not np.issubdtype(arr.dtype, np.floating):
            raise DatasetError(f"{where}: {name} must be floating point, got {arr.dtype}")
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise DatasetError(f"{where}: {name} has a non-finite value at index {tuple(bad)}")
    if con.dtype != np.bool_:
        raise DatasetError(f"{where}: contact must be bool, got {con.dtype}")
    if "shape_class" not in ds.labels:
        raise DatasetError(f"{where}: labels lack the required 'shape_class'")
    for k, v in ds.labels.items():
        if v.shape[:1] != (n,):
            raise DatasetError(f"{where}: label '{k}' must have leading size {n}, got {v.shape}")
        if np.issubdtype(v.dtype, np.floating) and not np.all(np.isfinite(v)):
            raise DatasetError(f"{where}: label '{k}' has a non-finite value")
    _check_class_label(ds.labels["shape_class"], "shape_class", (n,), NUM_SHAPE_CLASSES, where)
    if "phase" in ds.labels:
        _check_class_label(ds.labels["phase"], "phase", (n, t), NUM_PHASES, where)
    bad_names = [s for s in ds.sensor_names if not isinstance(s, str)]
    if bad_names:
        raise DatasetError(
            f"{where}: sensor_names must be strings, got {type(bad_names[0]).__name__} "
            f"{bad_names[0]!r}"
        )
    if len(ds.sensor_names) != d:
        raise DatasetError(f"{where}: {len(ds.sensor_names)} sensor_names for {d} sensor values")
    version = ds.meta.get("format_version", FORMAT_VERSION)
    if not _is_format_version(version):
        raise DatasetError(
            f"{where}: format_version {version!r} unsupported (expected the integer "
            f"{FORMAT_VERSION})"
        )
    return ds


def _check_class_label(v: np.ndarray, name: str, shape, num: int, where: str) -> None:
    """An integer class label of ``shape`` with values in 0..num-1."""
    if v.shape != shape:
        raise DatasetError(f"{where}: label '{name}' must be {list(shape)}, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.integer):
        raise DatasetError(f"{where}: label '{name}' must be integer, got {v.dtype}")
    out = (v < 0) | (v >= num)
    if np.any(out):
        bad = np.argwhere(out)[0]
        raise DatasetError(
            f"{where}: label '{name}' is {v[tuple(bad)]} at index {tuple(int(i) for i in bad)},"
            f" outside 0..{num - 1}"
        )


def save(path: str | os.PathLike, ds: Dataset) -> None:
    """Validates ``ds`` and writes it to ``path`` atomically."""
    path = os.fspath(path)
    validate(ds, where=path)
    meta = {**ds.meta, "format_version": FORMAT_VERSION}
    arrays = {
        "observations": np.asarray(ds.observations, np.float32),
        "actions": np.asarray(ds.actions, np.float32),
        "contact": np.asarray(ds.contact, np.bool_),
        "sensor_names": np.asarray(ds.sensor_names, dtype=np.str_),
        "meta": np.asarray(json.dumps(meta, sort_keys=True)),
    }
    arrays.update({f"label/{k}": np.asarray(v) for k, v in ds.labels.items()})
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make the dataset private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load(path: str | os.PathLike) -> Dataset:
    """Reads and validates a dataset; raises DatasetError on any malformed or truncated file."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such dataset file")
    arrays = read_npz(path, _REQUIRED)
    meta_arr, names = arrays["meta"], arrays["sensor_names"]
    if meta_arr.dtype.kind != "U" or meta_arr.ndim != 0:
        raise DatasetError(
            f"{path}: meta must be a JSON string, got {meta_arr.dtype} {meta_arr.shape}"
        )
    try:
        meta = json.loads(str(meta_arr))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: meta is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: meta must be a JSON object")
    if "format_version" not in meta:
        raise DatasetError(f"{path}: meta lacks format_version")
    if names.dtype.kind != "U" or names.ndim != 1:
        raise DatasetError(
            f"{path}: sensor_names must be a [D] array of strings, got {names.dtype} {names.shape}"
        )
    ds = Dataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        contact=arrays["contact"],
        labels={k[len("label/") :]: v for k, v in arrays.items() if k.startswith("label/")},
        sensor_names=tuple(str(s) for s in names),
        meta=meta,
    )
    return validate(ds, where=path)


def read_npz(
    path: str, required: tuple[str, ...] = (), what: str = "dataset"
) -> dict[str, np.ndarray]:
    """The arrays of the ``.npz`` at ``path`` (a ``what``: the error messages' word), each
    member's header checked before reading: no pickled objects, no forged sizes. Raises
    DatasetError (one line) for anything else, a missing ``required`` key included."""
    try:
        return _read_npz(path, required, what)
    except DatasetError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable {what} (truncated or corrupt): {e}") from None


def _read_npz(path: str, required: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        head = f.read(6)
    not_npz = f"not an .npz {what} (a zip of .npy arrays)"
    if head == b"\x93NUMPY":
        raise DatasetError(f"{path}: a single .npy array, {not_npz}")
    if head[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):  # a zip's first entry, or an empty zip
        raise DatasetError(f"{path}: {not_npz}" + ("" if head else " (the file is empty)"))
    arrays = {}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            name = info.filename
            if not name.endswith(".npy"):
                raise DatasetError(f"{path}: member '{name}' is not a .npy array")
            key = name[: -len(".npy")]
            if key in arrays:
                raise DatasetError(f"{path}: member '{name}' appears twice")
            arrays[key] = _read_member(z, info, f"{path}: member '{name}'")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DatasetError(f"{path}: missing required key(s) {', '.join(missing)}")
    return arrays


def _read_member(z: zipfile.ZipFile, info: zipfile.ZipInfo, where: str) -> np.ndarray:
    """One ``.npy`` member: its header must declare a plain dtype and exactly the bytes the
    zip stores, so that a forged shape is refused before numpy allocates it."""
    if info.compress_type == zipfile.ZIP_STORED:
        forged = info.file_size != info.compress_size
    else:
        forged = info.file_size > _MAX_DEFLATE_RATIO * info.compress_size + 1024
    if forged:
        raise DatasetError(
            f"{where}: claims {info.file_size} bytes from {info.compress_size} stored (corrupt)"
        )
    with z.open(info) as f:
        try:
            version = np.lib.format.read_magic(f)
        except ValueError:
            raise DatasetError(f"{where} is not a .npy array") from None
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise DatasetError(f"{where}: unsupported .npy format version {version}")
        header_size = f.tell()
    if dtype.kind not in _PLAIN_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        what = "an object array (would need pickle)" if dtype.hasobject else f"of dtype {dtype}"
        raise DatasetError(f"{where} is {what}, not a plain array of numbers or strings")
    declared = math.prod(shape) * dtype.itemsize
    if header_size + declared != info.file_size:
        raise DatasetError(
            f"{where}: header declares shape {shape} {dtype} ({declared} bytes) but the member "
            f"holds {info.file_size - header_size} bytes of data"
        )
    with z.open(info) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def fingerprint(ds: Dataset) -> str:
    """A 16-hex-digit sha256 prefix of the observations and actions (their float32 bytes)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(ds.observations, np.float32).tobytes())
    h.update(np.ascontiguousarray(ds.actions, np.float32).tobytes())
    return h.hexdigest()[:16]


def targets_fingerprint(ds: Dataset) -> str:
    """As ``fingerprint``, over the labels drawn before simulation (all but ``phase``).

    Collection draws the targets from the seed alone, so these match on any host; the
    trajectories, through chaotic contact dynamics, can differ in the last bits between
    MuJoCo builds and CPUs (measured: same seed, another host, another fingerprint)."""
    h = hashlib.sha256()
    for k in sorted(ds.labels):
        if k != "phase":
            h.update(k.encode())
            h.update(np.ascontiguousarray(ds.labels[k]).tobytes())
    return h.hexdigest()[:16]


def sensor_statistics(ds: Dataset) -> dict[str, list[float]]:
    """Per-sensor mean and std over all episodes and steps (float64), as JSON-ready lists."""
    obs = ds.observations
    total, sq = np.zeros(obs.shape[-1]), np.zeros(obs.shape[-1])
    for i in range(0, obs.shape[0], 256):  # a float64 copy of the whole set would double memory
        x = np.asarray(obs[i : i + 256], np.float64).reshape(-1, obs.shape[-1])
        total += x.sum(0)
        sq += np.square(x).sum(0)
    n = obs.shape[0] * obs.shape[1]
    mean = total / n
    return {"mean": mean.tolist(), "std": np.sqrt(np.maximum(sq / n - mean**2, 0.0)).tolist()}


def concatenate(parts: list[Dataset], common_labels: bool = False) -> Dataset:
    """Joins datasets with the same sensors and episode length along N.

    The label keys must match, unless ``common_labels``: then only the keys every part has
    are kept (e.g. scripted-grasp data, which has ``phase``, joined with noise-policy data
    to train a dynamics model, which needs no labels)."""
    if not parts:
        raise DatasetError("concatenate: no datasets given")
    first = parts[0]
    keys = set(first.labels)
    for p in parts[1:]:
        if p.sensor_names != first.sensor_names:
            raise DatasetError("concatenate: datasets differ in sensor_names")
        if p.episode_length != first.episode_length:
            raise DatasetError(
                f"concatenate: episode lengths differ, {first.episode_length} vs {p.episode_length}"
            )
        if common_labels:
            keys &= set(p.labels)
        elif set(p.labels) != keys:
            raise DatasetError("concatenate: datasets differ in label keys")
    return Dataset(
        observations=np.concatenate([p.observations for p in parts]),
        actions=np.concatenate([p.actions for p in parts]),
        contact=np.concatenate([p.contact for p in parts]),
        labels={k: np.concatenate([p.labels[k] for p in parts]) for k in sorted(keys)},
        sensor_names=first.sensor_names,
        meta=dict(first.meta),
    )


def split(ds: Dataset, test_fraction: float, seed: int) -> tuple[Dataset, Dataset]:
    """Train/test split by whole episodes, deterministic in ``seed``, stratified by
    ``shape_class``: each class gives ``round(n_class * test_fraction)`` test episodes
    (at least one in all), so a probe's chance level on the test split is the training
    prior's, not a quirk of the draw."""
    if not 0.0 < test_fraction < 1.0:
        raise DatasetError(f"split: test_fraction must be in (0, 1), got {test_fraction}")
    n = ds.num_episodes
    perm = np.random.default_rng(seed).permutation(n)
    cls = np.asarray(ds.labels.get("shape_class", np.zeros(n, np.int64)))[perm]
    test = np.concatenate(
        [perm[cls == c][: int(round((cls == c).sum() * test_fraction))] for c in np.unique(cls)]
    )
    if test.size == 0:
        test = perm[:1]
    if test.size >= n:
        raise DatasetError(
            f"split: {n} episodes are too few for a test fraction of {test_fraction}"
        )
    return ds.select(np.setdiff1d(perm, test)), ds.select(np.sort(test))
