"""Maximum-likelihood training of a PreCo model with the overshooting loss (Section 4).

``train`` runs S seeds as one program (``program.make_chunk``): params, optimizer state
and data keys stacked on a leading seed axis, one ``vmap``ped step, ``lax.scan`` over the
steps between two host visits, the training data resident on the device. One seed is
``seeds=(s,)``. Each seed has its own init, data order and (optionally) its own data, and
seed s trained beside others ends where it ends alone (bitwise on CPU).

The host visits the device every ``steps_per_call`` steps (default: the gcd of
``log_every``, ``eval_every`` and ``checkpoint_every``) for progress, metrics, test
evaluation and checkpoints. Everything that decides the result is in the checkpointed
``TrainState`` (params, opt_state, step, data key, epoch and position per seed), so a
rerun of the same command resumes and ends bitwise where an uninterrupted run would (CPU).

Workdir layout: ``run.json`` and ``metrics.jsonl`` (see ``workdir.py``; a rerun must
match the run description, seeds included; each metrics line names its seed),
``checkpoints/<step>/`` (see ``checkpoint.py``; the newest ``max_to_keep`` kept) and, once
the run has reached ``num_steps``, ``final/<step>/``: the params alone (a third of a
checkpoint, without the optimizer's moments), which is all that evaluation, probes and
planning read (``load_params`` prefers it unless a checkpoint is newer), so a finished
run's workdir travels without ``checkpoints/``.

A non-finite loss or gradient of any seed stops the run at the end of that call, before
anything is saved for it, and raises ``NonFiniteError`` naming the step, the seed and the
last good checkpoint; so does a non-finite test evaluation (test data the model cannot
score, e.g. values beyond float32 after normalisation). A ``deadline``
(``budget.Deadline``) is checked after each checkpoint save and raises
``budget.BudgetExceeded``; rerunning resumes from that checkpoint.

Data parallel (``sharding.py``): over a 1-D mesh of all devices (or the ``devices``
given) each batch is split and the state and data are replicated; ``batch_size`` must be
a multiple of the device count. With several processes each process passes the same full
datasets (the run's global batch is the single-process one).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from preco_jax import budget, io, sharding
from preco_jax import data as data_lib
from preco_jax.config import PreCoConfig
from preco_jax.model.preco import Params, PreCo, compute_normalizer
from preco_jax.training import model_eval
from preco_jax.training import seeds as seeds_lib
from preco_jax.training import workdir as workdir_lib
from preco_jax.training.checkpoint import CheckpointError, make_checkpointer, restore_newest
from preco_jax.training.program import (  # noqa: F401  (the package's training API)
    SEED_BATCHING,
    BatchTransform,
    TrainData,
    TrainState,
    init_state,
    jitted_init,
    make_chunk,
    make_optimizer,
    make_sharded_train_step,
    make_train_step,
    next_batch,
    state_template,
)
from preco_jax.training.workdir import TrainingError, data_ids, read_run_config  # noqa: F401


class NonFiniteError(RuntimeError):
    """The loss or gradient became NaN/inf; the message names the last good checkpoint."""


class TrainResult(NamedTuple):
    """Params stacked ``[S, ...]`` over ``seeds`` (one entry per lane); the last train and
    test metrics per lane; ``lanes``: the lanes' names, when the run names them."""

    params: Any
    step: int
    seeds: tuple[int, ...]
    train_metrics: list[dict[str, Any]]
    test_metrics: list[dict[str, Any]]
    lanes: tuple[str, ...] | None = None

    def seed_params(self, i: int = 0) -> Params:
        """The params of ``seeds[i]``."""
        return seeds_lib.unstack(self.params, i)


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


def _per_seed(data, num_seeds: int, what: str) -> list[data_lib.Dataset]:
    if isinstance(data, data_lib.Dataset):
        return [data] * num_seeds
    data = list(data)
    if len(data) != num_seeds:
        raise TrainingError(
            f"{len(data)} {what} datasets for {num_seeds} seeds; pass one or one per seed"
        )
    return data


