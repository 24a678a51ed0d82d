"""The whole diagnostic suite on any dataset in the project's format and any trained PreCo:
``experiments.diagnose``'s library.

Stages, each resumable and recorded in ``WORKDIR/stages/<name>.json`` (``experiment.stages.
Stages``):

  linear_<window>     logistic readers of the PreCo state and of the sensors at the
                      window's steps, with their positive controls (``linear.py``)
  probe_<kind>        the diagnostic, MLP, LSTM, RandLSTM under the suite's budget rule
                      (``suite.py``)                                   -> probes/<kind>/
  evaluate            their test losses and statistics                  -> eval/
  sensitivity_<kind>_<window>  the positive control of the diagnostic and of the MLP:
                      a code planted where the probe reads, retrained (``sensitivity.py``)

then ``metrics.json``, ``report.md`` and ``report.html`` (``diagnose_report.py``). The data
are split by whole episodes, stratified by shape (``data.split``, deterministic in the
seed); ``WORKDIR/diagnose.json`` names what the workdir diagnoses, and a rerun on other
data, another PreCo or other settings is refused.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any, NamedTuple

from preco_jax import budget, data, identity, io
from preco_jax.diagnostics import diagnose_report, linear, suite
from preco_jax.diagnostics import probes as probes_lib
from preco_jax.diagnostics.diagnose_report import PROBES, REPORT_WINDOWS  # noqa: F401 (the binary's)
from preco_jax.diagnostics.windows import WINDOWS

Log = Callable[[str], None]


class InputError(ValueError):
    """The dataset or the PreCo cannot be diagnosed together; the message says why."""


def load_dataset(path: str) -> data.Dataset:
    """The dataset at ``path``, with the labels the suite reads (``shape_class``, ``phase``)."""
    ds = data.load(path)
    missing = [k for k in ("shape_class", "phase") if k not in ds.labels]
    if missing:
        raise InputError(
            f"{path}: the dataset has no {' or '.join(repr(k) for k in missing)} "
            "label (the suite reads the shape class and the grasp phases)"
        )
    return ds


def load_preco(preco_dir: str, seed: int, ds: data.Dataset):
    """``(preco, params, step, what)`` of a ``train_preco`` workdir (its only seed, or
    ``seed``) or of a passive run's ``preco/`` lanes (the plain lane of ``seed``); checked
    to read ``ds``'s sensors and actions."""
    from preco_jax.model.preco import make_preco
    from preco_jax.training import lanes
    from preco_jax.training import train as train_lib
    from preco_jax.training.workdir import read_run_config

    config = read_run_config(preco_dir)
    named = train_lib.read_run_lanes(preco_dir)
    if (
        named is not None
    ):  # the lanes are oracle-shaped: the plain model has the label slots removed
        config = dataclasses.replace(
            config, action_size=config.action_size - data.NUM_SHAPE_CLASSES
        )
    preco = make_preco(config)
    if named is not None:
        if f"plain/{seed}" not in named:
            raise InputError(f"{preco_dir} trains lanes {named}; no plain lane of seed {seed}")
        params, step = lanes.load_lane(preco, preco_dir, "plain", seed)
        what = f"lane plain/{seed}"
    else:
        run_seeds = train_lib.read_run_seeds(preco_dir)
        params, step = train_lib.load_params(
            preco, preco_dir, None if len(run_seeds) == 1 else seed
        )
        what = f"seed {run_seeds[0] if len(run_seeds) == 1 else seed}"
    d, a = ds.observations.shape[-1], ds.actions.shape[-1]
    if (config.observation_size, config.action_size) != (d, a):
        raise InputError(
            f"{preco_dir}: the PreCo reads {config.observation_size} sensors and "
            f"{config.action_size} actions, the dataset has {d} and {a}"
        )
    return preco, params, step, what


class Diagnostic(NamedTuple):
    """A trained diagnostic and the PreCo whose states it reads (``load_diagnostic``)."""

    preco: Any
    preco_params: Any
    probe: probes_lib.Probe
    probe_params: Any  # unstacked, its checkpoint of best validation CE on all steps
    identity: dict  # diagnose.json's record
    data_meta: dict  # the diagnosed dataset's meta (its collection seed, if recorded)


