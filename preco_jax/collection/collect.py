"""Batched passive data collection on either backend, chunked and resumable.

Episode ``i`` of a run with seed ``s`` draws its target and policy noise from
``fold_in(PRNGKey(s), i)``, so the result does not depend on the chunk size or on where a
killed run resumed, and the two backends see the same targets and actions.

Chunks are written as complete datasets under ``<out>.parts/`` (atomically), next to a
``spec.json`` of the collection; a rerun of the same command (after a kill, or a stop at
its ``deadline``) keeps the chunks already there, and the final dataset is assembled and
written to ``out`` once every chunk exists. A damaged chunk (truncated, unreadable, or not
the episodes it should hold) is moved aside to ``<chunk>.damaged`` and collected again:
each episode is a function of the seed, so the result is the same.

MJX on several local devices: each shape class's sub-batch is split over them
(``rollout.mjx_rollout_by_shape``). Several processes: each collects a contiguous range of
the (global) episode indices into ``process_path(out, i, P)``; ``merge_process_files``
joins them into the dataset one process would have written.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.mpl_hand import MplHand
from envs.mujoco_backend import MujocoBackend
from preco_jax import budget, io
from preco_jax import data as data_lib
from preco_jax.collection import policies
from preco_jax.collection.rollout import mjx_rollout_by_shape

BACKENDS = ("mujoco", "mjx")
POLICIES = ("grasp", "indnoise", "cornoise")


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What ``experiments.collect`` collects: ``num_episodes`` episodes of ``episode_length``
    control steps (50 Hz) of ``policy``, written in resumable chunks of ``chunk_size``;
    ``num_cycles`` grasp-release cycles per episode of the scripted grasp."""

    policy: str = "grasp"
    num_episodes: int = 12
    episode_length: int = 200
    num_cycles: int = 3
    chunk_size: int = 256

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if min(self.num_episodes, self.chunk_size, self.num_cycles) < 1:
            raise ValueError("num_episodes, chunk_size and num_cycles must be >= 1")
        if self.episode_length < 2:
            raise ValueError(f"episode_length must be >= 2, got {self.episode_length}")


# ``experiments.collect --config=NAME``: one named config per policy.
CONFIGS = {name: CollectConfig(policy=name) for name in POLICIES}


def episode_keys(seed: int, start: int, count: int) -> tuple[jax.Array, jax.Array]:
    """(target keys, policy keys), each [count, 2], for episodes start..start+count-1."""
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, start + count))
    both = jax.vmap(lambda k: jax.random.split(k, 2))(keys)
    return both[:, 0], both[:, 1]


def episode_shape_classes(env: MplHand, start: int, count: int) -> np.ndarray:
    """Episode i's target class cycles through the env's classes: balanced datasets, and
    fixed-size per-class sub-batches for MJX."""
    classes = np.asarray(env.shape_classes, np.int32)
    return classes[np.arange(start, start + count) % len(classes)]


def _draw_unjitted(env, policy: policies.Policy, keys, shape_classes, episode_length: int):
    target_keys, policy_keys = keys
    targets = jax.vmap(env.sample_target)(target_keys, shape_classes)
    acts = jax.vmap(lambda k: policies.actions(policy, k, episode_length))(policy_keys)
    return targets, acts


_draw = jax.jit(_draw_unjitted, static_argnums=(0, 1, 4))


@functools.partial(jax.jit, static_argnums=(0, 1, 4, 5))
def _draw_named(
    env: MplHand, policy_name: str, keys, shape_classes, episode_length: int, num_cycles: int = 3
):
    # A Policy holds fresh closures each time it is made, so as a static argument it would
    # miss jit's cache on every chunk; the policy's name does not. ``make_policy`` caches
    # the Policy it makes here, so its constants must be concrete, not this trace's
    # tracers: a retrace (a chunk of another size) would otherwise reuse leaked tracers.
    with jax.ensure_compile_time_eval():
        policy = policies.make_policy(policy_name, env, episode_length, num_cycles)
    return _draw_unjitted(env, policy, keys, shape_classes, episode_length)


@functools.partial(jax.jit, static_argnums=0)
def _commanded_phases(cfg: policies.GraspConfig, policy_keys):
    return jax.vmap(lambda k: policies.commanded_phases(cfg, k))(policy_keys)


# A commanded-open step counts as ``open`` only once the digits are back at rest: every
# finger and thumb joint within this of its pre-grasp open angle (rad) and slower than
# this (rad/s). Labelling by a fixed delay let still-closing fingers, whose angles encode
# the shape they held, into the "open" window (notes/passive.md).
OPEN_POS_TOL = 0.01
OPEN_VEL_TOL = 0.05


