"""Maximum-likelihood training of a PreCo model with the overshooting loss (Section 4).

One jitted step: overshoot loss -> grads -> optional global-norm clip -> Adam (preset lr).
Everything that decides the result is in the checkpointed state, so a rerun of the same
command resumes and ends bitwise where an uninterrupted run would (CPU):

  params, opt_state, step     the model and optimizer
  rng                         the data key: epoch e visits the training episodes in the
                              order ``permutation(fold_in(rng, e), N)``, ``batch_size`` at a
                              time, dropping the remainder
  epoch, position             the data cursor

Workdir layout: ``run.json`` and ``metrics.jsonl`` (see ``workdir.py``; a rerun must match
the run description), ``checkpoints/<step>/`` (see ``checkpoint.py``; the newest 3 kept).

A non-finite loss or gradient stops the run before anything is saved for that step and
raises ``NonFiniteError`` naming the last good checkpoint; so does a non-finite test
evaluation (test data the model cannot score, e.g. values beyond float32 after
normalisation). A ``deadline`` (``budget.Deadline``) is checked after each checkpoint save
and raises ``budget.BudgetExceeded``; rerunning resumes from that checkpoint.

The model is built once by the caller (``make_preco``) and passed in; the jitted step,
initialiser and evaluator are cached per ``PreCo`` object, so reruns in one process (a
resume, a chunked run, tests) compile once.

Data parallel (``sharding.py``): the step runs over a 1-D mesh of all devices (or the
``devices`` given), each batch split over them and the state replicated; ``batch_size``
must be a multiple of the device count. On one device this is the unsharded step. With
several processes every process draws the same batch indices and feeds its
``process_shard`` of the rows, so the global batch is the single-process one.
"""

from __future__ import annotations

import functools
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

from preco_jax import budget, io, sharding
from preco_jax import data as data_lib
from preco_jax.config import PreCoConfig
from preco_jax.model.overshoot import make_overshoot
from preco_jax.model.preco import Params, PreCo, compute_normalizer
from preco_jax.training import model_eval
from preco_jax.training import workdir as workdir_lib
from preco_jax.training.checkpoint import make_checkpointer
from preco_jax.training.workdir import TrainingError, data_ids, read_run_config  # noqa: F401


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


def _train_step_fn(preco: PreCo) -> Callable:
    """The unjitted step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``."""
    overshoot = make_overshoot(preco)
    optimizer = make_optimizer(preco.config)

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


def _donate() -> tuple[int, ...]:
    return () if jax.default_backend() == "cpu" else (0,)


@functools.lru_cache(maxsize=8)
def make_train_step(preco: PreCo) -> Callable[[TrainState, jax.Array, jax.Array], Any]:
    """The jitted step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)`` of ``preco``.

    Cached per model object, so runs in one process (tests, resumes) compile it once.
    """
    return jax.jit(_train_step_fn(preco), donate_argnums=_donate())


@functools.lru_cache(maxsize=8)
def make_sharded_train_step(preco: PreCo, mesh: Mesh | None = None) -> Callable:
    """``make_train_step(preco)`` with the batch split over ``mesh`` and the state replicated.

    Returns ``step(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``; ``state`` and the
    metrics come back replicated. ``B`` must divide the device count. The loss is one mean
    over the whole batch, so XLA's partitioner all-reduces per-device partial sums and the
    gradient is that of the global mean. Host arrays are placed by the jit (one process).
    """
    mesh = sharding.data_mesh() if mesh is None else mesh
    rep, batch = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    return jax.jit(
        _train_step_fn(preco),
        in_shardings=(rep, batch, batch),
        out_shardings=(rep, rep),
        donate_argnums=_donate(),
    )


@functools.lru_cache(maxsize=8)
def jitted_init(preco: PreCo) -> Callable[..., Params]:
    """``jax.jit(preco.init)``, compiled once per model object."""
    return jax.jit(preco.init)


def init_state(preco: PreCo, seed: int, normalizer: dict[str, Any]) -> TrainState:
    """The state of step 0: params from ``PRNGKey(seed)`` with ``normalizer`` (as from
    ``compute_normalizer`` on the training split), fresh Adam moments, the data key and
    cursor at the start."""
    k_init, k_data = jax.random.split(jax.random.PRNGKey(seed))
    params = jitted_init(preco)(k_init, normalizer)
    zero = jnp.asarray(0, jnp.int32)
    opt_state = make_optimizer(preco.config).init(params)
    return TrainState(params=params, opt_state=opt_state, step=zero, rng=k_data, epoch=zero,
                      position=zero)  # fmt: skip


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


