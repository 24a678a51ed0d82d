"""The diagnostic suite on any dataset and any trained PreCo (paper Section 6.2, Fig. 4).

    python -m experiments.diagnose --data=runs/grasp.npz --preco=runs/preco --workdir=runs/diag
    python -m experiments.diagnose --data=runs/p/seed_0/data.npz --preco=runs/p/preco \
        --workdir=runs/p_diag --seed=0 --config=medium --config.probe_steps=4000

``--preco`` is a ``train_preco`` workdir (its only seed, or ``--seed``) or a passive run's
``preco/`` folder (the plain lane of ``--seed``). The data (the project's ``.npz`` format,
with ``shape_class`` and ``phase`` labels, e.g. ``experiments.collect --config=grasp``) are
split by ``--seed``; the probes (the diagnostic on the frozen PreCo states, MLP, LSTM,
RandLSTM, linear readers) train under the settings of the passive size ``--config`` (its
probe fields and ``test_fraction``, any changed by ``--config.PATH=VALUE``), with validation
selection and positive controls (``preco_jax/diagnostics/diagnose.py``). Writes
``WORKDIR/report.html``, ``report.md`` and ``metrics.json``; rerunning resumes. Exit
status: 0 done, 75 stopped at ``--time_budget_s`` (rerun to continue), 2 bad flags, 1
unusable inputs (a dataset without the labels, a PreCo of another sensor count...).
"""

from __future__ import annotations

from absl import flags

from experiments import cli
from preco_jax.passive.sizes import SIZES

_DATA = flags.DEFINE_string("data", None, "dataset .npz with shape_class and phase labels")
_PRECO = flags.DEFINE_string(
    "preco", None, "trained PreCo: a train_preco workdir or a passive run's preco/"
)
_WORKDIR = cli.workdir_flag()
_SEED = flags.DEFINE_integer("seed", 0, "split seed (and the PreCo's seed or lane)", lower_bound=0)
_CONFIG = cli.config_flag(
    SIZES,
    "small",
    "passive size whose probe settings and test split to use",
    example="probe_steps=4000",
)
_BUDGET = cli.time_budget_flag("chunk")


def main(argv) -> None:
    del argv
    import os

    from preco_jax import budget
    from preco_jax.diagnostics import diagnose
    from preco_jax.passive import sizes

    name = _CONFIG.value
    size, deviations = cli.resolve_size(sizes, name)
    data_path = cli.input_file(_DATA.value, "data")
    preco_dir = cli.require(_PRECO.value, "preco")
    if not os.path.isdir(preco_dir):
        raise cli.UsageError(f"--preco={preco_dir}: no such directory")
    workdir = cli.require(_WORKDIR.value, "workdir")
    log = lambda m: print(m, flush=True)  # noqa: E731
    m = diagnose.run(
        data_path,
        preco_dir,
        workdir,
        size.probe_settings(),
        _SEED.value,
        size.test_fraction,
        name + "".join(f", {k}={v}" for k, v in sorted(deviations.items())),
        log,
        budget.Deadline.after(_BUDGET.value),
    )
    for w in ("rest", "release", "closed"):
        row = m["windows"][w]
        log(
            f"{w}: median CE "
            + ", ".join(
                f"{p} {row[p]['median_ce']:.3f}"
                for p in diagnose.PROBES
                if row.get(p, {}).get("median_ce") is not None
            )
        )
    log(m["gate"]["sentence"])
    log(f"rest: {m['verdicts']['rest']['sentence']}")
    log(f"report: {os.path.join(workdir, 'report.html')}")


if __name__ == "__main__":
    cli.run(main)