def grasp_phases(
    env: MplHand, policy_keys, episode_length: int, observations: np.ndarray, num_cycles: int = 3
) -> np.ndarray:
    """Phase index (into ``policies.PHASES``) [N, T] of the hand under the scripted grasp.

    Args:
      policy_keys: ``[N, 2]`` policy keys of the episodes (``episode_keys(...)[1]``).
      observations: ``[N, T, D]`` the episodes' sensors.
      num_cycles: the grasp's cycles per episode (``policies.make_policy``).

    The command gives open / closing / closed / opening; a commanded-open step whose digit
    joints are not yet settled (``OPEN_POS_TOL``, ``OPEN_VEL_TOL``) around the episode's
    reference open pose (its last step before the first closing) is ``opening``.
    """
    cfg = policies.hand_grasp_config(env, episode_length, num_cycles)
    phase = np.asarray(_commanded_phases(cfg, policy_keys), np.int8)
    obs = np.asarray(observations)
    if obs.shape[:2] != phase.shape:
        raise ValueError(f"grasp_phases: observations {obs.shape} do not match {phase.shape}")
    names = env.sensor_names
    digit = [j for j, n in enumerate(names) if n.startswith("jointpos_") and "wrist" not in n]
    speed = [names.index(names[j].replace("jointpos_", "jointvel_")) for j in digit]
    q, v = obs[..., digit], obs[..., speed]
    ref_t = np.maximum(np.argmax(phase != 0, axis=1) - 1, 0)  # last step before closing starts
    ref = q[np.arange(len(q)), ref_t]  # [N, J]
    with np.errstate(invalid="ignore"):  # diverged episodes (NaN) are never settled
        settled = np.all(np.abs(q - ref[:, None]) < OPEN_POS_TOL, -1) & np.all(
            np.abs(v) < OPEN_VEL_TOL, -1
        )
    phase[(phase == 0) & ~settled] = 3
    return phase


def draw_episodes(
    env: MplHand, policy: policies.Policy, seed: int, start: int, count: int, episode_length: int
):
    """Targets [count] and actions [count, T, A] of episodes start..start+count-1."""
    keys = episode_keys(seed, start, count)
    return _draw(env, policy, keys, episode_shape_classes(env, start, count), episode_length)


def collect_chunk(
    env, policy_name, backend, seed, start, count, episode_length, num_cycles: int = 3
) -> data_lib.Dataset:
    """Episodes start..start+count-1 as a Dataset (unstable episodes dropped, counted in meta)."""
    classes = episode_shape_classes(env, start, count)
    keys = episode_keys(seed, start, count)
    targets, acts = _draw_named(env, policy_name, keys, classes, episode_length, num_cycles)
    if backend == "mujoco":
        obs, con = MujocoBackend(env).rollout(targets, np.asarray(acts))
    elif backend == "mjx":
        obs, con = mjx_rollout_by_shape(env, targets, acts, classes)
    else:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    labels = {
        **env.target_labels(targets),
        "episode_index": np.arange(start, start + count, dtype=np.int64),
    }
    if policy_name == "grasp" and env.name == "mpl_hand":  # the MPL grasp's measured phases
        labels["phase"] = grasp_phases(env, keys[1], episode_length, obs, num_cycles)
    ok = np.all(np.isfinite(obs), axis=(1, 2))
    ds = data_lib.Dataset(
        observations=np.asarray(obs, np.float32),
        actions=np.asarray(acts, np.float32),
        contact=np.asarray(con, bool),
        labels=labels,
        sensor_names=env.sensor_names,
        meta={"num_unstable_dropped": int((~ok).sum())},
    )
    return ds.select(np.flatnonzero(ok))


