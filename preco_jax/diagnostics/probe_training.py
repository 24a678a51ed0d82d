"""Training probes (``probes.py``): S seeds of one probe as one compiled program.

``train_probe`` stacks params, optimizer state and keys on a leading seed axis ``[S, ...]``
(``training.seeds``) and vmaps one Adam step over it, ``chunk_steps`` steps per call under
``lax.scan``, with a verified orbax checkpoint after each call. Seed ``s`` draws its
batches from ``PRNGKey(s)`` and its own episodes only, so it ends bitwise where it would
trained alone; a rerun resumes from the newest checkpoint.

Selection on validation (``train_probe_selected``). Every ``eval_every`` steps each seed is
scored on its validation episodes (whole episodes held out of its training split), one
score per selection (``SELECTIONS``: all steps, and each window of ``windows.WINDOWS``):
the mean over episodes of the episode's mean shape CE over the selection's steps. For each
selection the seed keeps the trainable params of its best score so far (early stopping on
the best validation checkpoint), so the probe judged on a window is the one whose training
length was chosen on that window's validation steps. The diagnostic and every baseline get
this same rule and the same step budget.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from preco_jax import budget
from preco_jax import data as data_lib
from preco_jax.diagnostics.probes import Probe, episode_targets
from preco_jax.diagnostics.windows import WINDOWS, window_masks
from preco_jax.training import seeds as seeds_lib
from preco_jax.training.checkpoint import CheckpointError, make_checkpointer, restore_newest


def init_key(seed: int, kind_index: int) -> jax.Array:
    """The init key of probe kind ``kind_index`` of model seed ``seed``: every experiment
    derives it so, so a probe trained beside others is the probe trained alone."""
    return jax.random.PRNGKey(1000 * seed + kind_index)


def train_seed(seed: int, kind_index: int) -> int:
    """The training seed (batch order) of probe kind ``kind_index`` of model seed ``seed``."""
    return seed + 17 * kind_index


def _sample_batch(key: jax.Array, num_valid: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size]`` episode indices, uniform with replacement over ``range(num_valid)``.

    With replacement (``randint``) rather than a shuffled prefix (``seeds.episode_order``):
    the draw depends on ``key`` and the seed's own traced ``num_valid`` only, so neither
    the padding to ``N_max`` nor the seeds beside it change it; it needs no sort over
    ``N_max`` per step and no branch for ``num_valid < batch_size``; and a repeated episode
    in a batch of ``batch_size << num_valid`` is rare and leaves the gradient unbiased."""
    return jax.random.randint(key, (batch_size,), 0, num_valid, dtype=jnp.int32)


# A seed axis of size 1 is degenerate: XLA drops it and compiles the unbatched program,
# whose kernels sum in another order (on CPU the weight-gradient matmul becomes a YNNPACK
# fusion instead of Eigen's batched dot, and a sum over several axes is emitted over another
# collapsed shape, [1, B, T, H] instead of [S, B*T, H]), so one seed alone would differ in
# the last bits from itself beside others. One seed therefore runs on two lanes, the second
# a copy of the first whose results are dropped; every S >= 2 compiles the same per-seed
# arithmetic (checked for S = 2..5 on CPU).
_MIN_LANES = 2


def _pad_lanes(tree: Any, lanes: int) -> Any:
    """Leaves ``[S, ...]`` -> ``[lanes, ...]``, the extra lanes copies of lane 0."""

    def pad(x):
        extra = lanes - x.shape[0]
        return x if extra <= 0 else jnp.concatenate([x, jnp.repeat(x[:1], extra, 0)])

    return jax.tree.map(pad, tree)


@functools.lru_cache(maxsize=16)
def _optimizer(probe: Probe):
    """The optimizer and its jitted init for stacked params (``[S, ...]`` -> state ``[S, ...]``)."""
    opt = optax.adam(probe.config.learning_rate)
    return opt, jax.jit(jax.vmap(opt.init))


