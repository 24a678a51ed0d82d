"""The passive awareness experiment end to end: every stage (``stages.py``) for every seed,
in order, resumable, then the report.

``run`` checks that the workdir belongs to this size, its deviations and seed list
(``experiment.json``), ``run_stages`` runs or skips each stage (the joint ones once for all
seeds), and the report is written across seeds. A deviation (an override,
``sizes.resolve``) changes one field of the size or of its PreCo model, for the controlled
ablations; the report names each one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

from preco_jax import budget, identity, io
from preco_jax.config import expand_preset_changes
from preco_jax.diagnostics import linear, oracle, suite
from preco_jax.diagnostics import probes as probes_lib
from preco_jax.experiment.preco_stage import preco_record
from preco_jax.experiment.stages import Log, Stages
from preco_jax.passive import sizes as sizes_lib
from preco_jax.passive.sizes import PassiveSize
from preco_jax.passive.stages import (
    LINEAR_STAGES,
    SENSITIVITY_STAGES,
    calibrate_preco,
    check_preco_layout,
    collect_data,
    draw_figures,
    evaluate_preco,
    evaluate_probes,
    learned_sensitivity,
    load_probes,
    oracle_check,
    probe_inputs,
    probe_test_set,
    recollect_missing,
    repoint_preco_run,
    split,
    train_preco,
    train_probes,
)

JOINT_STAGES = ("train_preco", *(f"probe_{k}" for k in probes_lib.KINDS))
# after collect
SEED_STAGES = (
    "eval_preco",
    "calibrate_preco",
    "oracle_check",
    *LINEAR_STAGES,
    "evaluate",
    *SENSITIVITY_STAGES,
    "figures",
)
# Size fields added after workdirs were first written: an experiment.json without one takes
# the size's value (they only shape stages that such a workdir has not run).
LATER_FIELDS = (
    "calibration_horizon",
    "calibration_stride",
    "probe_state",
    "grasp_cycles",
    "probe_eval_every",
    "probe_val_fraction",
    "probe_standardise",
    "linear_steps",
    "eval_episodes",
    "preco_eval_every",
)


def _seed_root(workdir: str, seed: int) -> str:
    return os.path.join(workdir, f"seed_{seed}")


def run_stages(
    size: PassiveSize,
    label: str,
    workdir: str,
    seeds: list[int],
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    scan_unroll: int = 1,
    seed_batching: str = "vmap",
) -> tuple[dict, dict]:
    """Runs (or resumes) every stage of ``size`` (``label`` names it in the figures);
    returns ``(per-seed records, joint records)``."""
    from preco_jax.model.preco import make_preco
    from preco_jax.training.lanes import export_final, load_lane

    check_preco_layout(workdir)
    joint = Stages(workdir, log)
    # Each seed stage ends at a budget check: after PreCo a window stops between them.
    per = {s: Stages(_seed_root(workdir, s), log, deadline=deadline) for s in seeds}
    records: dict[int, dict] = {s: {} for s in seeds}
    for s in seeds:
        path = os.path.join(_seed_root(workdir, s), "data.npz")
        log(f"=== seed {s}: data ===")
        records[s]["collect"] = per[s].run(
            "collect", lambda s=s, path=path: collect_data(size, s, path, log, deadline)
        )
    if all(joint.done(n) for n in JOINT_STAGES) and all(
        per[s].done(n) for s in seeds for n in SEED_STAGES
    ):  # nothing left that needs the data
        for s in seeds:
            records[s].update({n: per[s].run(n, dict) for n in SEED_STAGES})
        return records, {n: joint.run(n, dict) for n in JOINT_STAGES}
    splits = []
    for i, s in enumerate(seeds):
        root = _seed_root(workdir, s)
        missing = not os.path.exists(os.path.join(root, "data.npz"))
        note = recollect_missing(size, s, root, records[s]["collect"], log) if missing else None
        splits.append(split(size, s, root))
        if note is not None:
            repoint_preco_run(workdir, seeds, i, *splits[-1], note)
    preco = make_preco(size.preco_config(scan_unroll))
    oracle_preco = make_preco(oracle.oracle_config(preco.config))

    names = ", ".join(map(str, seeds))
    log(
        f"=== PreCo and the oracle PreCo (told the shape), seeds {names}: "
        f"{2 * len(seeds)} lanes of one program ==="
    )
    jrec = {
        "train_preco": joint.run(
            "train_preco",
            lambda: preco_record(
                train_preco(preco, splits, workdir, size, seeds, log, deadline, seed_batching)
            ),
        )
    }
    lanes_dir = os.path.join(workdir, "preco")
    export_final(preco, lanes_dir)  # for a run finished before final/ was written
    params = {s: load_lane(preco, lanes_dir, "plain", s)[0] for s in seeds}
    oracle_params = {s: load_lane(preco, lanes_dir, "oracle", s)[0] for s in seeds}
    inputs, fit_val, probe_tests = {}, [], []
    for s, (train_ds, test_ds) in zip(seeds, splits, strict=True):
        root = _seed_root(workdir, s)
        probe_tests.append(probe_test_set(size, s, root, test_ds, per[s], log, deadline))
        records[s]["eval_preco"] = per[s].run(
            "eval_preco",
            functools.partial(evaluate_preco, preco, params[s], train_ds, test_ds, root),
        )
        records[s]["calibrate_preco"] = per[s].run(
            "calibrate_preco",
            functools.partial(calibrate_preco, preco, params[s], train_ds, test_ds, root, size),
        )
        records[s]["oracle_check"] = per[s].run(
            "oracle_check",
            functools.partial(
                oracle_check,
                (preco, params[s]),
                (oracle_preco, oracle_params[s]),
                test_ds,
                root,
                size,
                s,
            ),
        )
        for name, w in LINEAR_STAGES.items():
            records[s][name] = per[s].run(
                name,
                functools.partial(
                    linear.passive_linear_probe,
                    preco,
                    params[s],
                    train_ds,
                    probe_tests[-1],
                    w,
                    size.linear_steps,
                    state=size.probe_state,
                ),
            )
        fit_val.append(suite.fit_val_split(train_ds, size.probe_settings(), s))
        inputs[s] = probe_inputs(preco, params[s], fit_val[-1][0], size)
    for kind in probes_lib.KINDS:
        fresh = not joint.done(f"probe_{kind}")
        jrec[f"probe_{kind}"] = joint.run(
            f"probe_{kind}",
            lambda kind=kind: train_probes(
                kind, inputs, fit_val, workdir, size, seeds, log, deadline, scan_unroll
            ),
        )
        if fresh:  # a skipped stage spent nothing: checking there would stop every rerun
            deadline.check()
    probes = None
    for i, (s, test_ds) in enumerate(zip(seeds, probe_tests, strict=True)):
        root = _seed_root(workdir, s)
        if not per[s].done("evaluate") and probes is None:
            probes = load_probes(inputs, workdir, size, seeds, scan_unroll)
        records[s]["evaluate"] = per[s].run(
            "evaluate", functools.partial(evaluate_probes, probes, i, test_ds, root, size, s)
        )
        for name, (kind, w) in SENSITIVITY_STAGES.items():
            fresh = not per[s].done(name)
            records[s][name] = per[s].run(
                name,
                functools.partial(
                    learned_sensitivity,
                    kind,
                    inputs[s],
                    fit_val[i],
                    test_ds,
                    w,
                    size,
                    s,
                    root,
                    log,
                    deadline,
                ),
            )
            if fresh:
                deadline.check()
        records[s]["figures"] = per[s].run(
            "figures", functools.partial(draw_figures, root, label, s)
        )
    return records, jrec


def run(
    size_name: str,
    workdir: str,
    seeds: list[int],
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    scan_unroll: int = 1,
    seed_batching: str = "vmap",
    render: bool = False,
    deviations: dict | None = None,
) -> dict:
    """The whole experiment; returns the metrics written to ``workdir/metrics.json``.

    ``deviations``: ``{path: value}`` (``sizes.resolve``: ``{"preco.num_overshoot_steps":
    45}``) replacing fields of the size or its PreCo model; they are part of the workdir's
    identity.

    ``scan_unroll`` and ``seed_batching`` change the speed, not the results (beyond the
    last bits), so a run may resume under other values. ``render``: the first test episode
    of the first seed is rendered before the report, which then shows it; without OpenGL
    the report is written without it and the ValueError is raised after.
    """
    from preco_jax.passive import report

    deviations = dict(deviations or {})
    size = sizes_lib.resolve(size_name, deviations)
    label = size_name + "".join(f", {k}={v}" for k, v in sorted(deviations.items()))
    os.makedirs(workdir, exist_ok=True)
    spec = json.loads(
        json.dumps(
            {
                "size": size_name,
                "seeds": list(seeds),
                "deviations": deviations,
                **dataclasses.asdict(size),
            }
        )
    )
    # a workdir written before deviations existed has none
    identity.claim(
        os.path.join(workdir, "experiment.json"),
        spec,
        defaults={**{k: spec[k] for k in LATER_FIELDS}, "deviations": {}},
        upgrade=_upgrade_identity,
    )
    t0 = time.time()
    records, joint = run_stages(
        size, label, workdir, seeds, log, deadline, scan_unroll, seed_batching
    )
    render_error = None
    if render:
        try:
            render_first_test_episode(size, workdir, seeds[0], log)
        except ValueError as e:
            render_error = e
    metrics = report.write_outputs(workdir, size_name, size, seeds, records, joint, deviations)
    log(
        f"total {time.time() - t0:.1f} s; report: {os.path.join(workdir, 'report.html')} "
        "(and report.md)"
    )
    if render_error is not None:
        raise render_error
    return metrics


def _upgrade_identity(old: dict) -> dict:
    """An ``experiment.json`` written before sizes nested their model: its ``preco`` held
    only the size's changes to the ``passive`` preset (deviations merged in), and its
    deviations named PreCo fields without the ``preco.`` prefix."""
    if "preco" in old:
        old = {**old, "preco": expand_preset_changes("passive", old["preco"])}
    if isinstance(old.get("deviations"), dict):
        old["deviations"] = sizes_lib.upgrade_deviations(old["deviations"])
    return old


def render_first_test_episode(size: PassiveSize, workdir: str, seed: int, log: Log = print) -> str:
    """Re-simulates seed ``seed``'s first test episode and renders it to
    ``workdir/episode0.gif`` (+ ``episode0_sheet.png``, and ``episode0.json``: seed,
    episode, shape, wall time); returns the GIF's path. Needs OpenGL (``MUJOCO_GL=egl``
    headless): raises ValueError naming what is missing."""
    import envs
    from envs.mpl_hand_model import SHAPE_NAMES
    from preco_jax.collection.render import render_episode

    _, test_ds = split(size, seed, os.path.join(workdir, f"seed_{seed}"))
    i = int(test_ds.labels["episode_index"][0])
    path, info = os.path.join(workdir, "episode0.gif"), os.path.join(workdir, "episode0.json")
    if os.path.exists(path) and os.path.exists(info):
        done = io.read_json(info)
        if (done.get("seed"), done.get("episode_index")) == (seed, i):
            log(f"[render] {path} shows seed {seed}'s test episode {i} already, skipping")
            return path
    t0 = time.time()
    try:
        sheet = render_episode(
            envs.make("mpl_hand"), "grasp", seed, i, size.episode_length, path, size.grasp_cycles
        )
    except RuntimeError as e:  # no OpenGL: the results are complete without the animation
        raise ValueError(f"rendering needs OpenGL: {e}") from None
    shape = SHAPE_NAMES[int(test_ds.labels["shape_class"][0])]
    io.write_json(
        info, {"seed": seed, "episode_index": i, "shape": shape, "wall_s": time.time() - t0}
    )
    log(f"rendered test episode {i} (a {shape}) to {path} and {sheet}")
    return path