def collect(
    env: MplHand,
    policy: str,
    num_episodes: int,
    episode_length: int,
    backend: str,
    seed: int,
    out: str,
    chunk_size: int = 256,
    log=print,
    episodes: slice | None = None,
    *,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    num_cycles: int = 3,
) -> data_lib.Dataset:
    """Collects ``num_episodes`` episodes into ``out`` (resuming finished chunks).

    ``num_cycles``: grasp-release cycles per episode of the MPL hand's scripted grasp
    (``policies.make_policy``); recorded in the meta when not the default 3.

    ``episodes`` (e.g. ``sharding.process_shard(num_episodes, i, P)``) restricts the run to
    that contiguous range of episode indices, recorded as ``meta["episode_range"]``.
    ``deadline`` is checked after each saved chunk but the last: once past, this raises
    ``budget.BudgetExceeded`` and the same call run again continues from the saved chunks.

    Raises:
      ValueError: bad sizes, policy or backend, or ``<out>.parts`` holds the chunks of
        another collection.
      OSError: ``out``'s folder cannot be created or written.
    """
    if num_episodes < 1 or episode_length < 2 or chunk_size < 1:
        raise ValueError(
            "collect: num_episodes >= 1, episode_length >= 2 and chunk_size >= 1 required"
        )
    if backend not in BACKENDS:
        raise ValueError(f"collect: unknown backend {backend!r}; expected one of {BACKENDS}")
    if num_cycles < 1:
        raise ValueError(f"collect: num_cycles must be >= 1, got {num_cycles}")
    policies.make_policy(policy, env, episode_length, num_cycles)  # an unknown name fails first
    first, stop, stride = (episodes or slice(None)).indices(num_episodes)
    if stride != 1 or stop <= first:
        raise ValueError(
            f"collect: episodes {episodes} is not a non-empty range of 0..{num_episodes}"
        )
    meta = {
        "env": env.name,
        "env_config": repr(env.config),
        "policy": policy,
        "seed": seed,
        "backend": backend,
        "episode_length": episode_length,
        "num_episodes": num_episodes,
        "chunk_size": chunk_size,
        "control_period_s": env.dt,
    }
    if (first, stop) != (0, num_episodes):
        meta["episode_range"] = [first, stop]
    if num_cycles != 3:  # absent at the default, so older collections' parts still resume
        meta["grasp_cycles"] = num_cycles
    parts_dir = out + ".parts"
    _open_parts(out, parts_dir, meta)
    starts = range(first, stop, chunk_size)
    n, total = len(starts), stop - first

    def count(i):
        return min(chunk_size, stop - starts[i])

    chunks = {}  # chunk index -> Dataset
    for i, start in enumerate(starts):
        path = _chunk_path(parts_dir, i)
        if not os.path.exists(path):
            continue
        try:
            chunks[i] = _load_chunk(path, env, episode_length, start, count(i))
        except data_lib.DatasetError as e:
            aside = _move_aside(path)
            log(
                f"[collect] chunk {i + 1}/{n} is damaged ({_first_line(e)}); moved it to "
                f"{os.path.basename(aside)}, collecting it again"
            )
    done = sum(count(i) for i in chunks)
    if chunks:
        log(
            f"[collect] resuming: {len(chunks)}/{n} chunks ({done}/{total} episodes) already "
            f"in {parts_dir}"
        )
    todo = [i for i in range(n) if i not in chunks]
    if todo:
        log(
            f"[collect] collecting {total - done} {policy} episodes of {episode_length} steps "
            f"on {backend} in {len(todo)} chunk(s) (the first includes compilation)"
        )
    # The rate leaves out the first chunk of the run once there are others: it includes
    # the compilation, and an ETA from it would overstate the rest many times.
    t0, fresh = time.time(), 0
    for j, i in enumerate(todo):
        ds = collect_chunk(
            env, policy, backend, seed, starts[i], count(i), episode_length, num_cycles
        )
        data_lib.save(_chunk_path(parts_dir, i), ds)
        chunks[i] = ds
        done, now = done + count(i), time.time()
        if j == 0:
            rate, t0 = count(i) / max(now - t0, 1e-6), now
        else:
            fresh += count(i)
            rate = fresh / max(now - t0, 1e-6)
        log(
            f"[collect] chunk {i + 1}/{n}: {done}/{total} episodes, {rate:.1f} episodes/s, "
            f"ETA {budget.format_duration((total - done) / rate)}"
        )
        sys.stdout.flush()
        if j + 1 < len(todo):
            deadline.check()
    parts = [chunks[i] for i in range(n)]
    dropped = sum(p.meta.get("num_unstable_dropped", 0) for p in parts)
    full = data_lib.concatenate(parts)
    full = data_lib.Dataset(**{**vars(full), "meta": {**meta, "num_unstable_dropped": dropped}})
    data_lib.save(out, full)
    _close_parts(parts_dir, n, log)
    if dropped:
        log(
            f"[collect] dropped {dropped} episode(s) whose simulation went unstable (non-finite sensors)"
        )
    log(f"[collect] wrote {out}: {full.num_episodes} episodes x {full.episode_length} steps")
    return full


def _chunk_path(parts_dir: str, i: int) -> str:
    return os.path.join(parts_dir, f"chunk_{i:05d}.npz")