@functools.lru_cache(maxsize=16)
def _train_chunk(probe: Probe, num_steps: int, shared_data: bool):
    """Jitted ``(params, opt_state, rng, xs, us, y, num_episodes) -> (params, opt_state, rng,
    losses [num_steps, S])`` for S seeds at once.

    ``params``, ``opt_state``, ``rng [S, 2]`` and ``num_episodes [S]`` are stacked on the seed
    axis. The data ``xs [N, T, D]``, ``us [N, T, A]`` and ``y`` (leaves ``[N, ...]``) are one
    copy read by every seed if ``shared_data``, else stacked ``[S, N_max, ...]``."""
    opt, _ = _optimizer(probe)
    b = probe.config.batch_size
    data_axis = None if shared_data else 0

    def batch_loss(trainable, frozen, xs, us, y):
        p = {"trainable": trainable, "frozen": frozen}
        total, _ = jax.vmap(probe.loss, in_axes=(None, 0, 0, 0))(p, xs, us, y)
        return jnp.mean(total)

    def seed_step(params, opt_state, rng, xs, us, y, n):
        """One Adam step of one seed (unbatched over seeds); ``n`` is its episode count."""
        rng, k = jax.random.split(rng)
        idx = _sample_batch(k, n, b)
        val, g = jax.value_and_grad(batch_loss)(
            params["trainable"],
            params["frozen"],
            xs[idx],
            us[idx],
            jax.tree.map(lambda a: a[idx], y),
        )
        upd, opt_state = opt.update(g, opt_state, params["trainable"])
        params = {**params, "trainable": optax.apply_updates(params["trainable"], upd)}
        return params, opt_state, rng, val

    step = jax.vmap(seed_step, in_axes=(0, 0, 0, data_axis, data_axis, data_axis, 0))

    def run(params, opt_state, rng, xs, us, y, num_episodes):
        num_seeds = rng.shape[0]
        lanes = max(num_seeds, _MIN_LANES)
        carry = _pad_lanes((params, opt_state, rng), lanes)
        num_episodes = _pad_lanes(num_episodes, lanes)
        if not shared_data:
            xs, us, y = _pad_lanes((xs, us, y), lanes)

        def body(carry, _):
            params, opt_state, rng, val = step(*carry, xs, us, y, num_episodes)
            return (params, opt_state, rng), val

        carry, losses = jax.lax.scan(body, carry, None, length=num_steps)
        params, opt_state, rng = jax.tree.map(lambda x: x[:num_seeds], carry)
        return params, opt_state, rng, losses[:, :num_seeds]

    return jax.jit(run)


# The steps a validation score averages: every step, or one window's.
SELECTIONS = ("all", *WINDOWS)


