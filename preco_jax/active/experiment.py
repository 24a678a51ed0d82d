"""The active experiment: every (strategy, seed) run of a size, then their comparison.

Layout of a workdir:

  <strategy>/seed_<s>/    one run (``run.py``): run.json, checkpoints/, metrics.jsonl,
                          done.json once finished
  comparison/             the evaluation of every finished run (``compare``): Fig. 5,
                          the behaviours (Figs. 7-9), Fig. 6 when AxEnt and Grasp ran
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence

import numpy as np

from preco_jax import budget, io
from preco_jax.active import run as run_lib
from preco_jax.active import sizes
from preco_jax.active.names import DISPLAY, STRATEGIES

Log = Callable[[str], None]


def run_dir(workdir: str, strategy: str, seed: int) -> str:
    return os.path.join(workdir, strategy, f"seed_{seed}")


def run_all(
    size_name: str,
    workdir: str,
    strategies: Sequence[str],
    seeds: Sequence[int],
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    devices=None,
    deviations: dict | None = None,
) -> dict:
    """Trains every (strategy, seed) of ``size_name`` (with its ``deviations``, ``{path:
    value}``: ``sizes.resolve``) not yet finished; returns ``{(strategy, seed): last
    metrics record}``."""
    size = sizes.resolve(size_name, deviations)
    out = {}
    for strategy in strategies:
        config = size.active_config(strategy)
        for seed in seeds:
            wd = run_dir(workdir, strategy, seed)
            done = os.path.join(wd, "done.json")
            if os.path.exists(done):
                run_lib.check_run_file(wd, run_lib.run_info(config, seed), run_lib.upgrade_info)
                out[strategy, seed] = io.read_json(done)
                log(f"{strategy} seed {seed}: finished earlier ({wd})")
                continue
            log(
                f"{strategy} seed {seed}: {config.num_iterations} iterations of "
                f"{config.actors.num_actors}x{config.actors.episodes_per_actor} episodes of "
                f"{config.actors.episode_length} steps, {config.learner_steps} learner steps each "
                f"({config.actor_learner_ratio:.1f} env steps per learner step); budget "
                f"{config.env_step_budget} env steps"
            )
            rec = run_lib.train(
                config,
                seed,
                wd,
                checkpoint_every=size.checkpoint_every,
                log=log,
                deadline=deadline,
                devices=devices,
            )
            io.write_json(done, rec)
            out[strategy, seed] = rec
            deadline.check()
    return out


def finished_runs(workdir: str) -> list[tuple[str, int, str]]:
    """``(strategy, seed, run dir)`` of every finished run in ``workdir``, in strategy order."""
    found = []
    for strategy in STRATEGIES:
        root = os.path.join(workdir, strategy)
        if not os.path.isdir(root):
            continue
        for name in sorted(os.listdir(root)):
            wd = os.path.join(root, name)
            if (
                name.startswith("seed_")
                and name[5:].isdigit()
                and os.path.exists(os.path.join(wd, "done.json"))
            ):
                found.append((strategy, int(name[5:]), wd))
    return found


def compare(size_name: str, workdir: str, log: Log = print, deviations: dict | None = None) -> dict:
    """Evaluates every finished run in ``workdir`` by MPC on fingertip pressure on the same
    held-out targets (Fig. 5), plans the three objectives with the first AxEnt model (Section
    6.4), compares the shape diagnostic on every AxEnt model and its passive counterpart
    (``counterpart.py``, trained in ``workdir/passive_counterpart/seed_<s>`` on the first
    call; Fig. 6: each pair in ``comparison/awareness_seed_<s>/``, the first pair's curves
    and the verdict over pairs in the report), and writes them to ``workdir/comparison/``
    (report.md, report.html, JSON, figures).
    Runs of another size (with ``deviations``), budget or learner are refused
    (``evaluate.check_identity``)."""
    import envs
    from preco_jax.active import awareness, behaviours, counterpart, evaluate

    size = sizes.resolve(size_name, deviations)
    runs = finished_runs(workdir)
    if not runs:
        raise ValueError(f"{workdir}: no finished active run to compare")
    entries = []
    for strategy, seed, wd in runs:
        params, info, _ = run_lib.load_params(wd)
        expected = run_lib.identity(run_lib.run_info(size.active_config(strategy), seed))
        if run_lib.identity(info) != expected:
            raise ValueError(
                f"{wd} was not run at size {size_name!r} (its run.json differs); "
                "pass the size it was made at"
            )
        entries.append(
            evaluate.ModelEntry(
                DISPLAY[strategy], seed, run_lib.model_of(info), params, run_lib.identity(info)
            )
        )
    env = size.active_config(runs[0][0]).make_env()
    config = evaluate.EvalConfig(
        num_episodes=size.eval_episodes,
        num_steps=size.eval_steps,
        planner=size.eval_planner,
        num_boot=size.num_boot,
    )
    out = os.path.join(workdir, "comparison")
    os.makedirs(out, exist_ok=True)
    log(
        f"comparing {len(entries)} runs by MPC on max fingertip pressure: {config.num_episodes} "
        f"held-out targets x {config.num_steps} steps, horizon {config.planner.horizon}, "
        f"{config.planner.iterations} iterations (compiles once per target shape first)"
    )
    result = evaluate.evaluate(entries, config, env, log)
    sections = (runs_section(size_name, runs),)
    axent = [e for e in entries if e.strategy == "AxEnt"]
    if axent:
        log(f"behaviours of AxEnt seed {axent[0].seed}: max entropy, min entropy, max fingertip")
        b = behaviours.behaviours(axent[0].preco, axent[0].params, env, config, out, log)
        result["behaviours"] = b
        sections = (*sections, behaviours.behaviours_section(b))
        aw_config = awareness.AWARENESS_SIZES[size_name]
        c = counterpart.counterpart(size, aw_config.episode_length)
        # Every class: the diagnostic reads the shape, so its test targets must vary in it.
        aw_env = envs.make("mpl_hand")
        episodes = awareness.collect_episodes(aw_env, aw_config, log)  # shared by the pairs
        pairs = {}
        for e in axent:
            log(
                f"awareness (Fig. 6): the passive counterpart of seed {e.seed} ({c.num_episodes} "
                f"scripted {c.num_cycles}-cycle grasps of {c.episode_length} steps, "
                f"{c.num_steps} learner steps)"
            )
            passive = counterpart.train(
                c, e.seed, os.path.join(workdir, "passive_counterpart", f"seed_{e.seed}"), log
            )
            log(
                f"awareness (Fig. 6): the shape diagnostic on AxEnt seed {e.seed} and its "
                "passive counterpart, on the same scripted-grasp episodes"
            )
            sub = f"awareness_seed_{e.seed}"
            aw = awareness.compare_awareness(
                (e.preco, e.params),
                passive[:2],
                aw_config,
                aw_env,
                os.path.join(out, sub),
                log,
                episodes,
            )
            pairs[e.seed] = {**aw, "counterpart": passive[2], "figure": f"{sub}/{aw['figure']}"}
        over = awareness.verdict_over_models(pairs)
        log(over["sentence"])
        result["awareness"] = {**pairs[axent[0].seed], "over_models": over}
        sections = (*sections, awareness.awareness_section(result["awareness"]))
    _, html = evaluate.write_report(out, result, sections)
    log(f"report: {html}")
    return result


SIZE_NOTES = {
    "smoke": "Size `smoke`: the tests' pipeline check; its numbers mean nothing.",
    "small": "Size `small`: a pipeline check on a 2-core CPU (a 32-unit PreCo, horizon 8, "
    "3,900 env steps per run); its numbers say nothing about the paper's finding.",
    "paper": "Size `paper`: the paper's planner (horizon 100, 20 iterations) and `active` "
    "preset; actor count, buffer and run length are this project's choices.",
}


def runs_section(size_name: str, runs: list[tuple[str, int, str]]):
    """The collection runs behind the comparison: budget and the learner's last state."""
    from preco_jax import report_doc as doc

    rows = []
    for strategy, seed, wd in runs:
        with open(os.path.join(wd, "metrics.jsonl")) as f:
            recs = [json.loads(line) for line in f if line.strip()]
        last = recs[-1]
        rows.append(
            [
                DISPLAY[strategy],
                seed,
                last["env_steps"],
                last["learner_step"],
                f"{last['learner_nll']:.3f}",
                f"{np.mean([r['contact'] for r in recs]):.1%}",
                sum(r.get("unstable_episodes", 0) for r in recs),
            ]
        )
    header = [
        "strategy",
        "seed",
        "env steps",
        "learner steps",
        "last learner NLL (nats/sensor)",
        "collection steps in contact",
        "unstable episodes",
    ]
    return doc.section(
        "Collection runs", doc.Paragraph(SIZE_NOTES[size_name]), doc.table(header, rows)
    )
