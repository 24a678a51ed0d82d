"""The turntable orientation experiment's stages (paper Section 7.3, Fig. 10), one function each.

  data/          collect      the rig's scripted grasps (shadow_data, data seed 0) -> train/test.npz
  (all seeds)    train_preco  PreCo, the ``shadow`` preset, overshooting loss     -> preco/
  (all seeds)    probe_<kind> (sin, cos) of the angle from PreCo states, sensors, LSTM, its
                 training length chosen on validation episodes  -> probes/<kind>/
  seed_<s>/      evaluate     per-timestep angular errors on the test set, stats -> eval/
  seed_<s>/      sensitivity  linear readers at step 40 with a planted code   -> eval/sensitivity.json
  seed_<s>/      figures      Fig. 10: median error, P(fail), polar plots at step 40 -> fig10.png

then ``report.write_outputs`` writes ``metrics.json`` and ``report.md``. Records, resuming,
``deadline`` and ``experiment.json`` work as in every experiment (``experiment/stages.py``,
``identity.py``). The data are one collection, as the paper's robot logs were; the seeds
vary the models' inits and batch orders.

What the model sees (the paper models angles, efforts and pressures and feeds the commanded
positions as inputs): the PreCo observations x_t are the 49 non-action values of a frame
(``model_view``), its actions u_t the dataset's actions, i.e. the 20 commanded positions of
the next control step in the rig's normalised units. The ``actions`` group of the frame is
the previous command, which PreCo already has as u_{t-1}, so it is left out of x_t. The
sensor baselines (mlp, lstm) read all 69 values, the commands included.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from preco_jax import budget, data, identity, io
from preco_jax.diagnostics import orientation
from preco_jax.experiment import preco_stage
from preco_jax.experiment.stages import Log, Stages
from preco_jax.shadow.sizes import POLAR_STEP, ShadowSize, resolve, upgrade_identity

ACTION_PREFIX = "actions_"


def model_view(ds: data.Dataset) -> data.Dataset:
    """``ds`` with the ``actions_*`` sensor values dropped: what PreCo models (49 values)."""
    keep = [i for i, n in enumerate(ds.sensor_names) if not n.startswith(ACTION_PREFIX)]
    return dataclasses.replace(
        ds,
        observations=ds.observations[..., keep],
        sensor_names=tuple(ds.sensor_names[i] for i in keep),
    )


def collect_data(size: ShadowSize, data_dir: str, log: Log, deadline: budget.Deadline) -> dict:
    import envs
    from preco_jax.collection import shadow_data

    train, test = shadow_data.collect_splits(
        envs.make("shadow_turntable", slip=size.slip),
        shadow_data.get_size(size.data),
        0,
        data_dir,
        log=log,
        deadline=deadline,
    )
    return {
        "num_train": train.num_episodes,
        "num_test": test.num_episodes,
        "fingerprint_train": data.fingerprint(train),
        "fingerprint_test": data.fingerprint(test),
    }


def load_splits(data_dir: str) -> tuple[data.Dataset, data.Dataset]:
    return tuple(data.load(os.path.join(data_dir, f"{n}.npz")) for n in ("train", "test"))


def train_preco(
    preco,
    train_ds,
    test_ds,
    workdir: str,
    size: ShadowSize,
    seeds,
    log: Log,
    deadline: budget.Deadline,
) -> dict:
    """Every seed's PreCo on the one collection (``experiment.preco_stage``); its record."""
    result = preco_stage.train_preco(
        preco,
        [(model_view(train_ds), model_view(test_ds))],
        workdir,
        size.preco_steps,
        size.preco_chunk,
        seeds,
        log,
        deadline,
    )
    return preco_stage.preco_record(result)


def probe_init_kwargs(kind: str, preco, preco_params, train_ds: data.Dataset) -> dict:
    """``make_orientation_probe(kind).init`` keywords: sensor statistics of the raw
    training frames (mlp, lstm), or the PreCo params and their state statistics."""
    from preco_jax.diagnostics import probes

    if kind == "diagnostic":
        mean, std = probes.state_statistics(preco, preco_params, model_view(train_ds))
        return {"preco_params": preco_params, "feat_mean": mean, "feat_std": std}
    x = np.asarray(train_ds.observations, np.float64).reshape(-1, train_ds.observations.shape[-1])
    sd = x.std(0)
    return {
        "obs_mean": x.mean(0).astype(np.float32),
        "obs_std": np.where(sd < 1e-6, 1.0, sd).astype(np.float32),
    }


def _probe_data(kind: str, ds: data.Dataset) -> data.Dataset:
    return model_view(ds) if kind == "diagnostic" else ds


def fit_val_split(train_ds: data.Dataset, size: ShadowSize, seed: int):
    """``(fit, validation)`` whole episodes of the training split for model seed ``seed``'s
    probes (the passive suite's rule: deterministic in the seed)."""
    return data.split(train_ds, size.probe_val_fraction, 7919 + seed)