def selection_masks(phase: np.ndarray | None, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """``{selection: bool [N, T]}`` for ``SELECTIONS``; without phase labels only ``all``."""
    masks = {"all": np.ones(shape, bool)}
    if phase is not None:
        masks.update(window_masks(np.asarray(phase)))
    return masks


def masked_episode_mean(ce: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``[N']`` each episode's mean of ``ce [N, T]`` over its ``mask [N, T]`` steps, for the
    N' episodes with at least one."""
    has = mask.any(1)
    m = mask[has].astype(np.float64)
    return (np.asarray(ce, np.float64)[has] * m).sum(1) / m.sum(1)


class Validation(NamedTuple):
    """Validation episodes of every seed, how often to score them, and by which of the
    probe's per-step losses (``probe.loss``'s parts: ``ce`` of the shape probes, ``se`` of
    the turntable's angle probes)."""

    data: Any  # one Dataset for every seed, or S of them
    every: int  # steps between scores (and candidate checkpoints)
    score: str = "ce"


class Selected(NamedTuple):
    """``train_probe_selected``'s result; ``selections`` names the columns."""

    params: dict[str, Any]  # {selection: full params stacked [S, ...]} (host numpy)
    val_ce: np.ndarray  # [S, len(selections)] best validation score (inf: never scored)
    # (the mean per-step ``Validation.score``: the shape CE unless the probe scores another)
    step: np.ndarray  # [S, len(selections)] the step it was reached at
    selections: tuple[str, ...]
    losses: list[list[float]]  # per call, the S seeds' mean training losses


class ProbeState(NamedTuple):
    """What a probe's training checkpoints, stacked on the seed axis: resuming from it
    continues bitwise."""

    params: Any  # leaves [S, ...]
    opt_state: Any  # leaves [S, ...]
    rng: jax.Array  # uint32 [S, 2], each seed's batch-sampling key
    step: jax.Array  # int32 [], steps done (shared by the seeds)


def _initial_state(probe: Probe, params: Any, seeds: Sequence[int]) -> ProbeState:
    _, init_opt = _optimizer(probe)
    return ProbeState(
        params,
        init_opt(params["trainable"]),
        jnp.asarray(np.stack([jax.random.PRNGKey(s) for s in seeds])),
        jnp.asarray(0, jnp.int32),
    )


def _device_data(train_data, num_seeds: int, targets=episode_targets):
    """``(shared, xs, us, y, num_episodes [S])`` on device from one Dataset or S of them;
    ``targets(ds)`` gives ``y`` (leaves ``[N, ...]``)."""
    if isinstance(train_data, data_lib.Dataset):
        datasets = [train_data]
    else:
        datasets = list(train_data)
        if len(datasets) != num_seeds:
            raise ValueError(f"{len(datasets)} datasets for {num_seeds} seeds")
    if empty := [i for i, d in enumerate(datasets) if d.num_episodes < 1]:
        raise ValueError(f"datasets {empty} have no episodes")
    if len(datasets) == 1:  # one copy read by every seed (or one seed's own data)
        (ds,) = datasets
        tree = {"xs": ds.observations, "us": ds.actions, "y": targets(ds)}
        tree = jax.tree.map(jnp.asarray, tree)
        n = jnp.full((num_seeds,), ds.num_episodes, jnp.int32)
        return True, tree["xs"], tree["us"], tree["y"], n
    padded = seeds_lib.pad_stack(
        [{"xs": d.observations, "us": d.actions, "y": targets(d)} for d in datasets]
    )
    tree = jax.tree.map(jnp.asarray, padded.arrays)
    return False, tree["xs"], tree["us"], tree["y"], jnp.asarray(padded.num_episodes)


def _check_saved(checkpoint_dir: str, seeds: list[int], selecting: bool) -> None:
    """ValueError if ``checkpoint_dir`` holds probe training of other seeds than ``seeds``,
    or with validation selection where ``selecting`` is False (or the reverse).

    Checked on the metadata before any state is read: a template of another S would not
    restore, and ``restore_latest`` would take that for corruption and quarantine it."""
    meta = saved_meta(checkpoint_dir)
    if meta is None:
        return
    saved = [int(s) for s in meta["seeds"]]
    if saved != seeds:
        raise ValueError(
            f"{checkpoint_dir} holds probe training of seeds {saved} (S={len(saved)}); "
            f"asked to resume it with seeds {seeds} (S={len(seeds)})"
        )
    if meta.get("selections") != (list(SELECTIONS) if selecting else None):
        have = "with" if "selections" in meta else "without"
        raise ValueError(
            f"{checkpoint_dir} holds probe training {have} validation selection "
            f"(selections {meta.get('selections')}); this run "
            f"{'selects on' if selecting else 'has no'} validation, remove it to retrain"
        )


def train_probe(
    probe: Probe,
    params: Any,
    train_data,
    num_steps: int,
    seeds: Sequence[int],
    checkpoint_dir: str | None = None,
    chunk_steps: int = 100,
    log: Callable[[str], None] = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    targets: Callable[[data_lib.Dataset], dict[str, np.ndarray]] = episode_targets,
) -> tuple[Any, list[list[float]]]:
    """``_train`` without validation: the params after ``num_steps`` (see ``_train``)."""
    params, losses, _ = _train(
        probe,
        params,
        train_data,
        num_steps,
        seeds,
        checkpoint_dir,
        chunk_steps,
        log,
        deadline,
        targets,
        None,
    )
    return params, losses


def train_probe_selected(
    probe: Probe,
    params: Any,
    train_data,
    validation: Validation,
    num_steps: int,
    seeds: Sequence[int],
    checkpoint_dir: str | None = None,
    chunk_steps: int = 100,
    log: Callable[[str], None] = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    targets: Callable[[data_lib.Dataset], dict[str, np.ndarray]] = episode_targets,
) -> Selected:
    """``_train`` scoring ``validation`` every ``validation.every`` steps (module docstring):
    for each selection, each seed's params at its best validation score (a selection no
    validation episode has steps in keeps the final params). ``targets``: as ``_train``'s."""
    final, losses, best = _train(
        probe,
        params,
        train_data,
        num_steps,
        seeds,
        checkpoint_dir,
        chunk_steps,
        log,
        deadline,
        targets,
        validation,
    )
    return _selected(final, best, losses)


def _selected(final: Any, best: dict, losses) -> Selected:
    chosen = {}
    for j, sel in enumerate(SELECTIONS):
        never = ~np.isfinite(best["val"][:, j])
        trainable = jax.tree.map(
            lambda b, f, never=never: np.where(never.reshape((-1,) + (1,) * (f.ndim - 1)), f, b),
            best["trainable"][sel],
            final["trainable"],
        )
        chosen[sel] = {**final, "trainable": trainable}
    return Selected(chosen, np.asarray(best["val"]), np.asarray(best["step"]), SELECTIONS, losses)


def _val_sets(validation: Validation, num_seeds: int):
    """Per seed ``(dataset, targets on device, {selection: mask [N, T]})``."""
    data = validation.data
    sets = [data] * num_seeds if isinstance(data, data_lib.Dataset) else list(data)
    if len(sets) != num_seeds:
        raise ValueError(f"{len(sets)} validation datasets for {num_seeds} seeds")
    if empty := [i for i, d in enumerate(sets) if d.num_episodes < 1]:
        raise ValueError(f"validation datasets {empty} have no episodes")
    if validation.every < 1:
        raise ValueError(f"validation every must be >= 1 step, got {validation.every}")
    out = []
    for d in sets:
        masks = selection_masks(d.labels.get("phase"), d.observations.shape[:2])
        out.append((d, masks))
    return out


def _val_scores(probe: Probe, params: Any, val_sets, targets, score: str) -> np.ndarray:
    """``[S, len(SELECTIONS)]`` validation scores (the per-step loss part ``score``) of the
    stacked ``params`` (nan where a seed's validation episodes have no step of a selection)."""
    from preco_jax.diagnostics.probes import make_eval_fn

    evaluate = make_eval_fn(probe, targets=targets)
    scores = np.full((len(val_sets), len(SELECTIONS)), np.nan)
    for i, (ds, masks) in enumerate(val_sets):
        parts = evaluate(seeds_lib.unstack(params, i), ds)
        if score not in parts:
            raise ValueError(
                f"validation score {score!r} is not one of the {probe.kind} probe's losses "
                f"({', '.join(sorted(parts))})"
            )
        ce = parts[score]
        for j, sel in enumerate(SELECTIONS):
            if sel in masks and masks[sel].any():
                scores[i, j] = masked_episode_mean(ce, masks[sel]).mean()
    return scores


def _update_best(best: dict, params: Any, scores: np.ndarray, step: int) -> dict:
    """``best`` with each (seed, selection) whose score improved taking ``params``'s
    trainable leaves of that seed."""
    better = np.isfinite(scores) & (scores < best["val"])
    trainable = {}
    for j, sel in enumerate(SELECTIONS):
        b = better[:, j]
        trainable[sel] = jax.tree.map(
            lambda old, new, b=b: np.where(b.reshape((-1,) + (1,) * (old.ndim - 1)), new, old),
            best["trainable"][sel],
            jax.device_get(params["trainable"]),
        )
    return {
        "trainable": trainable,
        "val": np.where(better, scores, best["val"]).astype(np.float32),
        "step": np.where(better, step, best["step"]).astype(np.int32),
    }


def _initial_best(params: Any, num_seeds: int) -> dict:
    host = jax.device_get(params["trainable"])
    return {
        "trainable": {sel: jax.tree.map(np.array, host) for sel in SELECTIONS},
        "val": np.full((num_seeds, len(SELECTIONS)), np.inf, np.float32),
        "step": np.zeros((num_seeds, len(SELECTIONS)), np.int32),
    }


def _train(
    probe: Probe,
    params: Any,
    train_data: data_lib.Dataset | Sequence[data_lib.Dataset],
    num_steps: int,
    seeds: Sequence[int],
    checkpoint_dir: str | None = None,
    chunk_steps: int = 100,
    log: Callable[[str], None] = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    targets: Callable[[data_lib.Dataset], dict[str, np.ndarray]] = episode_targets,
    validation: Validation | None = None,
) -> tuple[Any, list[list[float]], dict | None]:
    """Trains ``params["trainable"]`` of S seeds at once for ``num_steps`` Adam steps each,
    on random episode batches; one vmapped step over the seeds in one compiled scan.

    Args:
      params: the probe's params stacked on a leading seed axis, leaves ``[S, ...]``
        (``seeds.stack`` of per-seed ``probe.init`` results).
      train_data: one Dataset shared by every seed, or S Datasets, one per seed (their
        episode counts may differ; see ``seeds.pad_stack``).
      seeds: S ints; seed ``seeds[i]`` samples its batches from ``PRNGKey(seeds[i])`` and
        its own episodes only, so it ends bitwise as it would trained alone.

    With ``checkpoint_dir``, the stacked state is checkpointed there (the verified orbax
    checkpointer of ``training.checkpoint``, newest 2 kept, the seeds in its metadata) after
    every ``chunk_steps``; a rerun with the same seeds resumes from the newest one and ends
    bitwise where an uninterrupted run would (other seeds: ValueError). ``deadline`` is
    checked after each saved chunk (``budget.BudgetExceeded``). ``targets(ds)`` gives the
    per-episode targets ``probe.loss`` reads (default ``episode_targets``: shape, size, yaw;
    ``diagnostics/orientation.py`` passes the turntable angle's).

    With ``validation``, every seed is also scored at each multiple of
    ``validation.every`` steps (a call ends there or at the next checkpoint, whichever
    comes first) and the best params per selection are kept (``_update_best``) and
    checkpointed beside the state.

    Returns:
      ``(params, losses, best)``: params stacked ``[S, ...]`` (host numpy), per call the S
      seeds' mean losses, and the best-so-far record (None without validation). A
      non-finite loss raises FloatingPointError (the last good checkpoint is kept).
    """
    if isinstance(seeds, (int, np.integer)):
        raise TypeError(f"seeds must be a sequence of ints (S seeds), got the int {seeds}")
    seeds = [int(s) for s in seeds]
    if num_steps < 1 or chunk_steps < 1:
        raise ValueError(f"num_steps and chunk_steps must be >= 1, got {num_steps}, {chunk_steps}")
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
    if seeds_lib.num_seeds(params) != len(seeds):
        raise ValueError(
            f"params are stacked for {seeds_lib.num_seeds(params)} seeds, "
            f"got {len(seeds)} seeds {seeds}"
        )
    shared, xs, us, y, num_episodes = _device_data(train_data, len(seeds), targets)
    state = _initial_state(probe, params, seeds)
    chex.assert_shape(state.rng, (len(seeds), 2))
    val_sets = None if validation is None else _val_sets(validation, len(seeds))
    best = None if validation is None else _initial_best(params, len(seeds))
    losses: list[list[float]] = []
    ckpt = None
    if checkpoint_dir is not None:
        _check_saved(checkpoint_dir, seeds, validation is not None)
        ckpt = make_checkpointer(checkpoint_dir, max_to_keep=2)

    def saved_tree():
        return state if best is None else {"train": state, "best": best}

    try:
        if ckpt is not None:
            restored = ckpt.restore_latest(saved_tree())
            if restored is not None:
                tree, meta = restored
                if best is None:
                    state = ProbeState(*tree)
                else:
                    state, best = ProbeState(*tree["train"]), tree["best"]
                losses = [[float(v) for v in row] for row in meta["losses"]]
                log(f"[{probe.kind}] resuming at step {int(state.step)}/{num_steps}")
        first, timed_steps, timed_s = True, 0, 0.0
        while int(state.step) < num_steps:
            start = int(state.step)
            # A call ends at the next checkpoint or validation step, whichever comes first.
            ends = [num_steps, (start // chunk_steps + 1) * chunk_steps]
            if validation is not None:
                ends.append((start // validation.every + 1) * validation.every)
            n = min(ends) - start
            run = _train_chunk(probe, n, shared)
            if first:
                log(f"[{probe.kind}] compiling the probe's training chunk (first call)")
            t0 = time.perf_counter()
            p, o, r, chunk_losses = run(
                state.params, state.opt_state, state.rng, xs, us, y, num_episodes
            )
            chunk_losses = np.asarray(chunk_losses)  # [n, S]; waits for the chunk
            bad = ~np.isfinite(chunk_losses)
            if bad.any():  # before saving: the newest checkpoint stays the last good one
                t, i = np.argwhere(bad)[0]
                raise FloatingPointError(
                    f"[{probe.kind}] non-finite loss for seed {seeds[i]} at step {start + t + 1}"
                )
            state = ProbeState(p, o, r, state.step + n)
            losses.append([float(v) for v in chunk_losses.mean(0)])
            step = start + n
            val_note = ""
            if val_sets is not None and (step % validation.every == 0 or step == num_steps):
                scores = _val_scores(probe, p, val_sets, targets, validation.score)
                best = _update_best(best, p, scores, step)
                val_note = f" val {validation.score.upper()} " + "/".join(
                    f"{v:.4f}" for v in scores[:, 0]
                )
            if not first:  # the first chunk's time is mostly compilation
                timed_steps, timed_s = timed_steps + n, timed_s + time.perf_counter() - t0
            eta = (
                f", ETA {budget.format_duration((num_steps - step) * timed_s / timed_steps)}"
                if timed_steps
                else ""
            )
            per_seed = "/".join(f"{v:.4f}" for v in losses[-1])
            log(f"[{probe.kind}] step {step}/{num_steps} loss {per_seed}{val_note}{eta}")
            first = False
            if ckpt is not None and (step % chunk_steps == 0 or step == num_steps):
                meta = {"losses": losses, "seeds": seeds}
                if best is not None:
                    meta["selections"] = list(SELECTIONS)
                ckpt.save(step, saved_tree(), meta)
                if step < num_steps:
                    deadline.check()
        return jax.device_get(state.params), losses, best
    finally:
        if ckpt is not None:
            ckpt.close()


def saved_step(checkpoint_dir: str) -> int:
    """Steps done by the probe training checkpointed in ``checkpoint_dir`` (0 if none)."""
    if not os.path.isdir(checkpoint_dir):
        return 0
    ckpt = make_checkpointer(checkpoint_dir)
    try:
        return max(ckpt.steps(), default=0)
    finally:
        ckpt.close()


def saved_seeds(checkpoint_dir: str) -> list[int] | None:
    """The seeds of the probe training checkpointed in ``checkpoint_dir`` (None if none)."""
    meta = saved_meta(checkpoint_dir)
    return None if meta is None else [int(s) for s in meta["seeds"]]


def saved_meta(checkpoint_dir: str) -> dict | None:
    """The metadata of the newest checkpoint in ``checkpoint_dir`` whose metadata reads
    (None if none).

    Raises CheckpointError for a checkpoint that records no seeds (one written before
    probes trained S seeds at once: its state is not stacked)."""
    if not os.path.isdir(checkpoint_dir):
        return None
    mgr = ocp.CheckpointManager(os.path.abspath(checkpoint_dir))
    try:
        for step in sorted(mgr.all_steps(), reverse=True):
            try:
                meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
            except Exception:  # unreadable: restore_latest will quarantine it and fall back
                continue
            if "seeds" not in meta:
                raise CheckpointError(
                    f"{checkpoint_dir}/{step}: a probe checkpoint without seeds (the unstacked "
                    "one-seed format); remove it to retrain"
                )
            return dict(meta)
        return None
    finally:
        mgr.close()


def load_selected(probe: Probe, checkpoint_dir: str, template: Any) -> Selected:
    """``train_probe_selected``'s result from its newest verified checkpoint in
    ``checkpoint_dir`` (``template``: the stacked initial params)."""
    meta = saved_meta(checkpoint_dir)
    if meta is None or "selections" not in meta:
        raise CheckpointError(f"{checkpoint_dir}: no probe checkpoint with validation selection")
    if len(meta["seeds"]) != seeds_lib.num_seeds(template):
        raise ValueError(
            f"{checkpoint_dir} holds probe params of seeds {meta['seeds']}; the "
            f"template is stacked for S={seeds_lib.num_seeds(template)}"
        )
    tree = {
        "train": _initial_state(probe, template, meta["seeds"]),
        "best": _initial_best(template, len(meta["seeds"])),
    }
    tree, meta = restore_newest(checkpoint_dir, tree)
    final = jax.tree.map(
        np.asarray, {**template, "trainable": ProbeState(*tree["train"]).params["trainable"]}
    )
    return _selected(final, tree["best"], [[float(v) for v in row] for row in meta["losses"]])


def load_params(probe: Probe, checkpoint_dir: str, template: Any) -> Any:
    """The stacked params ``[S, ...]`` of the newest verified checkpoint of ``train_probe``
    in ``checkpoint_dir``, in the structure of ``template`` (the stacked initial params).

    ValueError if the checkpoint holds another number of seeds than ``template``, or was
    written with validation selection (``load_selected`` reads those)."""
    meta = saved_meta(checkpoint_dir)
    if meta is None:
        raise CheckpointError(f"{checkpoint_dir}: no probe checkpoint")
    if "selections" in meta:
        raise ValueError(
            f"{checkpoint_dir} holds probe training with validation selection; "
            "read it with load_selected"
        )
    saved = [int(s) for s in meta["seeds"]]
    if len(saved) != seeds_lib.num_seeds(template):
        raise ValueError(
            f"{checkpoint_dir} holds probe params of seeds {saved} (S={len(saved)}); "
            f"the template is stacked for S={seeds_lib.num_seeds(template)}"
        )
    return ProbeState(
        *restore_newest(checkpoint_dir, _initial_state(probe, template, saved))[0]
    ).params