def load_params(preco: PreCo, workdir: str) -> tuple[Params, int]:
    """Params and step of the newest good checkpoint of a ``train`` workdir of ``preco``.

    Raises:
      FileNotFoundError: no ``checkpoints/`` folder or no checkpoint in it.
      checkpoint.CheckpointError: no checkpoint reads and verifies.
      NonFiniteError: the checkpoint's params hold NaN or inf.
    """
    ckpt_dir = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(f"{workdir}: no checkpoints/ folder")
    params = jax.eval_shape(preco.init, jax.random.PRNGKey(0))
    opt_state = jax.eval_shape(make_optimizer(preco.config).init, params)
    scalar = jax.ShapeDtypeStruct((), jnp.int32)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    template = TrainState(params, opt_state, scalar, key, scalar, scalar)
    ckpt = make_checkpointer(ckpt_dir)
    try:
        restored = ckpt.restore_latest(template)
    finally:
        ckpt.close()
    if restored is None:
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoint")
    state, meta = restored
    params = jax.tree.map(jnp.asarray, state.params)
    bad = _nonfinite_leaves(params)
    if bad:
        raise NonFiniteError(f"{ckpt_dir}/{meta['step']}: non-finite params in {bad[0]}")
    return params, int(meta["step"])


def _nonfinite_leaves(tree: Any) -> list[str]:
    """Key paths of the leaves of ``tree`` holding NaN or inf (host check)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [
        jax.tree_util.keystr(path)
        for path, leaf in leaves
        if not np.all(np.isfinite(np.asarray(leaf)))
    ]


def _fmt(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{float(v):.4f}"


def train(
    preco: PreCo,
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
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> TrainResult:
    """Trains (or resumes) ``preco`` in ``workdir`` until ``num_steps``; returns the params.

    ``batch_transform(step, xs, us) -> (xs, us)`` may alter a batch before the step (fault
    injection in tests). ``devices`` (default ``jax.devices()``, every process's) share
    each batch. ``deadline`` is checked after each checkpoint save. Raises TrainingError,
    NonFiniteError, CheckpointError, budget.BudgetExceeded.
    """
    config = preco.config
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
    workdir_lib.check_run_file(workdir, workdir_lib.run_info(config, seed, train_ds, test_ds))
    metrics_path = os.path.join(workdir, "metrics.jsonl")

    state = init_state(preco, seed, compute_normalizer(train_ds.observations, train_ds.actions))
    ckpt = make_checkpointer(os.path.join(workdir, "checkpoints"), max_to_keep=max_to_keep)
    last_good = None
    try:
        restored = ckpt.restore_latest(state)
        if restored is not None:
            state, meta = restored
            last_good = os.path.join(ckpt.directory, str(meta["step"]))
            log(f"resuming from {last_good} (step {meta['step']}/{num_steps})")
            train_metrics, test_metrics = workdir_lib.truncate_metrics(
                metrics_path, int(meta["step"])
            )
        else:
            log(f"new run in {workdir}")
            train_metrics, test_metrics = workdir_lib.truncate_metrics(metrics_path, 0)
        step = int(state.step)
        if step >= num_steps:
            log(f"already trained to step {step}; nothing to do for num_steps={num_steps}")
            return TrainResult(jax.device_get(state.params), step, train_metrics, test_metrics)

        kind = mesh.devices.flat[0].device_kind
        log(f"training on {n_dev} {'device' if n_dev == 1 else 'devices'} ({kind})")
        state = sharding.replicate(state, mesh)
        step_fn = make_sharded_train_step(preco, mesh)
        # This process's rows of each batch (all of them with one process).
        rows = sharding.process_shard(config.batch_size, jax.process_index(), jax.process_count())
        evaluator = model_eval.cached_evaluator(preco, config.eval_batch_size)
        epoch, position = int(state.epoch), int(state.position)
        rng = np.asarray(state.rng)
        obs, act = train_ds.observations, train_ds.actions
        interval_loss, interval_n, timed_n, excluded = 0.0, 0, 0, 0.0
        t_last = t_start = None  # set after the first (compiling) step
        first_step, first_eval = step + 1, True
        while step < num_steps:
            idx, epoch, position = batch_indices(rng, epoch, position, n, config.batch_size)
            xs, us = obs[idx[rows]], act[idx[rows]]
            if batch_transform is not None:
                xs, us = batch_transform(step, xs, us)
            if t_last is None:
                log("compiling the train step (first call; can take a minute on CPU)")
                t_compile = time.perf_counter()
            state, out = step_fn(state, *sharding.shard_batch((xs, us), mesh))
            loss, gnorm = float(out["loss"]), float(out["grad_norm"])
            if not (np.isfinite(loss) and np.isfinite(gnorm)):
                what = f"non-finite loss {loss}"
                if np.isfinite(loss):
                    what = f"non-finite gradient (norm {gnorm}; the loss {loss:.4f} is finite)"
                raise NonFiniteError(
                    f"{what} at step {step + 1}; stopped. Last good checkpoint: {last_good or 'none'}"
                )
            step += 1
            interval_loss += loss
            interval_n += 1
            if t_last is None:  # the first call compiles; keep it out of steps/s
                log(
                    f"compiled and ran the first train step in {time.perf_counter() - t_compile:.1f} s"
                )
                t_last = t_start = time.perf_counter()
            else:
                timed_n += 1
            # Placed like the rest of the state: an unplaced scalar would retrace the step.
            cursor = {"epoch": np.int32(epoch), "position": np.int32(position)}
            state = state.replace(**sharding.replicate(cursor, mesh))
            if step % log_every == 0 or step == num_steps:
                now = time.perf_counter()
                sps = timed_n / max(now - t_last - excluded, 1e-9) if timed_n else None
                nll_h = np.asarray(out["nll_per_horizon"])
                train_metrics = io.to_jsonable({
                    "step": step,
                    "split": "train",
                    "loss": interval_loss / interval_n,
                    "grad_norm": gnorm,
                    "nll_per_horizon": nll_h,
                    "steps_per_sec": sps,
                    "epoch": epoch,
                })  # fmt: skip
                io.append_jsonl(metrics_path, train_metrics)
                # ETA from the whole run's pace since the compile, evaluations included.
                done = step - first_step
                eta = (num_steps - step) * (now - t_start) / done if done else None
                speed = f"{sps:.2f} steps/s" if sps else "steps/s n/a (compile step)"
                log(
                    f"step {step}/{num_steps} | train nll {train_metrics['loss']:.4f} "
                    f"(h1 {_fmt(nll_h[0])}, h{len(nll_h)} {_fmt(nll_h[-1])}) | {speed}"
                    + (f" | ETA {budget.format_duration(eta)}" if eta is not None else "")
                )
                interval_loss, interval_n, timed_n = 0.0, 0, 0
                t_last, excluded = time.perf_counter(), 0.0
            if step % eval_every == 0 or step == num_steps:
                t_eval = time.perf_counter()
                if first_eval:
                    log(f"evaluating on {test_ds.num_episodes} test episodes (first call compiles)")
                    first_eval = False
                ev = evaluator(state.params, test_ds)
                if not np.isfinite(ev["loss"]):
                    raise NonFiniteError(
                        f"non-finite test NLL ({float(ev['loss'])}) at step {step}: the test "
                        "data hold values the model cannot score (e.g. beyond float32 range "
                        f"after normalisation). Last good checkpoint: {last_good or 'none'}"
                    )
                test_metrics = io.to_jsonable({"step": step, "split": "test", **ev})
                io.append_jsonl(metrics_path, test_metrics)
                per_h = test_metrics["nll_per_horizon"]
                log(
                    f"step {step}/{num_steps} | test  nll {_fmt(test_metrics['loss'])} "
                    f"(h1 {_fmt(per_h[0])}, h{len(per_h)} {_fmt(per_h[-1])})"
                )
                excluded += time.perf_counter() - t_eval  # steps/s counts training only
            if step % checkpoint_every == 0 or step == num_steps:
                t_save = time.perf_counter()
                last_good = ckpt.save(step, state, {"epoch": epoch, "position": position})
                excluded += time.perf_counter() - t_save
                if step < num_steps and deadline.expired():
                    log(f"time budget reached at step {step}/{num_steps}; saved {last_good}")
                    raise budget.BudgetExceeded
        return TrainResult(jax.device_get(state.params), step, train_metrics, test_metrics)
    finally:
        ckpt.close()
