"""Grasp-quality figures of a grasp dataset: does the scripted grasp really touch the target?

  python -m experiments.grasp_quality --data=runs/grasp.npz

Prints ``preco_jax.collection.grasp_quality.grasp_quality`` as JSON.
"""

from __future__ import annotations

import json

from absl import app, flags

_DATA = flags.DEFINE_string("data", None, "Grasp dataset (.npz) from experiments.collect --policy=grasp.", required=True)
_MIN_DIGITS = flags.DEFINE_integer("min_digits", 4, "Digits that must touch at the grasp peak.")
_OUT = flags.DEFINE_string("out", None, "Also write the JSON here.")


def main(argv):
    del argv
    from preco_jax import data
    from preco_jax.collection.grasp_quality import grasp_quality

    text = json.dumps(grasp_quality(data.load(_DATA.value), _MIN_DIGITS.value), indent=1)
    print(text)
    if _OUT.value:
        with open(_OUT.value, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    app.run(main)
