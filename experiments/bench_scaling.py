"""Benchmark (not a test): data-parallel throughput on 1..N local devices, and its scaling.

  python -m experiments.bench_scaling --out=runs/bench_scaling.json
  XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_PLATFORMS=cpu \\
      python -m experiments.bench_scaling --per_device_batch=2 --episode_length=2 --T=20 \\
      --preset=tiny --train_steps=2 --repeats=1 --out=runs/bench_scaling.json  # CPU check

For each N in ``--devices`` (default: 1, 2, 4, ... and the local device count), over a 1-D
mesh of the first N local devices (``sharding.data_mesh``), with the work per device fixed
(weak scaling):

  env    MJX rollout of the hand (``rollout.mjx_rollout``, episodes split over the mesh):
         ``--per_device_batch`` episodes per device, ``--episode_length`` control steps of the grasp
         policy's actions; physics steps/s = episodes x control steps x substeps / time, as
         in ``bench_env`` (``--shapes``: its ``all`` union model or the ``box``-only one).
         One compile, then the best of ``--repeats`` runs.
  train  ``train.make_sharded_train_step`` for ``--preset`` on random data (as
         ``bench_train``): ``--per_device_train_batch`` sequences of ``--T`` steps per
         device; ``.lower().compile()`` time, ``--warmup`` untimed steps, then the best of
         ``--repeats`` runs of ``--train_steps`` steps; sequences/s = batch x steps/s.

Scaling efficiency = throughput(N) / (N x throughput(1)); 1.0 is linear. The JSON is
rewritten after every row.
"""

from __future__ import annotations

import os

from absl import flags

from experiments import bench_common, cli
from preco_jax import benchmarking

_DEVICES = flags.DEFINE_list("devices", None, "Device counts N (default: 1, 2, 4, ... and all).")
_BENCHES = flags.DEFINE_list("benchmarks", ["env", "train"], "Which to run: env, train.")
_PER_DEVICE = flags.DEFINE_integer(
    "per_device_batch", 1024, "MJX episodes per device.", lower_bound=1
)
_STEPS = flags.DEFINE_integer("episode_length", 50, "Control steps per MJX rollout.", lower_bound=1)
_SHAPES = flags.DEFINE_enum("shapes", "all", ["all", "box"], "MJX model: 3-geom union or box only.")
_PRESET = flags.DEFINE_string("preset", "passive", "PreCo preset (preco_jax.config).")
_PER_DEVICE_TRAIN = flags.DEFINE_integer(
    "per_device_train_batch", 16, "Train sequences per device.", lower_bound=1
)
_T = flags.DEFINE_integer("T", 150, "Train sequence length.", lower_bound=2)
_TRAIN_STEPS = flags.DEFINE_integer("train_steps", 20, "Train steps per timed run.", lower_bound=1)
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed train steps after compiling.", lower_bound=0)
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed runs (best is reported).", lower_bound=1)
_OUT = flags.DEFINE_string("out", None, "Write the results as JSON here.")


def _device_counts(available: int) -> list[int]:
    if _DEVICES.value is None:
        counts = [n for n in (2**i for i in range(12)) if n < available] + [available]
    else:
        counts = sorted({int(n) for n in _DEVICES.value})
        skipped = [n for n in counts if n > available]
        if skipped:
            bench_common.log(f"skipping --devices {skipped}: only {available} local devices")
        counts = [n for n in counts if n <= available]
    if not counts or counts[0] < 1:
        raise cli.UsageError(f"--devices must name counts in 1..{available}")
    return counts


