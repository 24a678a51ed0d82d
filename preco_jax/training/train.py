"""Maximum-likelihood training of a PreCo model with the overshooting loss (Section 4).

One jitted step: overshoot loss -> grads -> optional global-norm clip -> Adam (preset lr).
Everything that decides the result is in the checkpointed state, so a rerun of the same
command resumes and ends bitwise where an uninterrupted run would (CPU):

  params, opt_state, step     the model and optimizer
  rng                         the data key: epoch e visits the training episodes in the
                              order ``permutation(fold_in(rng, e), N)``, ``batch_size`` at a
                              time, dropping the remainder
  epoch, position             the data cursor

Workdir layout: ``run.json`` (config, seed, data fingerprint; a rerun must match it),
``checkpoints/<step>/`` (see ``checkpoint.py``; the newest 3 kept), ``metrics.jsonl`` (one
JSON object per line: ``{"step", "split": "train"|"test", ...}``; lines past the restored
step are dropped on resume so the file always describes one run).

A non-finite loss or gradient stops the run before anything is saved for that step and
raises ``NonFiniteError`` naming the last good checkpoint.

Data parallel (``sharding.py``): the step runs over a 1-D mesh of all devices (or the
``devices`` given), each batch split over them and the state replicated; ``batch_size``
must be a multiple of the device count. On one device this is the unsharded step. With
several processes every process draws the same batch indices and feeds its
``process_shard`` of the rows, so the global batch is the single-process one.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from preco_jax import data as data_lib
from preco_jax import sharding
from preco_jax.config import EXECUTION_FIELDS, PreCoConfig
from preco_jax.model.overshoot import make_overshoot
from preco_jax.model.preco import compute_normalizer, make_preco
from preco_jax.training import model_eval
from preco_jax.training.checkpoint import make_checkpointer


class TrainingError(ValueError):
    """Bad training input (data, config, workdir); the message says what to fix."""


class NonFiniteError(RuntimeError):
    """The loss or gradient became NaN/inf; the message names the last good checkpoint."""


@flax.struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: jax.Array  # int32 []
    rng: jax.Array  # uint32 [2], the data-order key
    epoch: jax.Array  # int32 []
    position: jax.Array  # int32 [], next episode index within the epoch's permutation


class TrainResult(NamedTuple):
    params: Any
    step: int
    train_metrics: dict[str, Any]
    test_metrics: dict[str, Any]


def make_optimizer(config: PreCoConfig) -> optax.GradientTransformation:
    """Adam at ``adam_learning_rate``, after a global-norm clip if ``grad_clip_norm``."""
    adam = optax.adam(config.adam_learning_rate)
    if config.grad_clip_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adam)


def _train_step_fn(config: PreCoConfig) -> Callable:
    """The unjitted step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``."""
    overshoot = make_overshoot(make_preco(config))
    optimizer = make_optimizer(config)

    def step_fn(state: TrainState, xs, us):
        (loss, metrics), grads = jax.value_and_grad(overshoot.loss, has_aux=True)(
            state.params, xs, us
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        out = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "nll_per_horizon": metrics["nll_per_horizon"],
        }
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), out

    return step_fn


@functools.lru_cache(maxsize=8)
def make_train_step(config: PreCoConfig) -> Callable[[TrainState, jax.Array, jax.Array], Any]:
    """The jitted step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``.

    Cached per config, so runs in one process (tests, resumes) compile it once.
    """
    donate = () if jax.default_backend() == "cpu" else (0,)
    return jax.jit(_train_step_fn(config), donate_argnums=donate)


@functools.lru_cache(maxsize=8)
def make_sharded_train_step(config: PreCoConfig, mesh: Mesh | None = None) -> Callable:
    """``make_train_step(config)`` with the batch split over ``mesh`` and the state replicated.

    Returns ``step(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``; ``state`` and the
    metrics come back replicated. ``B`` must divide the device count. The loss is one mean
    over the whole batch, so XLA's partitioner all-reduces per-device partial sums and the
    gradient is that of the global mean. Host arrays are placed by the jit (one process).
    """
    mesh = sharding.data_mesh() if mesh is None else mesh
    rep, batch = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    donate = () if jax.default_backend() == "cpu" else (0,)
    return jax.jit(
        _train_step_fn(config),
        in_shardings=(rep, batch, batch),
        out_shardings=(rep, rep),
        donate_argnums=donate,
    )


@functools.lru_cache(maxsize=8)
def _jitted_init(config: PreCoConfig):
    return jax.jit(make_preco(config).init)


def batch_indices(rng: np.ndarray, epoch: int, position: int, n: int, batch_size: int):
    """Episode indices of the next batch and the advanced cursor ``(idx, epoch, position)``."""
    if position + batch_size > n:
        epoch, position = epoch + 1, 0
    perm = _permutation(tuple(int(v) for v in np.asarray(rng).ravel()), epoch, n)
    return np.sort(perm[position : position + batch_size]), epoch, position + batch_size


@functools.lru_cache(maxsize=4)
def _permutation(rng: tuple[int, ...], epoch: int, n: int) -> np.ndarray:
    key = jax.random.fold_in(jnp.asarray(rng, jnp.uint32), epoch)
    return np.asarray(jax.random.permutation(key, n))


def check_data(config: PreCoConfig, ds: data_lib.Dataset, where: str) -> None:
    """Raises TrainingError unless ``ds`` fits ``config``'s shapes."""
    n, t, d = ds.observations.shape
    a = ds.actions.shape[-1]
    if d != config.observation_size:
        raise TrainingError(
            f"{where}: {d} sensor values per step, but the config expects observation_size="
            f"{config.observation_size} (pick the matching --preset)"
        )
    if a != config.action_size:
        raise TrainingError(
            f"{where}: {a} actions per step, but the config expects action_size={config.action_size}"
        )
    if t < 2:
        raise TrainingError(f"{where}: episodes of {t} step(s); need at least 2")


def _write_json_atomic(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def data_ids(train_ds: data_lib.Dataset, test_ds: data_lib.Dataset) -> dict[str, str]:
    """How ``run.json`` names the data a run trains and evaluates on; resuming on data with
    other ids is refused."""
    return {
        "train_data": f"{train_ds.observations.shape} {data_lib.fingerprint(train_ds)}",
        "test_data": f"{test_ds.observations.shape} {data_lib.fingerprint(test_ds)}",
    }


def _check_run_file(workdir: str, run_info: dict[str, Any]) -> None:
    path = os.path.join(workdir, "run.json")
    if not os.path.exists(path):
        _write_json_atomic(path, run_info)
        return
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise TrainingError(f"{path}: unreadable run description ({e})") from None
    old, new = _flatten(old), _flatten(run_info)
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if diff:
        k = diff[0]
        raise TrainingError(
            f"{workdir} holds a different run ({k}: {old.get(k)!r} there, {new.get(k)!r} "
            "now); use a new --workdir or the original settings"
        )


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _truncate_metrics(path: str, step: int) -> None:
    if not os.path.exists(path):
        return
    keep = []
    with open(path) as f:
        for line in f:
            try:
                if json.loads(line).get("step", 0) <= step:
                    keep.append(line if line.endswith("\n") else line + "\n")
            except json.JSONDecodeError:
                pass  # a line cut by a crash
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)


def _append_metrics(path: str, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


def _fmt(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{float(v):.4f}"


def _to_py(x):
    """JSON-ready floats; None where not finite (strict JSON has no NaN)."""
    x = np.asarray(x, np.float64)
    if x.ndim:
        return [float(v) if np.isfinite(v) else None for v in x]
    return float(x) if np.isfinite(x) else None


def train(
    config: PreCoConfig,
    train_ds: data_lib.Dataset,
    test_ds: data_lib.Dataset,
    workdir: str,
    num_steps: int,
    seed: int = 0,
    checkpoint_every: int = 500,
    eval_every: int = 500,
    log_every: int = 100,
    max_to_keep: int = 3,
    batch_transform: Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    | None = None,
    log: Callable[[str], None] = print,
    devices: Sequence[jax.Device] | None = None,
) -> TrainResult:
    """Trains (or resumes) in ``workdir`` until ``num_steps``; returns the final params.

    ``batch_transform(step, xs, us) -> (xs, us)`` may alter a batch before the step (fault
    injection in tests). ``devices`` (default ``jax.devices()``, every process's) share
    each batch. Raises TrainingError, NonFiniteError, CheckpointError.
    """
    for name, v in (("num_steps", num_steps), ("checkpoint_every", checkpoint_every)):
        if v < 1:
            raise TrainingError(f"{name} must be >= 1, got {v}")
    if eval_every < 1 or log_every < 1:
        raise TrainingError("eval_every and log_every must be >= 1")
    check_data(config, train_ds, "training data")
    check_data(config, test_ds, "test data")
    n = train_ds.num_episodes
    if n < config.batch_size:
        raise TrainingError(
            f"training data has {n} episodes, fewer than batch_size={config.batch_size}"
        )
    mesh = sharding.data_mesh(None if devices is None else list(devices))
    n_dev = mesh.devices.size
    if config.batch_size % n_dev:
        raise TrainingError(
            f"batch_size={config.batch_size} does not split over {n_dev} devices; "
            f"use a multiple of {n_dev}"
        )
    os.makedirs(workdir, exist_ok=True)
    _check_run_file(
        workdir,
        {
            "config": {
                k: v for k, v in json.loads(config.to_json()).items() if k not in EXECUTION_FIELDS
            },
            "seed": seed,
            **data_ids(train_ds, test_ds),
        },
    )
    metrics_path = os.path.join(workdir, "metrics.jsonl")

    optimizer = make_optimizer(config)
    k_init, k_data = jax.random.split(jax.random.PRNGKey(seed))
    nz = compute_normalizer(train_ds.observations, train_ds.actions)
    params = _jitted_init(config)(k_init, nz)
    state = TrainState(
        params=params,
        opt_state=optimizer.init(params),
        step=jnp.asarray(0, jnp.int32),
        rng=k_data,
        epoch=jnp.asarray(0, jnp.int32),
        position=jnp.asarray(0, jnp.int32),
    )
    ckpt = make_checkpointer(os.path.join(workdir, "checkpoints"), max_to_keep=max_to_keep)
    last_good = None
    try:
        restored = ckpt.restore_latest(state)
        if restored is not None:
            state, meta = restored
            last_good = os.path.join(ckpt.directory, str(meta["step"]))
            log(f"resuming from {last_good} (step {meta['step']})")
            _truncate_metrics(metrics_path, int(meta["step"]))
        else:
            _truncate_metrics(metrics_path, 0)

        kind = mesh.devices.flat[0].device_kind
        log(f"training on {n_dev} {'device' if n_dev == 1 else 'devices'} ({kind})")
        state = sharding.replicate(state, mesh)
        step_fn = make_sharded_train_step(config, mesh)
        # This process's rows of each batch (all of them with one process).
        rows = sharding.process_shard(config.batch_size, jax.process_index(), jax.process_count())
        evaluator = model_eval.cached_evaluator(config, config.eval_batch_size)
        step = int(state.step)
        epoch, position = int(state.epoch), int(state.position)
        rng = np.asarray(state.rng)
        obs, act = train_ds.observations, train_ds.actions
        train_metrics: dict[str, Any] = {}
        test_metrics: dict[str, Any] = {}
        interval_loss, interval_n, t_last, excluded = 0.0, 0, time.perf_counter(), 0.0
        first, timed_n = True, 0
        while step < num_steps:
            idx, epoch, position = batch_indices(rng, epoch, position, n, config.batch_size)
            xs, us = obs[idx[rows]], act[idx[rows]]
            if batch_transform is not None:
                xs, us = batch_transform(step, xs, us)
            state, out = step_fn(state, *sharding.shard_batch((xs, us), mesh))
            loss, gnorm = float(out["loss"]), float(out["grad_norm"])
            if not (np.isfinite(loss) and np.isfinite(gnorm)):
                raise NonFiniteError(
                    f"non-finite loss {loss} (grad norm {gnorm}) at step {step + 1}; stopped. "
                    f"Last good checkpoint: {last_good or 'none'}"
                )
            step += 1
            interval_loss += loss
            interval_n += 1
            if first:  # the first call compiles; keep it out of steps/s
                log(
                    f"compiled and ran the first train step in {time.perf_counter() - t_last:.1f} s"
                )
                first, t_last = False, time.perf_counter()
            else:
                timed_n += 1
            # Placed like the rest of the state: an unplaced scalar would retrace the step.
            cursor = {"epoch": np.int32(epoch), "position": np.int32(position)}
            state = state.replace(**sharding.replicate(cursor, mesh))
            if step % log_every == 0 or step == num_steps:
                now = time.perf_counter()
                sps = timed_n / max(now - t_last - excluded, 1e-9) if timed_n else None
                nll_h = np.asarray(out["nll_per_horizon"])
                train_metrics = {
                    "step": step,
                    "split": "train",
                    "loss": interval_loss / interval_n,
                    "grad_norm": gnorm,
                    "nll_per_horizon": _to_py(nll_h),
                    "steps_per_sec": sps,
                    "epoch": epoch,
                }
                _append_metrics(metrics_path, train_metrics)
                log(
                    f"step {step:6d} | train nll {train_metrics['loss']:.4f} (h1 {_fmt(nll_h[0])}, "
                    f"h{len(nll_h)} {_fmt(nll_h[-1])}) | "
                    + (f"{sps:.2f} steps/s" if sps else "steps/s n/a (compile step)")
                )
                interval_loss, interval_n, timed_n = 0.0, 0, 0
                t_last, excluded = time.perf_counter(), 0.0
            if step % eval_every == 0 or step == num_steps:
                t_eval = time.perf_counter()
                ev = evaluator(state.params, test_ds)
                test_metrics = {
                    "step": step,
                    "split": "test",
                    **{k: _to_py(v) for k, v in ev.items()},
                }
                _append_metrics(metrics_path, test_metrics)
                per_h = test_metrics["nll_per_horizon"]
                log(
                    f"step {step:6d} | test  nll {_fmt(test_metrics['loss'])} "
                    f"(h1 {_fmt(per_h[0])}, h{len(per_h)} {_fmt(per_h[-1])})"
                )
                excluded += time.perf_counter() - t_eval  # steps/s counts training only
            if step % checkpoint_every == 0 or step == num_steps:
                last_good = ckpt.save(step, state, {"epoch": epoch, "position": position})
        return TrainResult(jax.device_get(state.params), step, train_metrics, test_metrics)
    finally:
        ckpt.close()
