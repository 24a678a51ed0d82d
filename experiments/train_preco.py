"""Trains a PreCo dynamics model; rerunning the same command resumes from the workdir.

    python -m experiments.train_preco --preset=tiny --synthetic --workdir=runs/tiny \
        --num_steps=300
    python -m experiments.train_preco --preset=passive --data=runs/grasp.npz \
        --workdir=runs/passive --num_steps=20000

Writes ``run.json``, ``checkpoints/``, ``metrics.jsonl`` and, at the end, ``eval/eval.json``
and ``eval/eval.png`` (test NLL per horizon against baselines; predicted bands) to the
workdir. Any bad input stops with one line on stderr and exit status 1.

Several hosts: add ``--coordinator_address=host0:1234 --num_processes=P --process_id=i``
(``experiments/distributed_flags.py``) on each; every step then spans all hosts' devices
(``--batch_size`` a multiple of their total). Give each process its own ``--workdir``
(e.g. on local disk): every process holds and writes the same replicated state.
"""

from __future__ import annotations

import json
import sys

from absl import app, flags, logging

from experiments import distributed_flags

_PRESET = flags.DEFINE_string("preset", "tiny", "passive | active | shadow | tiny")
_DATA = flags.DEFINE_list(
    "data", None, "dataset .npz (preco_jax.data format); several, comma-separated, are joined"
)
_SYNTHETIC = flags.DEFINE_bool("synthetic", False, "train on preco_jax.synthetic data")
_SYN_EPISODES = flags.DEFINE_integer("synthetic_episodes", 128, "synthetic episodes")
_SYN_LENGTH = flags.DEFINE_integer("synthetic_length", 40, "synthetic episode length")
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (created; resumed if present)")
_NUM_STEPS = flags.DEFINE_integer("num_steps", 1000, "total training steps")
_SEED = flags.DEFINE_integer("seed", 0, "seed of init, data order and split")
_CKPT_EVERY = flags.DEFINE_integer("checkpoint_every", 200, "steps between checkpoints")
_EVAL_EVERY = flags.DEFINE_integer("eval_every", 200, "steps between test evaluations")
_LOG_EVERY = flags.DEFINE_integer("log_every", 50, "steps between progress lines")
_BATCH = flags.DEFINE_integer("batch_size", None, "override the preset's batch_size")
_LR = flags.DEFINE_float("learning_rate", None, "override adam_learning_rate")
_OVERRIDE = flags.DEFINE_multi_string(
    "override", [], "config field=value (value parsed as JSON if possible), repeatable"
)
_REPORT = flags.DEFINE_bool("report", True, "write eval/ (figure + JSON) after training")
_REPORT_ROLLOUT = flags.DEFINE_integer(
    "report_rollout", None, "open-loop steps in the figure (default: num_overshoot_steps)"
)


def _parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--override expects field=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _main(argv) -> None:
    del argv
    from preco_jax import data, synthetic
    from preco_jax.config import get_preset
    from preco_jax.model.preco import make_preco
    from preco_jax.training import model_eval
    from preco_jax.training.train import train

    if _WORKDIR.value is None:
        raise ValueError("--workdir is required")
    if (_DATA.value is None) == (not _SYNTHETIC.value):
        raise ValueError("pass exactly one of --data=PATH or --synthetic")
    overrides = _parse_overrides(_OVERRIDE.value)
    if _BATCH.value is not None:
        overrides["batch_size"] = _BATCH.value
    if _LR.value is not None:
        overrides["adam_learning_rate"] = _LR.value
    config = get_preset(_PRESET.value, **overrides)
    if _SYNTHETIC.value:
        ds = synthetic.generate(
            synthetic.SyntheticConfig(
                num_episodes=_SYN_EPISODES.value, episode_length=_SYN_LENGTH.value
            ),
            seed=_SEED.value,
        )
    else:
        parts = [data.load(p) for p in _DATA.value]
        ds = data.concatenate(parts, common_labels=True) if len(parts) > 1 else parts[0]
    train_ds, test_ds = data.split(ds, config.test_fraction, _SEED.value)
    print(
        f"preset {_PRESET.value}: {train_ds.num_episodes} train / {test_ds.num_episodes} test "
        f"episodes of {ds.episode_length} steps, {ds.observations.shape[-1]} sensors, "
        f"{ds.actions.shape[-1]} actions",
        flush=True,
    )
    result = train(
        config,
        train_ds,
        test_ds,
        _WORKDIR.value,
        num_steps=_NUM_STEPS.value,
        seed=_SEED.value,
        checkpoint_every=_CKPT_EVERY.value,
        eval_every=_EVAL_EVERY.value,
        log_every=_LOG_EVERY.value,
        log=lambda s: print(s, flush=True),
    )
    if _REPORT.value:
        import os

        out = os.path.join(_WORKDIR.value, "eval")
        r = model_eval.report(
            make_preco(config),
            result.params,
            train_ds,
            test_ds,
            out,
            rollout_length=_REPORT_ROLLOUT.value,
        )

        def f(v):
            return "n/a" if v is None else f"{v:.3f}"

        print(
            f"test NLL (nats/dim) h1: model {f(r['model_nll_per_horizon'][0])}, persistence "
            f"{f(r['persistence_nll_per_horizon'][0])}, marginal "
            f"{f(r['marginal_nll_per_horizon'][0])}; h{len(r['horizon'])}: model "
            f"{f(r['model_nll_per_horizon'][-1])}, persistence "
            f"{f(r['persistence_nll_per_horizon'][-1])} -> {out}/eval.png",
            flush=True,
        )


def main(argv) -> None:
    distributed_flags.initialize()
    from preco_jax.training.checkpoint import CheckpointError
    from preco_jax.training.train import NonFiniteError

    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    try:
        _main(argv)
    except (ValueError, CheckpointError, NonFiniteError, OSError) as e:
        # DatasetError, ConfigError and TrainingError are ValueErrors.
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main)