def _env_row(mesh, n: int) -> dict:
    """Physics steps/s of one sharded MJX rollout of ``n x per_device_batch`` episodes."""
    import functools

    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    import envs
    from preco_jax import sharding
    from preco_jax.collection import collect, policies, rollout

    classes = {"all": (0, 1, 2), "box": (0,)}[_SHAPES.value]
    env = envs.make("mpl_hand", shape_classes=classes)
    b, steps = n * _PER_DEVICE.value, _STEPS.value
    policy = policies.make_policy("grasp", env, steps + 1)
    targets, acts = collect.draw_episodes(env, policy, 0, 0, b, steps + 1)
    batch = NamedSharding(mesh, P(sharding.AXIS))
    rollout = jax.jit(
        functools.partial(rollout.mjx_rollout, env), in_shardings=batch, out_shardings=batch
    )
    targets, acts = sharding.shard_batch((targets, acts), mesh)
    t = benchmarking.time_calls(lambda: rollout(targets, acts), _REPEATS.value)
    compile_s = t.first_s  # the first call compiles
    physics = b * steps * env.config.substeps / t.best_s
    return {
        "bench": "env",
        "shapes": _SHAPES.value,
        "global_batch": b,
        "compile_s": compile_s,
        "throughput": physics,
        "unit": "physics_steps_per_s",
        "control_steps_per_s": physics / env.config.substeps,
    }


def _train_row(mesh, n: int) -> dict:
    """Sequences/s of the sharded train step at ``n x per_device_train_batch`` sequences."""
    import numpy as np

    from preco_jax import sharding
    from preco_jax.model.preco import compute_normalizer, make_preco
    from preco_jax.training import train

    b = n * _PER_DEVICE_TRAIN.value
    preco = make_preco(bench_common.preset(_PRESET.value, batch_size=b))
    config = preco.config
    rng = np.random.default_rng(0)
    xs = rng.standard_normal((b, _T.value, config.observation_size)).astype(np.float32)
    us = rng.uniform(-1, 1, (b, _T.value, config.action_size)).astype(np.float32)
    state = train.init_state(preco, 0, compute_normalizer(xs, us))
    state = sharding.replicate(state, mesh)
    xs, us = sharding.shard_batch((xs, us), mesh)
    step, compile_s = benchmarking.compile_timed(
        train.make_sharded_train_step(preco, mesh), state, xs, us
    )
    sps, state, out = bench_common.time_train_steps(
        step, state, xs, us, _WARMUP.value, _REPEATS.value, _TRAIN_STEPS.value
    )
    return {
        "bench": "train",
        "preset": _PRESET.value,
        "T": _T.value,
        "global_batch": b,
        "compile_s": compile_s,
        "throughput": b * sps,
        "unit": "sequences_per_s",
        "steps_per_s": sps,
        "final_loss": float(out["loss"]),
    }


def main(argv):
    del argv
    import jax

    from preco_jax import sharding

    local = jax.local_devices()
    counts = _device_counts(len(local))
    kind = local[0].device_kind
    bench_common.log(
        f"device: {len(local)} x {kind} ({jax.default_backend()}), jax {jax.__version__}, "
        f"host cores {os.cpu_count()}; N = {counts}",
        flush=True,
    )
    result = {
        "device": kind,
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "local_devices": len(local),
        "per_device_batch": _PER_DEVICE.value,
        "steps": _STEPS.value,
        "per_device_train_batch": _PER_DEVICE_TRAIN.value,
        "train_steps": _TRAIN_STEPS.value,
        "repeats": _REPEATS.value,
        "rows": [],
    }
    benches = {"env": _env_row, "train": _train_row}
    for name in _BENCHES.value:
        if name not in benches:
            raise cli.UsageError(f"--benchmarks: unknown {name!r}; expected env, train")
    one = {}  # bench -> throughput on 1 device
    for n in counts:
        mesh = sharding.data_mesh(local[:n])
        for name in _BENCHES.value:
            row = {"devices": n, **benches[name](mesh, n)}
            if n == 1:
                one[name] = row["throughput"]
            row["efficiency"] = row["throughput"] / (n * one[name]) if name in one else None
            result["rows"].append(row)
            bench_common.log(row, flush=True)
            bench_common.write_json(_OUT.value, result)
    bench_common.log(f"\n{len(local)} x {kind}")
    bench_common.log(
        benchmarking.markdown_table(
            result["rows"],
            [
                ("bench", "bench"),
                ("devices", "devices"),
                ("global_batch", "global batch"),
                ("compile_s", "compile s"),
                ("throughput", "throughput"),
                ("unit", "unit"),
                ("efficiency", "efficiency"),
            ],
        )
    )
    cli.emit_json(result, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
