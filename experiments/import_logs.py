"""Imports a robot log of the turntable rig (CSV or NPZ) into a dataset.

  python -m experiments.import_logs --input=logs/session1.csv --out=runs/real/test.npz

The log's schema (per-frame groups, units, label and episode columns) is in
``preco_jax/collection/logs.py`` and ``notes/shadow_rig.md``. A log that breaks it (a
missing column, a group of the wrong size, a non-finite value, episodes of unequal length
or with gaps in their frame indices, a label that changes inside an episode) gets one
``error:`` line and exit status 1; bad flags, status 2.
"""

from __future__ import annotations

from absl import flags

from experiments import cli

_INPUT = flags.DEFINE_string("input", None, "The log: a .csv or .npz file.")
_OUTPUT = flags.DEFINE_string("out", None, "The dataset to write (.npz).")
_FORMAT = flags.DEFINE_enum(
    "format", "auto", ["auto", "csv", "npz"], "Log format; auto: by the input's extension."
)


def main(argv):
    del argv
    from preco_jax.collection import logs

    src = cli.input_file(_INPUT.value, "input")
    out = cli.require(_OUTPUT.value, "out")
    ds = logs.import_log(src, out, _FORMAT.value)
    ignored = ds.meta["ignored_columns"]
    print(
        f"wrote {out}: {ds.num_episodes} episodes of {ds.episode_length} frames, "
        f"{len(set(ds.labels['orientation'].tolist()))} distinct orientations, contact in "
        f"{ds.contact.mean():.1%} of frames"
        + (f"; ignored columns {', '.join(ignored)}" if ignored else ""),
        flush=True,
    )


if __name__ == "__main__":
    cli.run(main)
