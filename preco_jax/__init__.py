"""preco-jax: Learning Awareness Models (Amos et al., ICLR 2018) in JAX.

The package, by what each part is (README's layout table has every module):

  config, overrides, data, io, budget, identity, sharding, synthetic    leaf modules
  report_doc, provenance    a run's report as one document (markdown and HTML); its command,
                            versions and hardware
  benchmarking  the benchmarks' timer, memory probe and table
  model/        mdn, networks, preco (the PreCo model), overshoot (its loss)
  training/     train (resumable loop), checkpoint (verified orbax), model_eval, workdir
  control/      planner (projected-Adam MPC), objectives, closed_loop (on the MJX hand)
  collection/   policies, collect, rollout, grasp_quality, render
  diagnostics/  probes (diagnostic and baselines), evaluation (Fig. 4), linear, suite, diagnose
  experiment/   what the experiment recipes share: the stage runner
  passive/      the passive experiment: sizes, stages, pipeline, report
  active/       active collection and the strategy comparison (Figs. 5-6)
  shadow/       the turntable orientation experiment (Fig. 10)

The names below are the model-side API, importable from the package itself:

  config      PreCoConfig, get_preset, PRESETS, ConfigError (overrides: preco_jax.overrides)
  mdn         Mixture, log_prob, renyi2_entropy
  preco       PreCo, make_preco, compute_normalizer
  overshoot   make_overshoot, Overshoot, SequenceNLL
  synthetic   generate_synthetic (a preco_jax.data.Dataset), SyntheticConfig
  train       make_train_step, make_optimizer, init_state, load_params, read_run_config,
              TrainingError, NonFiniteError (the loop itself: preco_jax.training.train.train).
              All take the model built once by make_preco.
  checkpoint  make_checkpointer, CheckpointError
  model_eval  make_evaluator, fit_baselines, baseline_nll, report
  calibration make_calibration, central_intervals (open-loop calibration to 100 steps)
  planner     PlannerConfig, make_planner, project, check_finite

Every name loads its module on first access, so ``import preco_jax`` (and the ``--help``
of every binary) starts neither JAX nor orbax.
"""

import importlib

_LAZY = {
    **dict.fromkeys(
        ("PRESETS", "ConfigError", "PreCoConfig", "get_preset"),
        "preco_jax.config",
    ),
    **dict.fromkeys(
        ("PlannerConfig", "check_finite", "make_planner", "project"), "preco_jax.control.planner"
    ),
    **dict.fromkeys(("Mixture", "log_prob", "renyi2_entropy"), "preco_jax.model.mdn"),
    **dict.fromkeys(("Overshoot", "SequenceNLL", "make_overshoot"), "preco_jax.model.overshoot"),
    **dict.fromkeys(("PreCo", "compute_normalizer", "make_preco"), "preco_jax.model.preco"),
    "SyntheticConfig": "preco_jax.synthetic",
    **dict.fromkeys(
        ("make_train_step", "make_optimizer", "init_state", "load_params", "NonFiniteError"),
        "preco_jax.training.train",
    ),
    **dict.fromkeys(("read_run_config", "TrainingError"), "preco_jax.training.workdir"),
    **dict.fromkeys(("make_checkpointer", "CheckpointError"), "preco_jax.training.checkpoint"),
    **dict.fromkeys(
        ("make_evaluator", "fit_baselines", "baseline_nll", "report"),
        "preco_jax.training.model_eval",
    ),
    **dict.fromkeys(("make_calibration", "central_intervals"), "preco_jax.training.calibration"),
}
_RENAMED = {"generate_synthetic": ("preco_jax.synthetic", "generate")}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _RENAMED:
        module, attr = _RENAMED[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'preco_jax' has no attribute {name!r}")


__all__ = sorted([*_LAZY, *_RENAMED])
