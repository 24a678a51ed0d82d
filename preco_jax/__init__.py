"""preco-jax: Learning Awareness Models (Amos et al., ICLR 2018) in JAX.

Public API of the dynamics model (no MuJoCo needed):

  config      PreCoConfig, get_preset, PRESETS, parse_overrides
  mdn         Mixture, log_prob, renyi2_entropy, sample, mean, variance, cdf, quantile
  preco       PreCo, make_preco, compute_normalizer
  overshoot   make_overshoot, Overshoot, SequenceNLL
  synthetic   generate_synthetic (a preco_jax.data.Dataset), SyntheticConfig
  train       make_train_step, make_optimizer, init_state, load_params, read_run_config,
              TrainingError, NonFiniteError (the loop itself: preco_jax.training.train.train;
              the name is the module's). All take the model built once by make_preco.
  checkpoint  make_checkpointer, CheckpointError
  model_eval  make_evaluator, fit_baselines, baseline_nll, report
  planner     PlannerConfig, make_planner, project, check_finite (objectives:
              preco_jax.control.objectives)

Modules that need MuJoCo (``collect``, ``control``, ``grasp_quality``) and the diagnostics
(``diagnostics``, ``evaluation``) are imported by name: ``from preco_jax import control``.

The last three import orbax and matplotlib, so they load on first attribute access.
"""

import importlib

from preco_jax.config import PRESETS, ConfigError, PreCoConfig, get_preset, parse_overrides
from preco_jax.control.planner import PlannerConfig, check_finite, make_planner, project
from preco_jax.model.mdn import Mixture, log_prob, renyi2_entropy
from preco_jax.model.overshoot import Overshoot, SequenceNLL, make_overshoot
from preco_jax.model.preco import PreCo, compute_normalizer, make_preco
from preco_jax.synthetic import SyntheticConfig
from preco_jax.synthetic import generate as generate_synthetic

_LAZY = {
    "make_train_step": "preco_jax.training.train",
    "make_optimizer": "preco_jax.training.train",
    "init_state": "preco_jax.training.train",
    "load_params": "preco_jax.training.train",
    "read_run_config": "preco_jax.training.workdir",
    "TrainingError": "preco_jax.training.workdir",
    "NonFiniteError": "preco_jax.training.train",
    "make_checkpointer": "preco_jax.training.checkpoint",
    "CheckpointError": "preco_jax.training.checkpoint",
    "make_evaluator": "preco_jax.training.model_eval",
    "fit_baselines": "preco_jax.training.model_eval",
    "baseline_nll": "preco_jax.training.model_eval",
    "report": "preco_jax.training.model_eval",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'preco_jax' has no attribute {name!r}")


__all__ = [
    "PRESETS",
    "ConfigError",
    "Mixture",
    "Overshoot",
    "PreCo",
    "PreCoConfig",
    "PlannerConfig",
    "SequenceNLL",
    "SyntheticConfig",
    "check_finite",
    "compute_normalizer",
    "generate_synthetic",
    "get_preset",
    "log_prob",
    "make_overshoot",
    "make_planner",
    "make_preco",
    "parse_overrides",
    "project",
    "renyi2_entropy",
    *_LAZY,
]
