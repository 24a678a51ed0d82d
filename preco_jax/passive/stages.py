"""The passive awareness experiment's stages (paper Section 6.2, Fig. 4), one function each.

The seeds' models train as one program (``training/train.py``, ``diagnostics/probe_training.py``):

  seed_<s>/      collect      scripted grasps on the C MuJoCo hand           -> data.npz
  (all seeds)    train_preco  the PreCo models and the same PreCo told the shape (the
                              oracle, diagnostics/oracle.py), as lanes of one program
                              (training/lanes.py), overshooting loss      -> preco/
  seed_<s>/      eval_preco   test NLL against persistence, by sensor kind   -> preco_eval/
  seed_<s>/      calibrate_preco open-loop NLL, coverage, PIT to horizon H -> preco_eval/
  seed_<s>/      oracle_check test NLL, plain vs oracle, where memory pays   -> oracle.json
  seed_<s>/      linear_probe logistic regression at rest, PreCo states vs sensors (record;
                 linear_probe_<window> the same at the release and closed steps)
  (all seeds)    probe_<kind> the diagnostic, MLP, LSTM, RandLSTM baselines  -> probes/<kind>/
  seed_<s>/      evaluate     per-timestep losses on the test split, stats   -> eval/
  seed_<s>/      sensitivity_<kind>_<window>  the diagnostic's and the MLP's positive
                              control: a planted code, retrained (record)
  seed_<s>/      figures      Fig. 4 and accuracy figures          -> fig4.png, accuracy.png

``pipeline.py`` runs them in that order for every seed, then (with ``render``,
``render_first_test_episode`` draws ``episode0.gif`` first) ``report.write_outputs``
writes ``metrics.json``, ``report.md`` and ``report.html`` across seeds.
A finished stage writes ``stages/<name>.json`` (its record and wall time; under
``seed_<s>/`` for a seed's stages, at the top for the joint ones); a rerun skips it. An
unfinished stage resumes from its own checkpoints. ``deadline`` is checked between chunks,
after their results are saved (``budget.BudgetExceeded``: rerun to go on). The workdir
belongs to one size and one seed list (``experiment.json``).
"""

from __future__ import annotations

import os
import time

import numpy as np

from preco_jax import budget, data, io
from preco_jax.diagnostics import oracle
from preco_jax.diagnostics.suite import SENSITIVITY_KINDS
from preco_jax.diagnostics.windows import WINDOWS
from preco_jax.experiment import preco_stage
from preco_jax.experiment.stages import Log, Stages
from preco_jax.passive.sizes import PassiveSize

# The per-seed linear probes' stages and their windows; the learned probes' positive controls.
LINEAR_STAGES = {
    "linear_probe": "rest",
    "linear_probe_release": "release",
    "linear_probe_closed": "closed",
}
SENSITIVITY_STAGES = {f"sensitivity_{k}_{w}": (k, w) for k in SENSITIVITY_KINDS for w in WINDOWS}


# ---------------------------------------------------------------------------- collect