def _open_parts(out: str, parts_dir: str, meta: dict) -> None:
    """Creates ``parts_dir`` with the collection's ``spec.json``, or checks the one there."""
    if os.path.isdir(out):
        raise OSError(f"collect: {out} is a folder, not a dataset file path")
    spec_path = os.path.join(parts_dir, "spec.json")
    try:
        os.makedirs(parts_dir, exist_ok=True)
        if not os.path.exists(spec_path):
            io.write_json(spec_path, meta)
            return
        spec = io.read_json(spec_path)
    except OSError as e:
        raise OSError(f"collect: cannot create or write {parts_dir} ({e.strerror or e})") from None
    want = io.to_jsonable(meta)
    if spec != want:
        spec = spec if isinstance(spec, dict) else {}
        keys = sorted(k for k in set(want) | set(spec) if spec.get(k) != want.get(k))
        raise ValueError(
            f"{parts_dir} holds chunks of another collection (it differs in "
            f"{', '.join(keys)}); move it away or write to another path"
        )


def _load_chunk(path: str, env: MplHand, episode_length: int, start: int, count: int):
    """The chunk at ``path``, which must hold episodes start..start+count-1 (less the
    unstable ones it counts); a DatasetError otherwise."""
    ds = data_lib.load(path)
    index = ds.labels.get("episode_index")
    dropped = ds.meta.get("num_unstable_dropped", 0)
    fits = (
        ds.sensor_names == env.sensor_names
        and ds.episode_length == episode_length
        and index is not None
        and isinstance(dropped, int)
        and ds.num_episodes + dropped == count
        and np.all(np.diff(index) > 0)
        and np.all((index >= start) & (index < start + count))
    )
    if not fits:
        raise data_lib.DatasetError(
            f"{path}: does not hold episodes {start}..{start + count - 1} of {episode_length} steps"
        )
    return ds


def _move_aside(path: str) -> str:
    """Renames ``path`` to ``path.damaged`` (``.damaged1``, ... if taken); returns the name."""
    aside, k = path + ".damaged", 0
    while os.path.exists(aside):
        k += 1
        aside = f"{path}.damaged{k}"
    os.replace(path, aside)
    return aside


def _close_parts(parts_dir: str, n: int, log) -> None:
    """Removes the chunks and spec once the dataset is written; keeps damaged chunk files
    (and so the folder) for the user to look at."""
    for i in range(n):
        os.unlink(_chunk_path(parts_dir, i))
    os.unlink(os.path.join(parts_dir, "spec.json"))
    kept = [f for f in os.listdir(parts_dir) if ".damaged" in f]
    if not kept:
        shutil.rmtree(parts_dir)  # what a killed write left (.tmp-* files) goes too
    else:
        log(f"[collect] kept {len(kept)} damaged chunk file(s) in {parts_dir}")


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def process_path(out: str, process_index: int, process_count: int) -> str:
    """Where process ``i`` of ``P`` writes its share: ``runs/x.npz`` -> ``runs/x.proc0of2.npz``."""
    if process_count == 1:
        return out
    root, ext = os.path.splitext(out)
    return f"{root}.proc{process_index}of{process_count}{ext}"


def merge_process_files(out: str, process_count: int, log=print) -> data_lib.Dataset:
    """Joins the ``process_path(out, i, P)`` files of a ``P``-process collection into ``out``.

    The shares must tile ``0..num_episodes-1`` in order; the result (unstable-episode count
    summed, no ``episode_range``) is the dataset a single process writes.
    """
    if process_count < 2:
        raise ValueError(
            f"merge: needs at least 2 process files, got process_count={process_count}"
        )
    paths = [process_path(out, i, process_count) for i in range(process_count)]
    parts = [data_lib.load(p) for p in paths]

    def common(meta):
        return {k: v for k, v in meta.items() if k not in ("episode_range", "num_unstable_dropped")}

    end = 0
    for path, p in zip(paths, parts, strict=True):
        lo, hi = p.meta.get("episode_range", [0, p.meta.get("num_episodes")])
        if lo != end or common(p.meta) != common(parts[0].meta):
            raise ValueError(
                f"merge: {path} does not continue {paths[0]}'s collection at episode {end}"
            )
        end = hi
    if end != parts[0].meta["num_episodes"]:
        raise ValueError(
            f"merge: the files cover episodes 0..{end - 1} of {parts[0].meta['num_episodes']}"
        )
    dropped = sum(p.meta.get("num_unstable_dropped", 0) for p in parts)
    full = data_lib.concatenate(parts)
    full = dataclasses.replace(
        full, meta={**common(parts[0].meta), "num_unstable_dropped": dropped}
    )
    data_lib.save(out, full)
    log(f"[collect] merged {process_count} process files into {out}: {full.num_episodes} episodes")
    return full
