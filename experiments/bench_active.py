"""Benchmark (not a test): planned control steps per second of the active loop.

  python -m experiments.bench_active --batches=256,1024,4096 --horizon=100 --iterations=20 \
      --out=runs/bench_active.json

For each actor batch B it times, after compiling, the best of ``--repeats`` calls of

  iteration  the whole compiled iteration of ``preco_jax/active/loop.py`` (AxEnt actors:
             B hands x T steps of MPC with the planner, plus the learner's M steps)
  actors     the AxEnt actors alone (MJX physics + planning)
  physics    CorNoise actors (MJX physics alone, no planning)
  learner    the learner's M steps alone

and reports env steps/s (B T / seconds; for ``iteration`` and ``actors`` these are planned
control steps/s) and the share of the iteration each part explains, which says what bounds
the loop. The model is the paper's ``active`` preset (128 units, K = 30); its weights are
the initial ones (speed does not depend on them) and the buffer holds zeros.
"""

from __future__ import annotations

from absl import flags

from experiments import bench_common, cli
from preco_jax import benchmarking

PARTS = ("iteration", "actors", "physics", "learner")
_BATCHES = flags.DEFINE_list("batches", ["256", "1024", "4096"], "actor batch sizes B")
_PARTS = flags.DEFINE_list("parts", list(PARTS), f"what to time, of {', '.join(PARTS)}")
_T = flags.DEFINE_integer("episode_length", 50, "control steps per episode T", lower_bound=2)
_HORIZON = flags.DEFINE_integer("horizon", 100, "planning horizon (paper: 100)", lower_bound=1)
_ITERS = flags.DEFINE_integer(
    "iterations", 20, "Adam iterations per solve (paper: 20)", lower_bound=0
)
_LEARNER = flags.DEFINE_integer("learner_steps", 50, "learner steps M per iteration", lower_bound=1)
_REPEATS = flags.DEFINE_integer("repeats", 2, "timed repeats (best is reported)", lower_bound=1)
_CLASSES = flags.DEFINE_list("shape_classes", ["0", "1", "2"], "target classes of the hands")
_OUT = flags.DEFINE_string("out", None, "write the table as JSON here (after every row)")


def main(argv) -> None:
    del argv
    batches = bench_common.positive_ints(_BATCHES.value, "batches")
    if not _CLASSES.value or set(_CLASSES.value) - {"0", "1", "2"}:
        raise cli.UsageError(
            f"--shape_classes={','.join(_CLASSES.value)}: expected a subset of 0,1,2"
        )
    classes = tuple(int(c) for c in _CLASSES.value)
    bad = [p for p in _PARTS.value if p not in PARTS]
    if bad:
        raise cli.UsageError(f"--parts: unknown {', '.join(bad)}; choose from {', '.join(PARTS)}")
    import dataclasses

    import jax
    import jax.numpy as jnp

    from preco_jax import sharding
    from preco_jax.active.actors import ActorConfig, make_actors
    from preco_jax.active.buffer import Episodes, make_buffer
    from preco_jax.active.learner import make_learner
    from preco_jax.active.loop import ActiveConfig, ActiveState, make_program
    from preco_jax.control.planner import PlannerConfig
    from preco_jax.model.preco import make_preco

    model_cfg = bench_common.preset("active")
    device = jax.devices()[0]
    mesh = sharding.data_mesh(jax.devices()[:1])
    rows = {"device": device.device_kind, "backend": jax.default_backend(), "rows": []}
    t = _T.value
    for b in batches:
        actors_cfg = ActorConfig(
            strategy="axent",
            num_actors=b,
            episodes_per_actor=1,
            episode_length=t,
            planner=PlannerConfig(horizon=_HORIZON.value, iterations=_ITERS.value),
        )
        try:
            config = ActiveConfig(
                model=model_cfg,
                actors=actors_cfg,
                learner_steps=_LEARNER.value,
                num_iterations=1,
                buffer_capacity=2 * b,
                window=t,
                shape_classes=classes,
            )
        except ValueError as e:
            raise cli.UsageError(str(e)) from None
        env = config.make_env()
        prog = make_program(env, config, mesh)
        model = make_preco(model_cfg)
        buffer = make_buffer(config.buffer_config())
        learner = make_learner(model, buffer, config.learner_steps, mesh)
        params = model.init(jax.random.PRNGKey(0))
        zeros = Episodes(
            jnp.zeros((b, 1, t, model_cfg.observation_size)),
            jnp.zeros((b, 1, t, model_cfg.action_size)),
        )
        buf = jax.jit(buffer.add)(buffer.init(), zeros)
        state = ActiveState(
            learner=learner.init(params),
            buffer=buf,
            rng=jax.random.PRNGKey(1),
            iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
        )
        row = {
            "batch": b,
            "episode_length": t,
            "horizon": _HORIZON.value,
            "iterations": _ITERS.value,
            "learner_steps": _LEARNER.value,
        }
        fns = {
            "iteration": (prog.iteration, (state,)),
            "actors": (
                jax.jit(make_actors(env, model, actors_cfg).collect),
                (params, jax.random.PRNGKey(2)),
            ),
            "physics": (
                jax.jit(
                    make_actors(
                        env, model, dataclasses.replace(actors_cfg, strategy="cornoise")
                    ).collect
                ),
                (params, jax.random.PRNGKey(2)),
            ),
            "learner": (jax.jit(learner.learn), (state.learner, buf, jax.random.PRNGKey(3))),
        }
        for part in _PARTS.value:
            fn, args = fns[part]
            if part == "iteration":  # donates its state on a GPU: time copies

                def fn(s, _f=prog.iteration):  # noqa: E306
                    return _f(jax.tree.map(jnp.copy, s))

                fn = jax.jit(fn)
            compiled, row[f"{part}_compile_s"] = benchmarking.compile_timed(fn, *args)
            secs = benchmarking.time_calls(lambda c=compiled, a=args: c(*a), _REPEATS.value).best_s
            row[f"{part}_s"] = secs
            if part != "learner":
                row[f"{part}_env_steps_per_s"] = b * t / secs
            bench_common.log(
                f"B={b} {part}: {secs:.3f} s per call (compile {row[f'{part}_compile_s']:.1f} s)"
                + (f", {b * t / secs:,.0f} env steps/s" if part != "learner" else "")
            )
        if "iteration_s" in row:
            for part in ("actors", "physics", "learner"):
                if f"{part}_s" in row:
                    row[f"{part}_share_of_iteration"] = row[f"{part}_s"] / row["iteration_s"]
        row.update(benchmarking.device_memory_mib(device))
        rows["rows"].append(row)
        bench_common.write_json(_OUT.value, rows)
    cli.emit_json(rows, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
