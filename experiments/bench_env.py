"""Benchmark (not a test): MJX and C MuJoCo throughput of the MPL hand, same model, same actions.

  python -m experiments.bench_env --batches=1,64,1024,4096,8192 --episode_length=50 --out=runs/bench_env.json

MJX runs ``--episode_length`` control steps (x substeps physics steps) of the grasp policy's actions
under one jit-compiled ``lax.scan`` over a ``vmap`` batch; timing excludes compilation and
takes the best of ``--repeats``. C MuJoCo runs the same episodes through ``mujoco.rollout``
on all cores. ``--shape_sets`` also times a single-shape model (one target geom), which
measures what the three-geom union model costs.
"""

from __future__ import annotations

import os
import time

from absl import flags

from experiments import bench_common, cli
from preco_jax import benchmarking

_BATCHES = flags.DEFINE_list("batches", ["1", "64", "1024", "4096", "8192"], "MJX batch sizes.")
_STEPS = flags.DEFINE_integer("episode_length", 50, "Control steps per rollout.", lower_bound=1)
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed repeats (best is reported).", lower_bound=1)
_C_EPISODES = flags.DEFINE_integer(
    "c_episodes", 512, "Episodes for the C MuJoCo rollout.", lower_bound=1
)
_SHAPE_SETS = flags.DEFINE_list(
    "shape_sets", ["all", "box"], "Models to time: all = union of 3 target geoms, box = box only."
)
_SINGLE_SHAPE_BATCHES = flags.DEFINE_list(
    "single_shape_batches", ["8192"], "Batches for the single-shape model."
)
_OUT = flags.DEFINE_string("out", None, "Write the table as JSON here.")


_CLASSES = {"all": (0, 1, 2), "box": (0,), "cylinder": (1,), "ellipsoid": (2,)}


def main(argv):
    del argv
    batches = bench_common.positive_ints(_BATCHES.value, "batches")
    single_batches = bench_common.positive_ints(_SINGLE_SHAPE_BATCHES.value, "single_shape_batches")
    unknown = [s for s in _SHAPE_SETS.value if s not in _CLASSES]
    if unknown:
        raise cli.UsageError(f"--shape_sets: unknown {unknown}; choose from {', '.join(_CLASSES)}")
    import jax
    import numpy as np

    import envs
    from envs.mujoco_backend import MujocoBackend
    from preco_jax.collection import collect, policies, rollout

    device = jax.devices()[0]
    print(
        f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}, host cores {os.cpu_count()}"
    )
    rows = []
    for shape_set in _SHAPE_SETS.value:
        env = envs.make("mpl_hand", shape_classes=_CLASSES[shape_set])
        ncon = env.reset(jax.random.PRNGKey(0)).data._impl.ncon
        policy = policies.make_policy("grasp", env, _STEPS.value + 1)
        for b in batches if shape_set == "all" else single_batches:
            targets, acts = collect.draw_episodes(env, policy, 0, 0, b, _STEPS.value + 1)
            t = benchmarking.time_calls(
                lambda e=env, t=targets, a=acts: rollout.mjx_rollout_jit(e, t, a), _REPEATS.value
            )
            compile_s = t.first_s  # the first call compiles
            ctrl = b * _STEPS.value / t.best_s
            rows.append(
                {
                    "backend": "mjx",
                    "device": device.device_kind,
                    "shapes": shape_set,
                    "batch": b,
                    "contact_slots": int(ncon),
                    "compile_s": round(compile_s, 1),
                    "control_steps_per_s": ctrl,
                    "physics_steps_per_s": ctrl * env.config.substeps,
                }
            )
            print(rows[-1], flush=True)
            bench_common.write_json(_OUT.value, rows)
        if shape_set == "all":
            n = _C_EPISODES.value
            targets, acts = collect.draw_episodes(env, policy, 0, 0, n, _STEPS.value + 1)
            backend = MujocoBackend(env)
            reset = backend.reset(targets)  # per-episode model copies: not part of stepping
            backend.run(*reset, np.asarray(acts)[:, :3])  # warm the thread pool
            t0 = time.perf_counter()
            backend.run(*reset, np.asarray(acts))
            dt = time.perf_counter() - t0
            ctrl = n * _STEPS.value / dt
            rows.append(
                {
                    "backend": "mujoco-c",
                    "device": f"{backend.num_threads} CPU threads",
                    "shapes": shape_set,
                    "batch": n,
                    "contact_slots": None,
                    "compile_s": 0.0,
                    "control_steps_per_s": ctrl,
                    "physics_steps_per_s": ctrl * env.config.substeps,
                }
            )
            print(rows[-1], flush=True)
            bench_common.write_json(_OUT.value, rows)
    print(
        "\n"
        + benchmarking.markdown_table(
            rows,
            [
                ("backend", "backend"),
                ("device", "device"),
                ("shapes", "shapes"),
                ("batch", "batch"),
                ("contact_slots", "contact slots"),
                ("physics_steps_per_s", "physics steps/s"),
                ("control_steps_per_s", "control steps/s"),
            ],
        )
    )


if __name__ == "__main__":
    cli.run(main)