def make_probes(kind: str, preco, params: dict, train_ds, size: ShadowSize, seeds):
    """Probe ``kind`` and its initial params stacked over ``seeds``, each seed's statistics
    from its fitting episodes (``fit_val_split``)."""
    from preco_jax.diagnostics import probe_training
    from preco_jax.training import seeds as seeds_lib

    probe = orientation.make_orientation_probe(kind, size.probe_config(), preco)
    k = orientation.KINDS.index(kind)
    made = [
        probe.init(
            probe_training.init_key(s, k),
            **probe_init_kwargs(kind, preco, params[s], fit_val_split(train_ds, size, s)[0]),
        )
        for s in seeds
    ]
    return probe, seeds_lib.stack(made)


def train_probes(
    kind: str,
    preco,
    params: dict,
    train_ds,
    workdir: str,
    size: ShadowSize,
    seeds,
    log: Log,
    deadline: budget.Deadline,
) -> dict:
    from preco_jax.diagnostics import probe_training

    probe, init = make_probes(kind, preco, params, train_ds, size, seeds)
    k = orientation.KINDS.index(kind)
    splits = [fit_val_split(train_ds, size, s) for s in seeds]
    sel = probe_training.train_probe_selected(
        probe,
        init,
        [_probe_data(kind, fit) for fit, _ in splits],
        probe_training.Validation(
            [_probe_data(kind, val) for _, val in splits], size.probe_eval_every, "se"
        ),
        size.probe_steps,
        [probe_training.train_seed(s, k) for s in seeds],
        checkpoint_dir=os.path.join(workdir, "probes", kind),
        chunk_steps=size.probe_chunk,
        log=log,
        deadline=deadline,
        targets=orientation.angle_targets,
    )
    j = sel.selections.index("all")
    return {
        "steps": size.probe_steps,
        "train_loss_per_chunk": sel.losses,
        "selected_step": [int(v) for v in sel.step[:, j]],
        "val_se": [float(v) for v in sel.val_ce[:, j]],
    }


def evaluate(kind_params: dict, i: int, test_ds, root: str, size: ShadowSize, seed: int) -> dict:
    """Seed index ``i``'s angular errors ``[N, T]`` per probe (``eval/<kind>.npz``), their
    statistics and the step-40 polar data (``eval/summary.json``)."""
    from preco_jax.training import seeds as seeds_lib

    eval_dir = os.path.join(root, "eval")
    os.makedirs(eval_dir, exist_ok=True)
    theta = np.asarray(test_ds.labels["angle"], np.float64)
    errors, polar = {}, {}
    for kind, (probe, stacked) in kind_params.items():
        pred = orientation.predict(probe, seeds_lib.unstack(stacked, i), _probe_data(kind, test_ds))
        if not np.all(np.isfinite(pred)):
            raise FloatingPointError(f"probe {kind}, seed {seed}: non-finite test predictions")
        errors[kind] = orientation.angular_error(orientation.predicted_angle(pred), theta[:, None])
        np.savez(os.path.join(eval_dir, f"{kind}.npz"), prediction=pred, error=errors[kind])
        polar[kind] = orientation.polar_cones(pred, theta, min(POLAR_STEP, pred.shape[1] - 1))
    summary = orientation.summarize(errors, size.num_boot, seed)
    summary["polar_step"] = min(POLAR_STEP, test_ds.episode_length - 1)
    summary["polar"] = polar
    io.write_json(os.path.join(eval_dir, "summary.json"), summary)
    return {"num_test_episodes": test_ds.num_episodes}


def load_probes(preco, params: dict, train_ds, workdir: str, size: ShadowSize, seeds) -> dict:
    """``{kind: (probe, params stacked over seeds)}`` from ``workdir/probes/``."""
    from preco_jax.diagnostics import probe_training

    out = {}
    for kind in orientation.KINDS:
        probe, template = make_probes(kind, preco, params, train_ds, size, seeds)
        sel = probe_training.load_selected(probe, os.path.join(workdir, "probes", kind), template)
        out[kind] = (probe, sel.params["all"])  # the checkpoint of best validation error
    return out


def sensitivity(preco, preco_params, train_ds, test_ds, root: str, size: ShadowSize) -> dict:
    """The linear readers' positive control at the polar step (``angle_sensitivity``), of
    the frozen PreCo corrector states and of the raw sensors (all values of the frame, as the
    sensor baselines read): ``eval/sensitivity.json``, also the record."""
    import jax.numpy as jnp

    from preco_jax.diagnostics import angle_sensitivity
    from preco_jax.diagnostics.probes import batched_filter

    step = min(POLAR_STEP, test_ds.episode_length - 1)
    filt = batched_filter(preco)

    def states(ds):
        view = model_view(ds)
        out = []
        for a in range(0, ds.num_episodes, 256):
            h_c, _ = filt(
                preco_params,
                jnp.asarray(view.observations[a : a + 256]),
                jnp.asarray(view.actions[a : a + 256]),
            )
            out.append(np.asarray(h_c[:, step], np.float64))
        return np.concatenate(out)

    def angles(ds):
        return np.asarray(ds.labels["angle"], np.float64)

    out = {"step": step}
    for name, feat in (("preco_state", states), ("sensors", lambda ds: ds.observations[:, step])):
        out[name] = angle_sensitivity.measure(
            (feat(train_ds), angles(train_ds)),
            (feat(test_ds), angles(test_ds)),
            num_boot=size.num_boot,
        )
    io.write_json(os.path.join(root, "eval", "sensitivity.json"), out)
    return out


