"""Grasp-quality figures of a grasp dataset: does the scripted grasp really touch the target?

  python -m experiments.grasp_quality --data=runs/grasp.npz [--out=runs/grasp_quality.json]

Writes ``preco_jax.collection.grasp_quality.grasp_quality`` as JSON to ``--out``, or
alone on stdout.
"""

from __future__ import annotations

from absl import flags

from experiments import cli

_DATA = flags.DEFINE_string(
    "data", None, "Grasp dataset (.npz) from experiments.collect --config=grasp."
)
_MIN_DIGITS = flags.DEFINE_integer(
    "min_digits", 4, "Digits that must touch at the grasp peak.", lower_bound=1, upper_bound=5
)
_OUT = flags.DEFINE_string("out", None, "Write the JSON here (else it goes alone to stdout).")


def main(argv):
    del argv
    path = cli.input_file(_DATA.value, "data")
    from preco_jax import data
    from preco_jax.collection.grasp_quality import grasp_quality

    cli.emit_json(grasp_quality(data.load(path), _MIN_DIGITS.value), _OUT.value)


if __name__ == "__main__":
    cli.run(main)
