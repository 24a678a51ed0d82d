"""One active-collection run (a strategy and a seed) in its workdir: resumable, checked.

``train(config, seed, workdir, ...)`` writes

  run.json        the strategy, seed and every setting (a rerun with others is refused)
  checkpoints/    ``ActiveState`` after the warm-up (iteration 0) and every
                  ``checkpoint_every`` iterations: params, Adam, buffer, rng, counters
  metrics.jsonl   one line per iteration: env steps, buffer fill, learner NLL, actors'
                  contact and fingertip pressure, planned steps/s

Rerunning the same call resumes from the newest checkpoint that verifies and reproduces
the uninterrupted run (bitwise on CPU). A non-finite learner loss or gradient stops the
run with ``NonFiniteError`` before anything is saved, naming the last good checkpoint.
``deadline`` is checked after each save (``budget.BudgetExceeded``: rerun to continue).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np

from preco_jax import budget, io, sharding
from preco_jax.active.loop import ActiveConfig, make_program
from preco_jax.control.planner import PlannerConfig
from preco_jax.model.preco import Params, make_preco
from preco_jax.training.checkpoint import make_checkpointer, restore_newest
from preco_jax.training.train import NonFiniteError
from preco_jax.training.workdir import check_run_file, truncate_jsonl


def run_info(config: ActiveConfig, seed: int) -> dict:
    """What identifies a run, as written to ``run.json``."""
    return io.to_jsonable(
        {
            "strategy": config.actors.strategy,
            "seed": int(seed),
            "config": dataclasses.asdict(config),
            "env_step_budget": config.env_step_budget,
            "actor_learner_ratio": config.actor_learner_ratio,
        }
    )


def identity(info: dict) -> dict:
    """What must match between runs compared with each other: everything but the
    strategy and seed (same budget, actors, learner, model)."""
    cfg = dict(info["config"])
    cfg["actors"] = {k: v for k, v in cfg["actors"].items() if k != "strategy"}
    return {"config": cfg, "env_step_budget": info["env_step_budget"]}


def _nonfinite(out: dict, it: int) -> str | None:
    for name in ("loss", "grad_norm"):
        v = np.asarray(out[name])
        if not np.all(np.isfinite(v)):
            step = int(np.flatnonzero(~np.isfinite(v))[0])
            return f"non-finite learner {name} at step {step + 1} of iteration {it}"
    return None


def train(
    config: ActiveConfig,
    seed: int,
    workdir: str,
    checkpoint_every: int = 1,
    log: Callable[[str], None] = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    devices: Sequence[jax.Device] | None = None,
    corrupt: Callable[[int, object], object] | None = None,
) -> dict:
    """Runs (or resumes) the active run of ``config`` and ``seed`` to the end; returns the
    last iteration's metrics record. ``corrupt(iteration, state) -> state`` (tests) alters
    the state before an iteration, e.g. to inject a NaN."""
    if checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    os.makedirs(workdir, exist_ok=True)
    check_run_file(workdir, run_info(config, seed), upgrade_info)
    env = config.make_env()
    mesh = sharding.data_mesh(list(devices) if devices is not None else jax.local_devices())
    prog = make_program(env, config, mesh)
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    ckpt = make_checkpointer(os.path.join(workdir, "checkpoints"))
    a, n_iter = config.actors, config.num_iterations
    try:
        restored = ckpt.restore_latest(prog.template())
        if restored is None:
            log(
                f"new {a.strategy} run in {workdir}: warm-up of {a.num_actors}x"
                f"{a.episodes_per_actor} {config.warmup_strategy} episodes (compiles first)"
            )
            state = prog.init(seed)
            last_good = ckpt.save(0, state, {"iteration": 0})
        else:
            state, meta = restored
            last_good = os.path.join(ckpt.directory, str(meta["step"]))
            log(f"resuming {a.strategy} from {last_good} (iteration {meta['step']}/{n_iter})")
        it = int(np.asarray(state.iteration))
        truncate_jsonl(metrics_path, lambda r: r.get("iteration", 0) <= it)
        record: dict = {}
        state = sharding.replicate(state, mesh)
        t_run, n_run = 0.0, 0
        while it < n_iter:
            if corrupt is not None:
                state = corrupt(it, state)
            t0 = time.perf_counter()
            state, out = prog.iteration(state)
            out = jax.device_get(out)  # the iteration's one host synchronisation
            secs = time.perf_counter() - t0
            it += 1
            bad = _nonfinite(out, it)
            if bad:
                raise NonFiniteError(f"{bad}; stopped. Last good checkpoint: {last_good}")
            if it > 1 or restored is not None:  # the first call of a process compiles
                t_run, n_run = t_run + secs, n_run + 1
            sps = config.env_steps_per_iteration / secs
            record = io.to_jsonable(
                {
                    "iteration": it,
                    "env_steps": int(np.asarray(state.env_steps)),
                    "buffer_episodes": out["buffer_size"],
                    "learner_step": it * config.learner_steps,
                    "learner_nll": float(np.mean(out["loss"])),
                    "nll_per_horizon": np.mean(out["nll_per_horizon"], 0),
                    "contact": float(np.mean(out["contact"])),
                    "fingertip": float(np.mean(out["fingertip"])),
                    "planner_objective": float(np.mean(out["objective"])),
                    "unstable_episodes": int(np.sum(out["unstable"])),
                    "env_steps_per_s": sps,
                    "seconds": secs,
                }
            )
            io.append_jsonl(metrics_path, record)
            eta = (n_iter - it) * (t_run / n_run if n_run else secs)
            log(
                f"{a.strategy} seed {seed} | iteration {it}/{n_iter} | env steps "
                f"{record['env_steps']}/{config.env_step_budget} | buffer "
                f"{record['buffer_episodes']}/{config.buffer_capacity} episodes | learner nll "
                f"{record['learner_nll']:.3f} | contact {record['contact']:.2f} | {sps:.0f} "
                f"planned steps/s | ETA {budget.format_duration(eta)}"
            )
            if it % checkpoint_every == 0 or it == n_iter:
                last_good = ckpt.save(it, state, {"iteration": it})
                if it < n_iter and deadline.expired():
                    log(f"time budget reached at iteration {it}/{n_iter}; saved {last_good}")
                    raise budget.BudgetExceeded
        if not record:
            log(f"already at iteration {it}/{n_iter}; nothing to do")
            with open(metrics_path) as f:
                record = json.loads(f.read().splitlines()[-1])
        return record
    finally:
        ckpt.close()


def load_params(workdir: str) -> tuple[Params, dict, int]:
    """The newest good checkpoint's params of an active workdir, with its ``run.json`` and
    iteration. Raises FileNotFoundError / ValueError / CheckpointError naming the problem."""
    path = os.path.join(workdir, "run.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{workdir}: no run.json (not an active workdir)")
    info = upgrade_info(io.read_json(path))
    config = config_from_info(info)
    prog = make_program(config.make_env(), config, sharding.data_mesh(jax.local_devices()[:1]))
    state, meta = restore_newest(os.path.join(workdir, "checkpoints"), prog.template())
    return state.learner.params, info, int(meta["step"])


def upgrade_info(info: dict) -> dict:
    """A ``run.json`` written before the actors nested their planner settings (flat
    ``horizon``, ``iterations``, ``learning_rate``, the other planner fields at their
    defaults, the hand's 13 actions) as this version writes it."""
    actors = (info.get("config") or {}).get("actors")
    if not isinstance(actors, dict) or "horizon" not in actors:
        return info
    actors = dict(actors)
    flat = {k: actors.pop(k) for k in ("horizon", "iterations", "learning_rate") if k in actors}
    try:
        actors["planner"] = dataclasses.asdict(PlannerConfig(**flat))
    except (TypeError, ValueError):
        return info  # compared as written, so refused as another run
    return {**info, "config": {**info["config"], "actors": actors}}


def config_from_info(info: dict) -> ActiveConfig:
    """The ``ActiveConfig`` a ``run.json`` records."""
    from preco_jax.active.actors import ActorConfig
    from preco_jax.config import PreCoConfig

    try:
        c = upgrade_info(info)["config"]
        rest = {
            k: tuple(v) if isinstance(v, list) else v
            for k, v in c.items()
            if k not in ("model", "actors")
        }  # JSON lists back to the config's tuples
        actors = {**c["actors"], "planner": PlannerConfig(**c["actors"]["planner"])}
        return ActiveConfig(
            model=PreCoConfig.from_dict(c["model"]), actors=ActorConfig(**actors), **rest
        )
    except (KeyError, TypeError) as e:
        raise ValueError(f"unreadable active run description ({e})") from None


def model_of(info: dict):
    return make_preco(config_from_info(info).model)
