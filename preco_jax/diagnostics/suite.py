"""The diagnostic suite on one dataset and one trained PreCo per seed: the probes of
``probes.py`` trained with validation selection (``probe_training.train_probe_selected``),
their test losses and statistics (``evaluation.py``). The passive pipeline's probe stages
and ``experiments.diagnose`` both run these functions.

Budget rule, the same for the diagnostic and every baseline: each seed's training split is
cut again, by whole episodes stratified by shape, into the episodes the probes fit and
``val_fraction`` of them for validation; every probe trains ``steps`` Adam steps, is scored
on validation every ``eval_every`` steps, and the probe judged on a window (and on all
steps) is its checkpoint of best validation CE there. Inputs are standardised per step
group (``probes.py``: ``standardise = "window"``) or over all steps (``"global"``).

Positive controls (``measure_learned``): a shape code of known strength planted into what
a probe reads at a window's steps (``probes.with_plant``), the probe retrained under this
same rule, once per strength, as lanes of one program (``sensitivity.py`` scores them).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from preco_jax import budget, data, io
from preco_jax.diagnostics import probe_training, sensitivity
from preco_jax.diagnostics import probes as probes_lib

Log = Callable[[str], None]
STANDARDISE = ("window", "global")
# The learned probes whose positive control every report gives, per window.
SENSITIVITY_KINDS = ("diagnostic", "mlp")
# Strengths of their planted codes (sd of the input; each one more lane of the training).
LEARNED_STRENGTHS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


@dataclasses.dataclass(frozen=True)
class ProbeSettings:
    """How the suite's probes train; static, shared by every probe and seed."""

    config: probes_lib.ProbeConfig
    steps: int  # Adam steps per probe (the budget; validation picks the checkpoint)
    chunk: int  # steps between checkpoints (and budget checks)
    eval_every: int  # steps between validation scores
    val_fraction: float  # of each seed's training episodes held out for validation
    standardise: str = "window"  # STANDARDISE
    num_boot: int = 500  # bootstrap resamples of the test episodes
    linear_steps: int = 500  # L-BFGS-free gradient steps of each linear reader (``linear.py``)

    def __post_init__(self):
        if self.standardise not in STANDARDISE:
            raise ValueError(
                f"standardise {self.standardise!r} is not one of {', '.join(STANDARDISE)}"
            )
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")
        for name in ("steps", "chunk", "eval_every", "num_boot", "linear_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


class ProbeInputs(NamedTuple):
    """What the probes of one seed are built from; statistics from its fitting episodes,
    ``[F]`` or ``[G, F]`` per step group (``probes.group_statistics``)."""

    preco: Any
    preco_params: Any
    obs_mean: np.ndarray  # [D] / [G, D] sensor statistics (the baselines' inputs)
    obs_std: np.ndarray
    size_mean: np.ndarray  # [3] target half-extents (the size target)
    size_std: np.ndarray
    state_mean: np.ndarray | None  # [F] / [G, F] probed-state statistics (the diagnostic's)
    state_std: np.ndarray | None


def fit_val_split(train_ds: data.Dataset, settings: ProbeSettings, seed: int):
    """``(fit, validation)`` episodes of a seed's training split (whole episodes, stratified
    by shape, deterministic in ``seed``)."""
    return data.split(train_ds, settings.val_fraction, 7919 + seed)


def probe_inputs(preco, preco_params, fit_ds: data.Dataset, settings: ProbeSettings) -> ProbeInputs:
    per_group = settings.standardise == "window"
    groups = probes_lib.step_groups_of(fit_ds)
    num_groups = len(probes_lib.GROUPS) if per_group else 1
    obs_mean, obs_std = probes_lib.group_statistics(
        fit_ds.observations, groups if per_group else np.zeros_like(groups), num_groups
    )
    if not per_group:
        obs_mean, obs_std = obs_mean[0], obs_std[0]
    target_size = np.asarray(fit_ds.labels["size"], np.float64)
    state_mean = state_std = None  # without a PreCo: the sensors' baselines only
    if preco is not None:
        state_mean, state_std = probes_lib.state_statistics(
            preco, preco_params, fit_ds, state=settings.config.state, per_group=per_group
        )
    return ProbeInputs(
        preco,
        preco_params,
        obs_mean,
        obs_std,
        target_size.mean(0),
        np.maximum(target_size.std(0), 1e-6),
        state_mean,
        state_std,
    )


def make_probe(kind: str, inputs: ProbeInputs, settings: ProbeSettings, seed: int):
    """Probe ``kind`` and its initial params (init key fixed by seed and kind)."""
    probe = probes_lib.make_probe(kind, settings.config, inputs.preco)
    kw = {"size_mean": inputs.size_mean, "size_std": inputs.size_std}
    if kind == "diagnostic":
        kw.update(
            preco_params=inputs.preco_params, feat_mean=inputs.state_mean, feat_std=inputs.state_std
        )
    else:
        kw.update(obs_mean=inputs.obs_mean, obs_std=inputs.obs_std)
    k = probes_lib.KINDS.index(kind)
    return probe, probe.init(probe_training.init_key(seed, k), **kw)


def _stacked(kind: str, inputs: dict, settings: ProbeSettings, seeds):
    from preco_jax.training import seeds as seeds_lib

    made = [make_probe(kind, inputs[s], settings, s) for s in seeds]
    return made[0][0], seeds_lib.stack([p for _, p in made])


def train_probes(
    kind: str,
    inputs: dict,
    fit_val: list,
    directory: str,
    settings: ProbeSettings,
    seeds,
    log: Log,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """Trains (or resumes) probe ``kind`` of every seed as one program in ``directory``;
    ``inputs[s]``: seed s's ``ProbeInputs``; ``fit_val[i]``: seed ``seeds[i]``'s ``(fit,
    validation)`` datasets. Returns the record: the budget, and per selection each seed's
    chosen step and validation CE."""
    probe, stacked = _stacked(kind, inputs, settings, seeds)
    k = probes_lib.KINDS.index(kind)
    sel = probe_training.train_probe_selected(
        probe,
        stacked,
        [f for f, _ in fit_val],
        probe_training.Validation([v for _, v in fit_val], settings.eval_every),
        settings.steps,
        [probe_training.train_seed(s, k) for s in seeds],
        checkpoint_dir=directory,
        chunk_steps=settings.chunk,
        log=log,
        deadline=deadline,
    )
    return {
        "steps": settings.steps,
        "eval_every": settings.eval_every,
        "train_loss_per_call": sel.losses,
        **selection_record(sel),
    }


def selection_record(sel: probe_training.Selected) -> dict:
    """``{"selected": {selection: {"step": [S], "val_ce": [S]}}}`` (val_ce None: never scored)."""
    return {
        "selected": {
            name: {
                "step": sel.step[:, j].tolist(),
                "val_ce": [float(v) if np.isfinite(v) else None for v in sel.val_ce[:, j]],
            }
            for j, name in enumerate(sel.selections)
        }
    }


def load_probes(
    inputs: dict, probes_dir: str, settings: ProbeSettings, seeds, kinds=probes_lib.KINDS
) -> dict:
    """``{kind: (probe, Selected)}`` from ``probes_dir/<kind>`` for each of ``kinds``."""
    out = {}
    for kind in kinds:
        probe, template = _stacked(kind, inputs, settings, seeds)
        out[kind] = (
            probe,
            probe_training.load_selected(probe, os.path.join(probes_dir, kind), template),
        )
    return out


def test_losses(probes: dict, i: int, test_ds: data.Dataset, seed: int) -> dict:
    """``{selection: {kind: dict of [N, T]}}``: every probe's test losses (``make_eval_fn``)
    under each selection's params of seed index ``i``; FloatingPointError if any is not
    finite."""
    from preco_jax.training import seeds as seeds_lib

    out: dict[str, dict] = {}
    for kind, (probe, sel) in probes.items():
        evaluate = probes_lib.make_eval_fn(probe)
        for name in sel.selections:
            r = evaluate(seeds_lib.unstack(sel.params[name], i), test_ds)
            for key, v in r.items():
                if not np.all(np.isfinite(v)):
                    raise FloatingPointError(
                        f"probe {kind} ({name}), seed {seed}: non-finite "
                        f"test {key} on {test_ds.num_episodes} episodes"
                    )
            out.setdefault(name, {})[kind] = r
    return out


def evaluate_probes(
    probes: dict, i: int, test_ds: data.Dataset, eval_dir: str, settings: ProbeSettings, seed: int
) -> dict:
    """Seed index ``i``: test losses (``eval/<kind>.npz``: the all-steps selection's, and
    ``<key>@<window>`` under each window's selection) and their statistics
    (``eval/summary.json``: per-timestep curves of the all-steps selection; each window's
    headline from the probes selected on that window)."""
    from preco_jax.diagnostics import evaluation

    os.makedirs(eval_dir, exist_ok=True)
    by_sel = test_losses(probes, i, test_ds, seed)
    for kind in probes:
        arrays = dict(by_sel["all"][kind])
        for name, results in by_sel.items():
            if name != "all":
                arrays.update({f"{k}@{name}": v for k, v in results[kind].items()})
        np.savez(os.path.join(eval_dir, f"{kind}.npz"), **arrays)
    summary = evaluation.summarize(
        by_sel["all"],
        test_ds.labels["shape_class"],
        test_ds.labels["phase"],
        settings.num_boot,
        seed,
        window_results=by_sel,
    )
    io.write_json(os.path.join(eval_dir, "summary.json"), summary)
    return {"num_test_episodes": test_ds.num_episodes}


def window_inputs(
    inputs: ProbeInputs, preco, preco_params, fit_ds: data.Dataset, settings: ProbeSettings
) -> ProbeInputs:
    """``inputs`` with per-group statistics (computed when ``settings`` standardise
    globally): the probes of the positive controls standardise per window."""
    if settings.standardise == "window":
        return inputs
    return probe_inputs(
        preco, preco_params, fit_ds, dataclasses.replace(settings, standardise="window")
    )


def learned_sensitivity(
    kind: str,
    inputs: ProbeInputs,
    fit_ds,
    val_ds,
    test_ds,
    window: str,
    settings: ProbeSettings,
    seed: int,
    log: Log,
    directory: str | None = None,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> dict:
    """The record of probe ``kind``'s positive control on ``window``
    (``measure_learned`` at ``LEARNED_STRENGTHS``; ``inputs`` from ``window_inputs``;
    checkpointed in ``directory``), or why it was skipped (no steps of the window in a
    split)."""
    from preco_jax.diagnostics.windows import window_masks

    have = [
        int(window_masks(np.asarray(d.labels["phase"]))[window].sum())
        for d in (fit_ds, val_ds, test_ds)
    ]
    if min(have) == 0:
        return {
            "skipped": f"{have[0]} fitting, {have[1]} validation and {have[2]} test steps "
            f"in the {window} window"
        }
    log(
        f"[sensitivity] {kind}, {window} window: {len(LEARNED_STRENGTHS)} planted codes + the "
        "unplanted probe as lanes of one program"
    )
    s = measure_learned(
        kind,
        inputs,
        fit_ds,
        val_ds,
        test_ds,
        window,
        settings,
        LEARNED_STRENGTHS,
        settings.num_boot,
        seed=seed,
        log=log,
        checkpoint_dir=directory,
        deadline=deadline,
    )
    return {"sensitivity": s.to_json(), "described": sensitivity.describe(s)}


def window_covariance(
    kind: str, inputs: ProbeInputs, ds: data.Dataset, group: int, state: str, max_episodes=512
) -> np.ndarray:
    """``[F, F]`` covariance of what probe ``kind`` reads (the sensors, or the diagnostic's
    probed PreCo ``state``; raw units, where ``probes.with_plant`` adds the code) over the
    steps of step group ``group`` of ``ds``'s first ``max_episodes`` episodes."""
    if kind == "diagnostic":
        values = probes_lib.probed_states(
            inputs.preco, inputs.preco_params, ds, max_episodes, state
        )
    else:
        values = np.asarray(ds.observations[:max_episodes])
    on = probes_lib.step_groups_of(ds)[: len(values)] == group
    if on.sum() < 2:
        raise ValueError(f"sensitivity: {on.sum()} steps of step group {group} to plant a code at")
    return sensitivity.covariance(values[on])


def measure_learned(
    kind: str,
    inputs,
    fit_ds,
    val_ds,
    test_ds,
    window: str,
    settings,
    strengths: Sequence[float] = LEARNED_STRENGTHS,
    num_boot: int = 500,
    alpha: float = 0.05,
    seed: int = 0,
    log: Callable[[str], None] = lambda _: None,
    checkpoint_dir: str | None = None,
    deadline: budget.Deadline = budget.NO_DEADLINE,
) -> sensitivity.Sensitivity:
    """The positive control of a learned probe ``kind`` (``probes.KINDS``) on window
    ``window`` (``windows.WINDOWS``), under the suite's budget rule (module docstring).

    The code is planted into what the probe reads (the sensors, or the diagnostic's PreCo
    state: ``probes.with_plant``) at the window's steps of every split, along the whitened
    axis of that input's covariance there on the fitting episodes (``window_covariance``,
    ``sensitivity.code_axis``; ``inputs``: ``suite.ProbeInputs`` of ``fit_ds`` under window
    standardisation); the unplanted probe and one per strength
    train as lanes of one program (``probe_training.train_probe_selected``) from the same
    initial params, each lane's checkpoint chosen on the window's validation steps, and
    are scored on the test split's window steps, one mean CE per episode. With
    ``checkpoint_dir`` the lanes' training resumes there (``deadline``: as ``train_probe``).
    """
    from preco_jax.diagnostics.windows import GROUPS, WINDOWS, window_masks
    from preco_jax.training import seeds as seeds_lib

    if window not in WINDOWS:
        raise ValueError(f"sensitivity: window {window!r} is not one of {', '.join(WINDOWS)}")
    if list(strengths) != sorted(strengths) or min(strengths) <= 0:
        raise ValueError(f"sensitivity: strengths must be positive and increasing, got {strengths}")
    masks = [window_masks(np.asarray(d.labels["phase"]))[window] for d in (fit_ds, val_ds, test_ds)]
    if not all(m.any() for m in masks):
        raise ValueError(
            f"sensitivity: no fitting, validation or test steps in the {window} window"
        )
    group = GROUPS.index(window)
    std = inputs.state_std if kind == "diagnostic" else inputs.obs_std
    if np.ndim(std) != 2:
        raise ValueError("sensitivity: inputs must carry per-group statistics ([G, F])")
    axis = sensitivity.code_axis(
        window_covariance(kind, inputs, fit_ds, group, settings.config.state), seed
    )
    num_classes = settings.config.num_classes
    probe, params = make_probe(kind, inputs, settings, seed)
    lanes = [
        probes_lib.with_plant(params, sensitivity.offsets(s, axis, num_classes), group)
        for s in (0.0, *strengths)
    ]
    sel = probe_training.train_probe_selected(
        probe,
        seeds_lib.stack(lanes),
        fit_ds,
        probe_training.Validation(val_ds, settings.eval_every),
        settings.steps,
        [seed * 1000 + i for i in range(len(lanes))],
        checkpoint_dir=checkpoint_dir,
        chunk_steps=settings.chunk,
        log=log,
        deadline=deadline,
    )
    evaluate = probes_lib.make_eval_fn(probe)
    per_episode = []
    for i in range(len(lanes)):
        ce = evaluate(seeds_lib.unstack(sel.params[window], i), test_ds)["ce"]
        per_episode.append(probe_training.masked_episode_mean(ce, masks[2]))
    cls = np.asarray(test_ds.labels["shape_class"])[masks[2].any(1)]
    chance = sensitivity.chance_ce(cls, num_classes)
    return sensitivity.assemble(
        strengths, chance, per_episode[0], per_episode[1:], num_boot, alpha, seed
    )