def read_run_seeds(workdir: str) -> list[int]:
    """The seeds a ``train`` workdir trains (its ``run.json``), one per lane."""
    info = io.read_json(os.path.join(workdir, "run.json"))
    if "seeds" not in info:
        raise TrainingError(
            f"{workdir}/run.json names no seeds (a run of an older layout); retrain"
        )
    return [int(s) for s in info["seeds"]]


def read_run_lanes(workdir: str) -> list[str] | None:
    """The lane names of a ``train`` workdir (its ``run.json``), or None if it names none."""
    lanes = io.read_json(os.path.join(workdir, "run.json")).get("lanes")
    return None if lanes is None else [str(x) for x in lanes]


def load_params(
    preco: PreCo, workdir: str, seed: int | None = None, lane: str | None = None
) -> tuple[Params, int]:
    """Params and step of a ``train`` workdir of ``preco``: its ``final/`` params unless a
    checkpoint is newer (or ``final/`` does not read), else the newest good checkpoint.

    ``seed`` picks one of the run's seeds (optional when it trained one); in a run of named
    lanes ``lane`` picks one instead.

    Raises:
      FileNotFoundError: neither ``final/`` nor ``checkpoints/``.
      TrainingError: ``seed`` or ``lane`` is not one of the run's, or is needed and not given.
      checkpoint.CheckpointError: no checkpoint, or none that reads and verifies.
      NonFiniteError: the checkpoint's params hold NaN or inf.
    """
    ckpt_dir = os.path.join(workdir, "checkpoints")
    have_final = os.path.isdir(os.path.join(workdir, FINAL))
    if not os.path.isdir(ckpt_dir) and not have_final:
        raise FileNotFoundError(f"{workdir}: no checkpoints/ folder")
    run_seeds = read_run_seeds(workdir)
    run_lanes = read_run_lanes(workdir)
    if run_lanes is not None or lane is not None:
        if run_lanes is None:
            raise TrainingError(f"{workdir} names no lanes; pick a seed, not lane {lane!r}")
        if lane not in run_lanes:
            raise TrainingError(f"{workdir} trains lanes {run_lanes}; name one, not {lane!r}")
        i = run_lanes.index(lane)
    else:
        if seed is None and len(run_seeds) > 1:
            raise TrainingError(f"{workdir} trains seeds {run_seeds}; name one")
        if seed is not None and seed not in run_seeds:
            raise TrainingError(f"{workdir} trains seeds {run_seeds}, not seed {seed}")
        i = 0 if seed is None else run_seeds.index(seed)
    template = state_template(preco, len(run_seeds))
    restored = _restore_final(workdir, template.params, _newest_step(ckpt_dir))
    source = os.path.join(workdir, FINAL)
    if restored is None:
        source = ckpt_dir
        if not os.path.isdir(ckpt_dir):
            raise FileNotFoundError(f"{workdir}: no checkpoints/ folder, and final/ is empty")
        state, meta = restore_newest(ckpt_dir, template)
        restored = (state.params, meta)
    stacked, meta = restored
    params = jax.tree.map(lambda x: np.asarray(x)[i], stacked)
    bad = _nonfinite_leaves(params)
    if bad:
        raise NonFiniteError(f"{source}/{meta['step']}: non-finite params in {bad[0]}")
    return params, int(meta["step"])


FINAL = "final"  # a finished run's params alone: ``final/<step>/``


def _steps(folder: str) -> list[int]:
    """The step folders of a checkpoint ``folder`` (none if it is missing), unread."""
    return (
        sorted(int(n) for n in os.listdir(folder) if n.isdigit()) if os.path.isdir(folder) else []
    )


def _newest_step(ckpt_dir: str) -> int | None:
    return max(_steps(ckpt_dir), default=None)


def _save_final(workdir: str, params: Any, step: int, meta: dict) -> None:
    """Writes ``workdir/final/<step>/`` (the stacked params and ``meta``) unless there."""
    ckpt = make_checkpointer(os.path.join(workdir, FINAL), max_to_keep=1)
    try:
        if step not in ckpt.steps():
            ckpt.save(step, jax.device_get(params), meta)
    finally:
        ckpt.close()