def collect_data(
    size: PassiveSize,
    seed: int,
    path: str,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """Collects the seed's grasp dataset into ``path``; returns its record (fingerprints and
    sensor statistics, to recognise the same data if it is ever re-collected)."""
    import envs
    from preco_jax.collection import collect

    ds = collect.collect(
        envs.make("mpl_hand"),
        "grasp",
        size.num_episodes,
        size.episode_length,
        "mujoco",
        seed,
        path,
        chunk_size=size.collect_chunk,
        log=log,
        deadline=deadline,
        num_cycles=size.grasp_cycles,
    )
    return {
        "num_episodes": ds.num_episodes,
        "contact_fraction": float(ds.contact.mean()),
        "fingerprint": data.fingerprint(ds),
        "targets_fingerprint": data.targets_fingerprint(ds),
        "sensor_stats": data.sensor_statistics(ds),
    }


# How far re-collected per-sensor means and stds may move, in units of the original std,
# before they count as other data. MuJoCo trajectories are not bitwise across CPUs and
# builds (contacts amplify rounding); a changed policy or env moves them far more.
STATS_TOL = 0.05


def recollection_mismatch(original: dict, again: dict) -> str:
    """Why re-collected data (``again``) are not the original's, or '' when they have the
    same targets and the same sensor distribution (their bits may differ across hosts)."""
    if "targets_fingerprint" not in original or "sensor_stats" not in original:
        return "the original record has no targets fingerprint or sensor statistics"
    if again["targets_fingerprint"] != original["targets_fingerprint"]:
        return "other targets"
    a, b = original["sensor_stats"], again["sensor_stats"]
    if len(a["mean"]) != len(b["mean"]):
        return "another number of sensors"
    std = np.maximum(np.asarray(a["std"]), 1e-6)
    dev = max(
        np.max(np.abs(np.subtract(b["mean"], a["mean"])) / std),
        np.max(np.abs(np.subtract(b["std"], a["std"])) / std),
    )
    if not dev <= STATS_TOL:
        return f"sensor statistics moved by {dev:.3g} std (> {STATS_TOL})"
    return ""


def recollect_missing(
    size: PassiveSize, seed: int, root: str, record: dict, log: Log
) -> dict | None:
    """Re-collects a deleted ``data.npz`` from the seed and checks it is the original data.

    Returns None when the data are bitwise the original, else a note of the accepted
    difference (same targets, statistics within ``STATS_TOL``), which is also appended to
    ``stages/recollections.json``; other data are moved to ``data.npz.mismatch`` and refused.
    """
    path = os.path.join(root, "data.npz")
    log(f"[collect] {path} is missing: re-collecting it from the seed")
    again = collect_data(size, seed, path, log)
    if again["fingerprint"] == record.get("fingerprint"):
        return None
    why = recollection_mismatch(record, again)
    if why:
        os.replace(path, path + ".mismatch")
        raise ValueError(
            f"{path}: re-collected data differ from the original (fingerprint "
            f"{again['fingerprint']} vs {record.get('fingerprint')}: {why}); moved to "
            "data.npz.mismatch, the workdir's models were trained on other data"
        )
    log(
        f"[collect] re-collected data differ from the original in the last bits (same "
        f"targets, sensor statistics within {STATS_TOL} std): continuing on them"
    )
    note = {
        "time": time.time(),
        "fingerprint": again["fingerprint"],
        "original": record["fingerprint"],
    }
    notes_path = os.path.join(root, "stages", "recollections.json")
    notes = io.read_json(notes_path) if os.path.exists(notes_path) else []
    io.write_json(notes_path, [*notes, note])
    return note


def collect_eval(
    size: PassiveSize,
    seed: int,
    path: str,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """Collects the seed's ``size.eval_episodes`` evaluation episodes into ``path``: episode
    indices after the training episodes' (same seed, same policy), so none is one the
    PreCo saw."""
    import envs
    from preco_jax.collection import collect

    n, m = size.num_episodes, size.eval_episodes
    ds = collect.collect(
        envs.make("mpl_hand"),
        "grasp",
        n + m,
        size.episode_length,
        "mujoco",
        seed,
        path,
        chunk_size=size.collect_chunk,
        log=log,
        episodes=slice(n, n + m),
        deadline=deadline,
        num_cycles=size.grasp_cycles,
    )
    return {"num_episodes": ds.num_episodes, "targets_fingerprint": data.targets_fingerprint(ds)}


def probe_test_set(
    size: PassiveSize,
    seed: int,
    root: str,
    test_ds: data.Dataset,
    stages: Stages,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
):
    """The episodes the probes are evaluated on: the test split, or with
    ``size.eval_episodes`` the separate evaluation set ``root/eval_data.npz`` (stage
    ``collect_eval``; re-collected, and checked to be the same targets, if deleted)."""
    if size.eval_episodes == 0:
        return test_ds
    path = os.path.join(root, "eval_data.npz")
    rec = stages.run("collect_eval", lambda: collect_eval(size, seed, path, log, deadline))
    if not os.path.exists(path):
        log(f"[collect_eval] {path} is missing: re-collecting it from the seed")
        again = collect_eval(size, seed, path, log, deadline)
        if again["targets_fingerprint"] != rec["targets_fingerprint"]:
            raise ValueError(f"{path}: re-collected evaluation episodes have other targets")
    return data.load(path)


def split(size: PassiveSize, seed: int, root: str) -> tuple[data.Dataset, data.Dataset]:
    """The seed's (train, test) episodes of ``root/data.npz``."""
    return data.split(data.load(os.path.join(root, "data.npz")), size.test_fraction, seed)


# ---------------------------------------------------------------------------- PreCo


def train_preco(
    preco,
    splits,
    workdir: str,
    size: PassiveSize,
    seeds,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    seed_batching: str = "vmap",
):
    """Trains (or resumes, or just loads when finished) every seed's plain and oracle PreCo
    in ``workdir/preco`` as lanes of one program (``experiment.preco_stage``); ``splits``:
    per seed ``(train, test)`` of the plain data."""
    return preco_stage.train_preco(
        preco,
        splits,
        workdir,
        size.preco_steps,
        size.preco_chunk,
        seeds,
        log,
        deadline,
        oracle=True,
        eval_every=size.preco_eval_every or size.preco_chunk,
        seed_batching=seed_batching,
    )


def check_preco_layout(workdir: str) -> None:
    """ValueError (one line) for a workdir whose plain and oracle PreCo were trained as two
    programs (``preco/`` and ``oracle/``): its runs are not the lanes this pipeline resumes."""
    old = os.path.exists(os.path.join(workdir, "oracle", "run.json"))
    run = os.path.join(workdir, "preco", "run.json")
    if old or (os.path.exists(run) and "lanes" not in io.read_json(run)):
        raise ValueError(
            f"{workdir} holds a plain and an oracle PreCo trained as two programs "
            "(an older layout, now one program of lanes); use a new --workdir"
        )


def repoint_preco_run(workdir: str, seeds, i: int, train_ds, test_ds, note: dict) -> None:
    """Names re-collected data of ``seeds[i]`` (checked to be the same targets and
    distribution) as that seed's data in the lanes run ``workdir/preco`` (its plain and its
    oracle lane), which ``train`` would otherwise refuse to resume on."""
    from preco_jax.training import lanes
    from preco_jax.training.workdir import data_ids

    run_path = os.path.join(workdir, "preco", "run.json")
    if os.path.exists(run_path):
        info = io.read_json(run_path)
        plain, told = lanes.lane_data([(train_ds, test_ds)])
        for key, lane, pair in (
            ("run_data_before", i, plain),
            ("oracle_run_data_before", len(seeds) + i, told),
        ):
            note[key] = {k: info[k][lane] for k in ("train_data", "test_data")}
            for k, v in data_ids(*pair).items():
                info[k][lane] = v
        io.write_json(run_path, info)
        notes_path = os.path.join(workdir, f"seed_{seeds[i]}", "stages", "recollections.json")
        io.write_json(notes_path, [*io.read_json(notes_path)[:-1], note])


def evaluate_preco(preco, params, train_ds, test_ds, root: str) -> dict:
    """Test NLL per horizon against persistence; one-step NLL by sensor kind."""
    from preco_jax.training import model_eval

    r = model_eval.report(preco, params, train_ds, test_ds, os.path.join(root, "preco_eval"))
    return {
        "nll_h1": r["model_nll_per_horizon"][0],
        "persistence_h1": r["persistence_nll_per_horizon"][0],
        "one_step_by_group": r["one_step_by_group"],
    }


def oracle_check(plain, oracle_model, test_ds, root: str, size: PassiveSize, seed: int) -> dict:
    """``oracle.compare`` on the test split (``(model, params)`` pairs), saved to
    ``oracle.json``: does knowing the shape help the predictions that memory would?"""
    result = oracle.compare(plain, oracle_model, test_ds, size.num_boot, seed)
    io.write_json(os.path.join(root, "oracle.json"), result)
    return result


def calibrate_preco(preco, params, train_ds, test_ds, root: str, size: PassiveSize) -> dict:
    """Open-loop calibration up to ``size.calibration_horizon`` steps: ``calibration.json``,
    ``calibration.npz`` and four figures in ``preco_eval/``; the record is its summary."""
    from preco_jax.training import calibration

    return calibration.report(
        preco,
        params,
        train_ds,
        test_ds,
        os.path.join(root, "preco_eval"),
        size.calibration_horizon,
        size.calibration_stride,
    )


def learned_sensitivity(
    kind: str,
    inputs,
    fit_val,
    test_ds,
    window: str,
    size: PassiveSize,
    seed: int,
    root: str,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """``suite.learned_sensitivity`` of one seed (``inputs``: its ``ProbeInputs``),
    checkpointed in ``root/sensitivity/<kind>_<window>``."""
    from preco_jax.diagnostics import suite

    settings = size.probe_settings()
    fit_ds, val_ds = fit_val
    inputs = suite.window_inputs(inputs, inputs.preco, inputs.preco_params, fit_ds, settings)
    return suite.learned_sensitivity(
        kind,
        inputs,
        fit_ds,
        val_ds,
        test_ds,
        window,
        settings,
        seed,
        log,
        os.path.join(root, "sensitivity", f"{kind}_{window}"),
        deadline,
    )


# ---------------------------------------------------------------------------- probes
# The probes' library is ``diagnostics/suite.py``; these bind it to the passive layout.


def probe_inputs(preco, preco_params, fit_ds: data.Dataset, size: PassiveSize):
    """``suite.probe_inputs`` of a seed's fitting episodes under the size's settings."""
    from preco_jax.diagnostics import suite

    return suite.probe_inputs(preco, preco_params, fit_ds, size.probe_settings())


def train_probes(
    kind: str,
    inputs: dict,
    fit_val,
    workdir: str,
    size: PassiveSize,
    seeds,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    scan_unroll: int = 1,
) -> dict:
    """Probe ``kind`` of every seed as one program in ``workdir/probes/<kind>``
    (``suite.train_probes``); ``fit_val[i]``: seed ``seeds[i]``'s (fit, validation) split."""
    from preco_jax.diagnostics import suite

    return suite.train_probes(
        kind,
        inputs,
        fit_val,
        os.path.join(workdir, "probes", kind),
        size.probe_settings(scan_unroll),
        seeds,
        log,
        deadline,
    )


def load_probes(inputs: dict, workdir: str, size: PassiveSize, seeds, scan_unroll: int = 1):
    """``{kind: (probe, Selected)}`` from ``workdir/probes/``."""
    from preco_jax.diagnostics import suite

    return suite.load_probes(
        inputs, os.path.join(workdir, "probes"), size.probe_settings(scan_unroll), seeds
    )


def evaluate_probes(probes: dict, i: int, test_ds, root: str, size: PassiveSize, seed: int) -> dict:
    """``suite.evaluate_probes`` of seed ``seed`` (index ``i``) into ``root/eval``."""
    from preco_jax.diagnostics import suite

    return suite.evaluate_probes(
        probes, i, test_ds, os.path.join(root, "eval"), size.probe_settings(), seed
    )


def draw_figures(root: str, label: str, seed: int) -> dict:
    """``fig4.png`` and ``accuracy.png`` (and their numbers as JSON) from ``eval/summary.json``."""
    from preco_jax.diagnostics import fig4

    summary = io.read_json(os.path.join(root, "eval", "summary.json"))
    title = f"passive, size {label}, seed {seed} (n={summary['num_episodes']} test episodes)"
    fig4.plot_fig4(summary, os.path.join(root, "fig4.png"), title)
    fig4.plot_accuracy(summary, os.path.join(root, "accuracy.png"), title)
    return {}
