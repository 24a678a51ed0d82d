"""Does anything the hand senses while fully open still tell the shape it last held?

The passive experiment's headline reads shape at ``open`` steps after a grasp, where no
touch sensor fires; the paper's claim needs a memoryless reader to be near chance there.
This fits a linear probe (``preco_jax.diagnostics.linear.open_phase_leak``: softmax
regression on x_t at open steps after the first grasp, per sensor group, split by episode)
and reports test cross-entropy (chance ln 3 = 1.10 nats) and accuracy (chance 0.33).

    python -m experiments.collect --config.num_episodes=120 --out=runs/leak/grasp.npz
    python -m experiments.open_phase_leak --data=runs/leak/grasp.npz --out=runs/leak/leak.json

The JSON goes to ``--out`` (and the table to stdout), or without ``--out`` alone on stdout
(the table then goes to stderr).
"""

from __future__ import annotations

import sys

from absl import flags

from experiments import cli

_DATA = flags.DEFINE_string("data", None, "grasp dataset (.npz) with a phase label")
_TEST = flags.DEFINE_float("test_fraction", 1 / 3, "episodes held out (the last ones)")
_STEPS = flags.DEFINE_integer("num_steps", 500, "gradient steps", lower_bound=1)
_L2 = flags.DEFINE_float("l2", 1e-3, "weight decay", lower_bound=0.0)
_OUT = flags.DEFINE_string("out", None, "write the JSON here (else it goes alone to stdout)")


def main(argv):
    del argv
    path = cli.input_file(_DATA.value, "data")
    if not 0.0 < _TEST.value < 1.0:
        raise cli.UsageError(f"--test_fraction must be in (0, 1), got {_TEST.value}")
    from preco_jax import data
    from preco_jax.diagnostics import linear

    out = linear.open_phase_leak(data.load(path), _TEST.value, _STEPS.value, _L2.value)
    table = sys.stdout if _OUT.value else sys.stderr
    print(
        f"open steps after the first grasp: {out['open_steps_train']} train, "
        f"{out['open_steps_test']} test; chance CE {out['chance_ce']:.3f}",
        file=table,
    )
    for g, r in out["groups"].items():
        print(
            f"{g:12s} dims {r['dims']:3d}  test CE {r['test_ce']:.3f}  "
            f"accuracy {r['test_accuracy']:.3f}",
            file=table,
        )
    cli.emit_json(out, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