def _restore_final(workdir: str, template: Any, newest: int | None):
    """``(stacked params, meta)`` of ``workdir/final/`` if no checkpoint is newer than it
    (a run trained on after its export), else None; an unreadable one is None when there
    are checkpoints to fall back to (``CheckpointError`` otherwise)."""
    d = os.path.join(workdir, FINAL)
    if not os.path.isdir(d):
        return None
    ckpt = make_checkpointer(d, max_to_keep=1)
    try:
        steps = ckpt.steps()
        if not steps or (newest is not None and newest > max(steps)):
            return None
        return ckpt.restore_latest(template)
    except CheckpointError as e:
        if newest is None:
            raise
        # Set aside, so that the next export writes it again from the checkpoints.
        quarantine = d.rstrip("/") + "_corrupt"
        os.makedirs(quarantine, exist_ok=True)
        for step in steps:
            dest = os.path.join(quarantine, str(step))
            if os.path.exists(dest):
                shutil.rmtree(dest)
            shutil.move(os.path.join(d, str(step)), dest)
        print(
            f"warning: {d} does not read ({str(e).splitlines()[0]}); moved to {quarantine}, "
            "reading the checkpoints",
            file=sys.stderr,
            flush=True,
        )
        return None
    finally:
        ckpt.close()


def export_final(preco: PreCo, workdir: str) -> str:
    """Writes ``final/`` for a finished run from before it was written on completion: the
    params of the newest checkpoint (the caller knows the run is finished). Idempotent;
    returns the folder."""
    ckpt_dir, folder = os.path.join(workdir, "checkpoints"), os.path.join(workdir, FINAL)
    newest, exported = _newest_step(ckpt_dir), _steps(folder)
    if newest is None and not exported:
        raise FileNotFoundError(f"{workdir}: no checkpoints/ folder")
    if newest is None or newest in exported:
        return folder
    state, meta = restore_newest(ckpt_dir, state_template(preco, len(read_run_seeds(workdir))))
    extra = {k: v for k, v in meta.items() if k not in ("step", "sha256")}
    _save_final(workdir, state.params, int(meta["step"]), extra)
    return folder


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


def _joined(values) -> str:
    return "/".join(_fmt(v) for v in values)


def _first_nonfinite(out: dict[str, np.ndarray], first_step: int, names: Sequence[str]):
    """What is wrong at the first step and seed of a call whose loss or gradient norm is
    not finite, or None when all are finite."""
    loss, gnorm = out["loss"], out["grad_norm"]
    bad = ~(np.isfinite(loss) & np.isfinite(gnorm))
    if not bad.any():
        return None
    k, i = map(int, np.argwhere(bad)[0])
    what = f"non-finite loss {loss[k, i]}"
    if np.isfinite(loss[k, i]):
        what = f"non-finite gradient (norm {gnorm[k, i]}; the loss {loss[k, i]:.4f} is finite)"
    return f"{what} at step {first_step + k} ({names[i]})"


def _train_data(datasets: list[data_lib.Dataset], shared: bool) -> TrainData:
    if shared:
        ds = datasets[0]
        return TrainData(
            np.asarray(ds.observations, np.float32),
            np.asarray(ds.actions, np.float32),
            np.full(len(datasets), ds.num_episodes, np.int32),
        )
    padded = seeds_lib.pad_stack(
        [
            (np.asarray(d.observations, np.float32), np.asarray(d.actions, np.float32))
            for d in datasets
        ]
    )
    return TrainData(*padded.arrays, padded.num_episodes)