def load_diagnostic(workdir: str) -> Diagnostic:
    """The diagnostic a ``run`` in ``workdir`` trained, with the PreCo it reads. The
    statistics its inputs are standardised with are recomputed from the recorded dataset,
    as ``run`` computed them; InputError if the workdir's diagnostic is not trained, or its
    dataset or PreCo checkpoint has changed since."""
    from preco_jax.training import seeds as seeds_lib

    path = os.path.join(workdir, "diagnose.json")
    if not os.path.exists(path):
        raise InputError(f"{workdir}: no diagnose.json (not an experiments.diagnose workdir)")
    if not os.path.exists(os.path.join(workdir, "stages", "probe_diagnostic.json")):
        raise InputError(f"{workdir}: the diagnostic is not trained yet (rerun diagnose there)")
    ident = io.read_json(path)
    try:
        raw = dict(ident["probe_settings"])
        config = probes_lib.ProbeConfig(**raw.pop("config"))
        settings = suite.ProbeSettings(config=config, **raw)
        data_path, preco_dir, seed = ident["data"], ident["preco"], int(ident["seed"])
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path}: unreadable probe settings ({e})") from None
    ds = load_dataset(data_path)
    if data.fingerprint(ds) != ident["data_fingerprint"]:
        raise InputError(f"{data_path} changed since {workdir} was diagnosed")
    preco, params, step, what = load_preco(preco_dir, seed, ds)
    if (what, int(step)) != (ident["preco_model"], int(ident["preco_step"])):
        raise InputError(
            f"{preco_dir} now gives {what} at step {step}; {workdir} diagnosed "
            f"{ident['preco_model']} at step {ident['preco_step']}"
        )
    train_ds, _ = data.split(ds, float(ident["test_fraction"]), seed)
    fit_ds, _ = suite.fit_val_split(train_ds, settings, seed)
    inputs = {seed: suite.probe_inputs(preco, params, fit_ds, settings)}
    loaded = suite.load_probes(
        inputs, os.path.join(workdir, "probes"), settings, [seed], kinds=("diagnostic",)
    )
    probe, selected = loaded["diagnostic"]
    probe_params = seeds_lib.unstack(selected.params["all"], 0)
    return Diagnostic(preco, params, probe, probe_params, ident, dict(ds.meta))


def _identity(
    data_path: str,
    ds,
    preco_dir: str,
    what: str,
    step: int,
    seed: int,
    label: str,
    test_fraction: float,
    settings,
) -> dict:
    return {
        "data": os.path.abspath(data_path),
        "data_fingerprint": data.fingerprint(ds),
        "preco": os.path.abspath(preco_dir),
        "preco_model": what,
        "preco_step": int(step),
        "seed": int(seed),
        "size": label,
        "test_fraction": float(test_fraction),
        "probe_settings": io.to_jsonable(
            {**dataclasses.asdict(settings), "config": dataclasses.asdict(settings.config)}
        ),
    }


def run(
    data_path: str,
    preco_dir: str,
    workdir: str,
    settings: suite.ProbeSettings,
    seed: int = 0,
    test_fraction: float = 0.2,
    label: str = "",
    log: Log = print,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """Diagnoses ``preco_dir``'s PreCo on ``data_path`` into ``workdir`` (module docstring);
    the probes train under ``settings`` (``label`` names them, e.g. a passive size), the
    test split is ``test_fraction``. Returns the metrics written."""
    from preco_jax.experiment.stages import Stages

    ds = load_dataset(data_path)
    preco, params, step, what = load_preco(preco_dir, seed, ds)
    os.makedirs(workdir, exist_ok=True)
    ident = _identity(data_path, ds, preco_dir, what, step, seed, label, test_fraction, settings)
    identity.claim(
        os.path.join(workdir, "diagnose.json"),
        ident,
        error=InputError,  # before linear_steps
        defaults={"probe_settings": {"linear_steps": settings.linear_steps}},
    )
    try:
        train_ds, test_ds = data.split(ds, test_fraction, seed)
        fit_ds, val_ds = suite.fit_val_split(train_ds, settings, seed)
    except data.DatasetError as e:
        raise InputError(f"{data_path}: {e}") from None
    log(
        f"diagnosing {what} (step {step}) of {preco_dir} on {ds.num_episodes} episodes: "
        f"{fit_ds.num_episodes} fit, {val_ds.num_episodes} validation, {test_ds.num_episodes} test"
    )
    stages = Stages(workdir, log)
    records = {}
    for w in REPORT_WINDOWS:
        records[f"linear_{w}"] = stages.run(
            f"linear_{w}",
            lambda w=w: linear.passive_linear_probe(
                preco,
                params,
                train_ds,
                test_ds,
                w,
                settings.linear_steps,
                state=settings.config.state,
                sensitivity_rows=None if w == "all" else 20_000,
            ),
        )
    inputs = {seed: suite.probe_inputs(preco, params, fit_ds, settings)}
    for kind in probes_lib.KINDS:
        records[f"probe_{kind}"] = stages.run(
            f"probe_{kind}",
            lambda kind=kind: suite.train_probes(
                kind,
                inputs,
                [(fit_ds, val_ds)],
                os.path.join(workdir, "probes", kind),
                settings,
                [seed],
                log,
                deadline,
            ),
        )
    records["evaluate"] = stages.run(
        "evaluate",
        lambda: suite.evaluate_probes(
            suite.load_probes(inputs, os.path.join(workdir, "probes"), settings, [seed]),
            0,
            test_ds,
            os.path.join(workdir, "eval"),
            settings,
            seed,
        ),
    )
    window_inputs = suite.window_inputs(inputs[seed], preco, params, fit_ds, settings)
    for kind in suite.SENSITIVITY_KINDS:
        for w in WINDOWS:
            records[f"sensitivity_{kind}_{w}"] = stages.run(
                f"sensitivity_{kind}_{w}",
                lambda kind=kind, w=w: suite.learned_sensitivity(
                    kind,
                    window_inputs,
                    fit_ds,
                    val_ds,
                    test_ds,
                    w,
                    settings,
                    seed,
                    log,
                    os.path.join(workdir, "sensitivity", f"{kind}_{w}"),
                    deadline,
                ),
            )
            deadline.check()
    summary = io.read_json(os.path.join(workdir, "eval", "summary.json"))
    return diagnose_report.write(workdir, ident, summary, records, settings)