JOINT_STAGES = ("collect", "train_preco", *(f"probe_{k}" for k in orientation.KINDS))
SEED_STAGES = ("evaluate", "sensitivity", "figures")


def run_stages(
    size_name: str,
    workdir: str,
    seeds: list[int],
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    deviations: dict | None = None,
) -> tuple[dict, dict]:
    """Runs (or resumes) every stage of the size with its ``deviations`` (``{path: value}``);
    returns ``(per-seed records, joint records)``."""
    from preco_jax.model.preco import make_preco
    from preco_jax.shadow import report
    from preco_jax.training.train import load_params

    size = resolve(size_name, deviations)
    joint = Stages(workdir, log)
    per = {s: Stages(os.path.join(workdir, f"seed_{s}"), log) for s in seeds}
    data_dir = os.path.join(workdir, "data")
    jrec = {"collect": joint.run("collect", lambda: collect_data(size, data_dir, log, deadline))}
    train_ds, test_ds = load_splits(data_dir)
    preco = make_preco(size.preco_config())
    log(f"=== PreCo (shadow preset), seeds {', '.join(map(str, seeds))} as one program ===")
    jrec["train_preco"] = joint.run(
        "train_preco",
        lambda: train_preco(preco, train_ds, test_ds, workdir, size, seeds, log, deadline),
    )
    params = {s: load_params(preco, os.path.join(workdir, "preco"), seed=s)[0] for s in seeds}
    for kind in orientation.KINDS:
        fresh = not joint.done(f"probe_{kind}")
        jrec[f"probe_{kind}"] = joint.run(
            f"probe_{kind}",
            lambda kind=kind: train_probes(
                kind, preco, params, train_ds, workdir, size, seeds, log, deadline
            ),
        )
        if fresh:
            deadline.check()
    probes, records = None, {s: {} for s in seeds}
    for i, s in enumerate(seeds):
        root = os.path.join(workdir, f"seed_{s}")
        if not per[s].done("evaluate") and probes is None:
            probes = load_probes(preco, params, train_ds, workdir, size, seeds)
        records[s]["evaluate"] = per[s].run(
            "evaluate", lambda i=i, root=root, s=s, p=probes: evaluate(p, i, test_ds, root, size, s)
        )
        records[s]["sensitivity"] = per[s].run(
            "sensitivity",
            lambda root=root, s=s: sensitivity(preco, params[s], train_ds, test_ds, root, size),
        )
        records[s]["figures"] = per[s].run(
            "figures", lambda root=root, s=s: report.draw_figure(root, size_name, s)
        )
    return records, jrec


def run(
    size_name: str,
    workdir: str,
    seeds: list[int],
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
    deviations: dict | None = None,
) -> dict:
    """The whole experiment; returns the metrics written to ``workdir/metrics.json``.
    ``deviations``: ``{path: value}`` replacing fields of the size or its PreCo model
    (``sizes.resolve``), part of the workdir's identity and named in the report."""
    from preco_jax.shadow import report

    deviations = dict(deviations or {})
    claim_workdir(size_name, workdir, seeds, deviations)
    t0 = time.time()
    records, joint = run_stages(size_name, workdir, seeds, log, deadline, deviations)
    metrics = report.write_outputs(workdir, size_name, seeds, records, joint, deviations)
    log(f"total {time.time() - t0:.1f} s; report: {os.path.join(workdir, 'report.md')}")
    return metrics


def claim_workdir(size_name: str, workdir: str, seeds: list[int], deviations: dict) -> None:
    """Writes ``workdir/experiment.json`` for a new run; a ValueError (one line) if the
    workdir holds another (``identity.claim``)."""
    size = resolve(size_name, deviations)
    os.makedirs(workdir, exist_ok=True)
    spec = {
        "experiment": "shadow",
        "size": size_name,
        "seeds": list(seeds),
        "deviations": deviations,
        **json.loads(json.dumps(dataclasses.asdict(size))),
    }
    identity.claim(
        os.path.join(workdir, "experiment.json"),
        json.loads(json.dumps(spec)),
        # Written before ``slip`` existed: collected without it (a `paper` run of then is
        # another run now that the size slips).
        defaults={"deviations": {}, "slip": False},
        upgrade=upgrade_identity,
    )
