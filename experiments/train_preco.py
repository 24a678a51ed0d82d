"""Trains a PreCo dynamics model; rerunning the same command resumes from the workdir.

    python -m experiments.train_preco --config=tiny --synthetic --workdir=runs/tiny \
        --num_steps=300
    python -m experiments.train_preco --config=passive --data=runs/grasp.npz \
        --workdir=runs/passive --num_steps=20000 --time_budget_s=3600 --seeds=0,1,2 \
        --config.num_overshoot_steps=45

``--seeds`` trains several seeds as one program (each with its own init, data order and
train/test split of the data); writes ``run.json``, ``checkpoints/``, ``metrics.jsonl``
and, at the end, ``report.html`` + ``report.md`` (``preco_jax/training/report.py``),
``eval/eval.json`` and ``eval/eval.png`` (test NLL per horizon against baselines;
predicted bands; ``eval/seed_<s>/`` with several seeds) to the workdir. ``--config`` names the model preset
(paper Table 2); ``--config.FIELD=VALUE`` (repeatable) sets any ``PreCoConfig`` field of
it, typed by the field. Exit status: 0 done, 75 stopped at ``--time_budget_s`` (rerun
to continue), 2 bad flags, 1 other failure, with one line on stderr.

Several hosts: add ``--coordinator_address=host0:1234 --num_processes=P --process_id=i``
(``experiments/distributed_flags.py``) on each; every step then spans all hosts' devices
(``--config.batch_size`` a multiple of their total). Give each process its own ``--workdir``
(e.g. on local disk): every process holds and writes the same replicated state.
"""

from __future__ import annotations

import os

from absl import flags

from experiments import cli, distributed_flags
from preco_jax.config import PRESETS

_CONFIG = cli.config_flag(
    PRESETS, "tiny", "PreCo model preset (preco_jax/config.py)", example="num_overshoot_steps=48"
)
_DATA = flags.DEFINE_list(
    "data", None, "dataset .npz (preco_jax.data format); several, comma-separated, are joined"
)
_SYNTHETIC = flags.DEFINE_bool("synthetic", False, "train on preco_jax.synthetic data")
_SYN_EPISODES = flags.DEFINE_integer("synthetic_episodes", 128, "synthetic episodes")
_SYN_LENGTH = flags.DEFINE_integer("synthetic_length", 40, "synthetic episode length")
_TEST_FRACTION = flags.DEFINE_float("test_fraction", 0.1, "episodes held out for testing")
_WORKDIR = cli.workdir_flag("run directory (created; resumed if present)")
_NUM_STEPS = flags.DEFINE_integer("num_steps", 1000, "total training steps")
_SEEDS = cli.seeds_flag("comma-separated seeds trained as one program (init, data order, split)")
_PER_CALL = flags.DEFINE_integer(
    "steps_per_call", None, "train steps per device call (default: gcd of the three intervals)"
)
_SEED_BATCHING = flags.DEFINE_enum(
    "seed_batching", "vmap", ["vmap", "map"], "seeds batched (vmap) or one after another (map)"
)
_CKPT_EVERY = flags.DEFINE_integer("checkpoint_every", 200, "steps between checkpoints")
_EVAL_EVERY = flags.DEFINE_integer("eval_every", 200, "steps between test evaluations")
_LOG_EVERY = flags.DEFINE_integer("log_every", 50, "steps between progress lines")
_BUDGET = cli.time_budget_flag("checkpoint")
_REPORT = flags.DEFINE_bool(
    "report", True, "write eval/ (figure + JSON) and report.html / report.md after training"
)
_REPORT_ROLLOUT = flags.DEFINE_integer(
    "report_rollout", None, "open-loop steps in the figure (default: num_overshoot_steps)"
)


def _config():
    from preco_jax.config import get_preset

    return cli.resolve_config(get_preset(_CONFIG.value))[0]


def _check_data_flags() -> None:
    if (_DATA.value is None) == (not _SYNTHETIC.value):
        raise cli.UsageError("pass exactly one of --data=PATH or --synthetic")
    for path in _DATA.value or ():
        cli.input_file(path, "data")


def _dataset():
    from preco_jax import data, synthetic

    if _SYNTHETIC.value:
        syn = synthetic.SyntheticConfig(
            num_episodes=_SYN_EPISODES.value, episode_length=_SYN_LENGTH.value
        )
        return synthetic.generate(syn, seed=0)
    parts = [data.load(p) for p in _DATA.value]
    return data.concatenate(parts, common_labels=True) if len(parts) > 1 else parts[0]


def _summary(r: dict, out: str) -> str:
    def f(v):
        return "n/a" if v is None else f"{v:.3f}"

    h = len(r["horizon"])
    return (
        f"test NLL (nats/dim) h1: model {f(r['model_nll_per_horizon'][0])}, persistence "
        f"{f(r['persistence_nll_per_horizon'][0])}, marginal "
        f"{f(r['marginal_nll_per_horizon'][0])}; h{h}: model "
        f"{f(r['model_nll_per_horizon'][-1])}, persistence "
        f"{f(r['persistence_nll_per_horizon'][-1])} -> {out}/eval.png"
    )


def main(argv) -> None:
    del argv
    config = _config()
    workdir = cli.require(_WORKDIR.value, "workdir")
    seeds = cli.parse_seeds(_SEEDS.value)
    if not 0.0 < _TEST_FRACTION.value < 1.0:
        raise cli.UsageError(f"--test_fraction must be in (0, 1), got {_TEST_FRACTION.value}")
    _check_data_flags()
    from preco_jax import budget

    deadline = budget.Deadline.after(_BUDGET.value)
    distributed_flags.initialize()
    from preco_jax import data
    from preco_jax.model.preco import make_preco
    from preco_jax.training import model_eval
    from preco_jax.training.train import train

    ds = _dataset()
    splits = [data.split(ds, _TEST_FRACTION.value, s) for s in seeds]
    print(
        f"preset {_CONFIG.value}: {splits[0][0].num_episodes} train / {splits[0][1].num_episodes} "
        f"test episodes of {ds.episode_length} steps per seed, {ds.observations.shape[-1]} "
        f"sensors, {ds.actions.shape[-1]} actions",
        flush=True,
    )
    preco = make_preco(config)
    result = train(
        preco,
        [tr for tr, _ in splits],
        [te for _, te in splits],
        workdir,
        num_steps=_NUM_STEPS.value,
        seeds=seeds,
        checkpoint_every=_CKPT_EVERY.value,
        eval_every=_EVAL_EVERY.value,
        log_every=_LOG_EVERY.value,
        steps_per_call=_PER_CALL.value,
        seed_batching=_SEED_BATCHING.value,
        log=lambda s: print(s, flush=True),
        deadline=deadline,
    )
    if _REPORT.value:
        from preco_jax.training import report

        evals, dirs = {}, {}
        for i, (s, (train_ds, test_ds)) in enumerate(zip(seeds, splits, strict=True)):
            dirs[s] = os.path.join(workdir, "eval", *([f"seed_{s}"] if len(seeds) > 1 else []))
            evals[s] = model_eval.report(
                preco,
                result.seed_params(i),
                train_ds,
                test_ds,
                dirs[s],
                rollout_length=_REPORT_ROLLOUT.value,
            )
            print(_summary(evals[s], dirs[s]), flush=True)
        _, html = report.write(workdir, config, evals, dirs)
        print(f"report: {html}", flush=True)


if __name__ == "__main__":
    cli.run(main)