def train(
    preco: PreCo,
    train_data: data_lib.Dataset | Sequence[data_lib.Dataset],
    test_data: data_lib.Dataset | Sequence[data_lib.Dataset],
    workdir: str,
    num_steps: int,
    seeds: Sequence[int] = (0,),
    checkpoint_every: int = 500,
    eval_every: int = 500,
    log_every: int = 100,
    steps_per_call: int | None = None,
    max_to_keep: int = 3,
    batch_transform: BatchTransform | None = None,
    seed_batching: str = "vmap",
    log: Callable[[str], None] = print,
    devices: Sequence[jax.Device] | None = None,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    lanes: Sequence[str] | None = None,
    init_params: Sequence[Params] | None = None,
) -> TrainResult:
    """Trains (or resumes) ``preco`` for ``seeds`` in ``workdir`` until ``num_steps``.

        ``train_data`` / ``test_data``: one dataset for every seed, or one per seed (their
        episode counts may differ). ``steps_per_call`` steps run per jitted call (default: the
        gcd of the three intervals, which it must divide). ``batch_transform`` (traced,
        ``program.make_chunk``) alters batches (fault injection in tests). ``seed_batching``
    (``program.SEED_BATCHING``) is speed only: a run may resume under the other. ``devices``
        (default ``jax.devices()``) share each batch. ``deadline`` is checked after each
        checkpoint save and its step's evaluation; the save comes first, so a run killed while
        it evaluates evaluates that step again when it resumes.

        Lanes: by default each entry of ``seeds`` is one lane of the program, named by its
        seed. ``lanes`` names the lanes instead (distinct names, one per entry of ``seeds``,
        which may then repeat: two models of one seed), and ``init_params`` gives each lane's
        initial params (normaliser included) in place of ``preco.init`` from its seed; the data
        order is still the seed's. ``lanes.py`` trains a plain and an oracle PreCo this way.
        Raises TrainingError, NonFiniteError, CheckpointError, budget.BudgetExceeded.
    """
    config = preco.config
    seeds = tuple(int(s) for s in seeds)
    if not seeds or min(seeds) < 0 or (lanes is None and len(set(seeds)) != len(seeds)):
        raise TrainingError(f"seeds must be distinct non-negative integers, got {list(seeds)}")
    if lanes is not None:
        lanes = tuple(str(x) for x in lanes)
        if len(lanes) != len(seeds) or len(set(lanes)) != len(lanes) or not all(lanes):
            raise TrainingError(
                f"lanes must be {len(seeds)} distinct names, one per seed entry; got {list(lanes)}"
            )
    if init_params is not None and len(init_params) != len(seeds):
        raise TrainingError(f"{len(init_params)} initial params for {len(seeds)} lanes")
    names = lanes or tuple(f"seed {s}" for s in seeds)
    intervals = {
        "num_steps": num_steps,
        "checkpoint_every": checkpoint_every,
        "eval_every": eval_every,
        "log_every": log_every,
    }
    for name, v in intervals.items():
        if v < 1:
            raise TrainingError(f"{name} must be >= 1, got {v}")
    gcd = math.gcd(checkpoint_every, eval_every, log_every)
    per_call = gcd if steps_per_call is None else steps_per_call
    if per_call < 1 or gcd % per_call:
        raise TrainingError(
            f"steps_per_call={per_call} must divide log_every, eval_every and checkpoint_every "
            f"(their gcd is {gcd})"
        )
    if seed_batching not in SEED_BATCHING:
        raise TrainingError(f"seed_batching must be one of {SEED_BATCHING}, got {seed_batching!r}")
    shared = isinstance(train_data, data_lib.Dataset)
    train_sets = _per_seed(train_data, len(seeds), "training")
    test_sets = _per_seed(test_data, len(seeds), "test")
    for s, tr, te in zip(seeds, train_sets, test_sets, strict=True):
        check_data(config, tr, f"training data of seed {s}")
        check_data(config, te, f"test data of seed {s}")
        if tr.num_episodes < config.batch_size:
            raise TrainingError(
                f"training data of seed {s} has {tr.num_episodes} episodes, "
                f"fewer than batch_size={config.batch_size}"
            )
    if len({d.observations.shape[1:] for d in train_sets}) > 1:
        raise TrainingError("the seeds' training episodes differ in length or sensors")
    mesh = sharding.data_mesh(None if devices is None else list(devices))
    n_dev = mesh.devices.size
    if config.batch_size % n_dev:
        raise TrainingError(
            f"batch_size={config.batch_size} does not split over {n_dev} devices; "
            f"use a multiple of {n_dev}"
        )
    os.makedirs(workdir, exist_ok=True)
    workdir_lib.check_run_file(
        workdir, workdir_lib.run_info(config, seeds, train_sets, test_sets, lanes)
    )
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    ids, id_key = (lanes, "lane") if lanes is not None else (seeds, "seed")

    state = seeds_lib.stack(
        [
            init_state(
                preco,
                s,
                None if p is not None else compute_normalizer(tr.observations, tr.actions),
                p,
            )
            for s, tr, p in zip(seeds, train_sets, init_params or [None] * len(seeds), strict=True)
        ]
    )

    def ckpt_meta(state) -> dict:
        epochs, positions = jax.device_get((state.epoch, state.position))
        return {
            "seeds": list(seeds),
            **({"lanes": list(lanes)} if lanes else {}),
            "epoch": np.asarray(epochs).tolist(),
            "position": np.asarray(positions).tolist(),
        }

    ckpt = make_checkpointer(os.path.join(workdir, "checkpoints"), max_to_keep=max_to_keep)
    last_good = None
    try:
        restored = ckpt.restore_latest(state)
        if restored is not None:
            state, meta = restored
            last_good = os.path.join(ckpt.directory, str(meta["step"]))
            log(f"resuming from {last_good} (step {meta['step']}/{num_steps})")
            train_metrics, test_metrics = workdir_lib.truncate_metrics(
                metrics_path, int(meta["step"]), ids, id_key
            )
        elif _steps(os.path.join(workdir, FINAL)):
            raise TrainingError(
                f"{workdir} holds a finished run's final/ params but no checkpoints/ to resume "
                "from; read it with load_params, or train in a new workdir"
            )
        else:
            log(f"new run in {workdir}")
            train_metrics, test_metrics = workdir_lib.truncate_metrics(metrics_path, 0, ids, id_key)
        step = int(np.asarray(state.step)[0])
        # A checkpoint whose step is due an evaluation that did not finish (killed after the save).
        unevaluated = (
            restored is not None
            and (step % eval_every == 0 or step == num_steps)
            and any(m.get("step") != step for m in test_metrics)
        )
        if step >= num_steps and not unevaluated:
            log(f"already trained to step {step}; nothing to do for num_steps={num_steps}")
            _save_final(workdir, state.params, step, ckpt_meta(state))
            return TrainResult(
                jax.device_get(state.params), step, seeds, train_metrics, test_metrics, lanes
            )

        kind = mesh.devices.flat[0].device_kind
        what = (
            f"{len(lanes)} lanes ({', '.join(lanes)})"
            if lanes is not None
            else f"{len(seeds)} {'seed' if len(seeds) == 1 else 'seeds'} ({', '.join(map(str, seeds))})"
        )
        log(
            f"training {what} on {n_dev} {'device' if n_dev == 1 else 'devices'} "
            f"({kind}), {per_call} steps per call"
        )
        state = sharding.replicate(state, mesh)
        data = sharding.replicate(_train_data(train_sets, shared), mesh)
        evaluator = model_eval.cached_evaluator(preco, config.eval_batch_size)
        first_eval = True

        def evaluate(params, step, last_good):
            """Every lane's test metrics at ``step``, appended to the metrics file."""
            nonlocal first_eval
            if first_eval:
                log(
                    f"evaluating on {test_sets[0].num_episodes} test episodes per seed "
                    "(first call compiles)"
                )
                first_eval = False
            params = jax.device_get(params)
            records = []
            for i, (s, te) in enumerate(zip(seeds, test_sets, strict=True)):
                ev = evaluator(seeds_lib.unstack(params, i), te)
                if not np.isfinite(ev["loss"]):
                    raise NonFiniteError(
                        f"non-finite test NLL ({float(ev['loss'])}) at step {step} ({names[i]}): "
                        "the test data hold values the model cannot score (e.g. beyond "
                        f"float32 range after normalisation). Last good checkpoint: {last_good or 'none'}"
                    )
                lane = {"lane": lanes[i]} if lanes is not None else {}
                rec = io.to_jsonable({"step": step, "split": "test", "seed": s, **lane, **ev})
                io.append_jsonl(metrics_path, rec)
                records.append(rec)
            per_h = np.asarray([r["nll_per_horizon"] for r in records], float)
            log(
                f"step {step}/{num_steps} | test  nll {_joined([r['loss'] for r in records])} "
                f"(h1 {_joined(per_h[:, 0])}, h{per_h.shape[1]} {_joined(per_h[:, -1])})"
            )
            return records

        if unevaluated:
            # The file may hold some lanes' records of this step: rewrite them all.
            train_metrics, test_metrics = workdir_lib.truncate_metrics(
                metrics_path, step, ids, id_key, keep_test_at=False
            )
            test_metrics = evaluate(state.params, step, last_good)
        compiled: dict[int, Callable] = {}
        acc = {"loss": np.zeros(len(seeds)), "n": 0, "timed_n": 0, "timed_s": 0.0}
        run_steps, run_s = 0, 0.0  # for the ETA: training calls only
        while step < num_steps:
            n = min(per_call, num_steps - step)
            if n not in compiled:
                log(
                    f"compiling the train program ({n} steps x {len(seeds)} lanes per call; "
                    "can take a minute on CPU)"
                )
                t0 = time.perf_counter()
                fn = make_chunk(preco, n, shared, mesh, batch_transform, seed_batching)
                compiled[n] = fn.lower(state, data).compile()
                log(f"compiled in {time.perf_counter() - t0:.1f} s")
            t0 = time.perf_counter()
            state, out = compiled[n](state, data)
            out = jax.device_get(out)  # the call's one host synchronisation
            secs = time.perf_counter() - t0
            bad = _first_nonfinite(out, step + 1, names)
            if bad:
                raise NonFiniteError(f"{bad}; stopped. Last good checkpoint: {last_good or 'none'}")
            step += n
            acc["loss"] += out["loss"].astype(np.float64).sum(0)
            acc["n"] += n
            acc["timed_n"] += n
            acc["timed_s"] += secs
            run_steps, run_s = run_steps + n, run_s + secs
            if step % log_every == 0 or step == num_steps:
                sps = acc["timed_n"] / max(acc["timed_s"], 1e-9)
                nll_h = out["nll_per_horizon"][-1]  # [S, K], the interval's last step
                epochs = np.asarray(jax.device_get(state.epoch))
                train_metrics = []
                for i, s in enumerate(seeds):
                    rec = io.to_jsonable(
                        {
                            "step": step,
                            "split": "train",
                            "seed": s,
                            **({"lane": lanes[i]} if lanes is not None else {}),
                            "loss": acc["loss"][i] / acc["n"],
                            "grad_norm": out["grad_norm"][-1, i],
                            "nll_per_horizon": nll_h[i],
                            "steps_per_sec": sps,
                            "epoch": epochs[i],
                        }
                    )
                    io.append_jsonl(metrics_path, rec)
                    train_metrics.append(rec)
                eta = (num_steps - step) * run_s / run_steps
                unit = "lane" if lanes is not None else "seed"
                seed_steps = f" ({sps * len(seeds):.1f} {unit}-steps/s)" if len(seeds) > 1 else ""
                log(
                    f"step {step}/{num_steps} | train nll {_joined(acc['loss'] / acc['n'])} "
                    f"(h1 {_joined(nll_h[:, 0])}, h{nll_h.shape[1]} {_joined(nll_h[:, -1])}) | "
                    f"{sps:.2f} steps/s{seed_steps} | ETA {budget.format_duration(eta)}"
                )
                acc = {"loss": np.zeros(len(seeds)), "n": 0, "timed_n": 0, "timed_s": 0.0}
            if step % checkpoint_every == 0 or step == num_steps:
                last_good = ckpt.save(step, state, ckpt_meta(state))
            # After the save: on CPU at the paper size one evaluation takes many minutes, and
            # a kill then must not lose the steps before it.
            if step % eval_every == 0 or step == num_steps:
                test_metrics = evaluate(state.params, step, last_good)
            if step % checkpoint_every == 0 and step < num_steps and deadline.expired():
                log(f"time budget reached at step {step}/{num_steps}; saved {last_good}")
                raise budget.BudgetExceeded
        _save_final(workdir, state.params, step, ckpt_meta(state))
        return TrainResult(
            jax.device_get(state.params), step, seeds, train_metrics, test_metrics, lanes
        )
    finally:
        ckpt.close()
