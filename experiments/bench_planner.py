"""Benchmark: MPC replan latency and throughput, JAX planner vs the same planner in PyTorch.

One replan = ``iterations`` projected-Adam steps (rollout over the horizon, max Renyi-2
entropy cost over all sensors, backward, Adam, projection) plus the final rollout, then the
warm-start shift, for a batch of independent environments. The model is the PreCo model of
the ``active`` preset (paper Appendix D: control embedding depth 1 / 128 / 128, predictor
LSTM of 128 units so S = 256, decoder heads depth 1 / 128, 132 sensors, 2 components),
randomly initialised. The PyTorch variants run the identical network (the JAX weights are
copied over) and the identical algorithm; before timing, the script checks that both give
the same rollout and objective.

    python -m experiments.bench_planner --out=runs/bench_planner.json

Progress goes to stderr; the JSON result to ``--out`` or, without it, alone on stdout.

Columns: ms per replan (median over ``--repeats``), replans/s (= batch / time: each env gets
one new plan), env-steps planned/s (= batch * horizon / time) and model steps/s (= batch *
horizon * (iterations + 1) / time: predictor + decoder evaluations, each of the first
``iterations`` also backpropagated). PyTorch is optional and used only here; without it the
torch variants are skipped with a message. Matmul precision is set alike on both sides
(``--precision``: tf32 or highest).

Variants: ``jax`` (jit of vmap of ``planner.plan`` + ``shift``, state donated);
``torch_eager``; ``torch_compile`` (torch.compile of the per-step cell and of the projection,
Python loop over time, backward through the compiled graphs, fused Adam on CUDA);
``torch_compile_rollout`` (torch.compile of the whole unrolled horizon; compile time grows
with the horizon, not in the default list). ``first_call_s`` includes compilation.
"""

from __future__ import annotations

import os
import statistics

# JAX and PyTorch share the GPU here: let JAX allocate on demand instead of taking 75% upfront.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import flags  # noqa: E402

from experiments import bench_common, cli  # noqa: E402
from preco_jax.config import get_preset  # noqa: E402
from preco_jax.control import objectives, torch_port  # noqa: E402
from preco_jax.control.planner import PlannerConfig, make_planner  # noqa: E402
from preco_jax.model.preco import make_preco  # noqa: E402

_BATCHES = flags.DEFINE_list("batches", ["1", "64", "1024"], "Batch sizes (environments).")
_HORIZON = flags.DEFINE_integer("horizon", 100, "Planning horizon T.")
_ITERATIONS = flags.DEFINE_integer("iterations", 20, "Adam iterations per replan.")
_LR = flags.DEFINE_float("learning_rate", 0.1, "Planner Adam learning rate.")
_REPEATS = flags.DEFINE_integer("repeats", 10, "Timed replans per variant and batch.")
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed replans first (compilation).")
_VARIANTS = flags.DEFINE_list(
    "variants",
    ["jax", "torch_eager", "torch_compile"],
    "Which implementations to time: jax, torch_eager, torch_compile, torch_compile_rollout.",
)
_PRECISION = flags.DEFINE_enum("precision", "tf32", ["tf32", "highest"], "f32 matmul precision.")
_COMPILE_MODE = flags.DEFINE_string("torch_compile_mode", "default", "torch.compile mode.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed for weights and start states.")
_OUT = flags.DEFINE_string("out", None, "Write the results table as JSON here.")


def planner_config(horizon):
    return PlannerConfig(
        horizon=horizon, action_size=13, iterations=_ITERATIONS.value, learning_rate=_LR.value
    )


def _row(variant, batch, times, compile_s, horizon, iterations):
    t = statistics.median(times)
    return {
        "variant": variant,
        "batch": batch,
        "ms_per_replan": 1e3 * t,
        "ms_min": 1e3 * min(times),
        "replans_per_s": batch / t,
        "env_steps_planned_per_s": batch * horizon / t,
        "model_steps_per_s": batch * horizon * (iterations + 1) / t,
        "first_call_s": compile_s,
    }


def _time_calls(call, warmup, repeats, sync):
    from preco_jax import benchmarking

    t = benchmarking.time_calls(call, repeats, max(warmup, 1), sync=lambda _: sync())
    return list(t.times_s), t.first_s


def _jax_setup(config):
    model = make_preco(get_preset("active"))
    cost = objectives.make_max_entropy(model.decode)
    planner = make_planner(config, model.predict, cost)
    params = model.init(jax.random.key(_SEED.value))

    def replan(params, states, h):
        states, result = planner.plan_batch(params, states, h)
        return jax.vmap(planner.shift)(states, result.controls[:, 0]), result

    return model, planner, params, jax.jit(replan, donate_argnums=1), cost


def _start_states(batch, seed):
    rng = np.random.default_rng(seed + batch)
    h = (0.3 * rng.standard_normal((batch, 256))).astype(np.float32)
    u_prev = rng.uniform(-0.5, 0.5, (batch, 13)).astype(np.float32)
    return h, u_prev


def _bench_jax(setup, batch, horizon, iterations):
    _, planner, params, replan, _ = setup
    h, u_prev = _start_states(batch, _SEED.value)
    h = jnp.asarray(h)
    box = {"states": jax.vmap(planner.init)(jnp.asarray(u_prev))}

    def call():
        box["states"], box["result"] = replan(params, box["states"], h)

    def sync():
        jax.block_until_ready(box["result"].objective)

    times, first = _time_calls(call, _WARMUP.value, _REPEATS.value, sync)
    return _row("jax", batch, times, first, horizon, iterations)


def _torch_setup(jax_setup):
    try:
        import torch
    except ImportError:
        bench_common.log("PyTorch is not installed: skipping the torch variants.")
        return None
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.set_float32_matmul_precision("high" if _PRECISION.value == "tf32" else "highest")
    model, planner, params, _, _ = jax_setup
    port = torch_port.port_preco(torch, params, model.config, device)
    return torch, device, port


def _crosscheck(jax_setup, torch_setup, horizon):
    """Max differences JAX vs torch: rollout states, and the planner's objective curve."""
    model, planner, params, _, cost = jax_setup
    torch, device, (predict, _, step_cost) = torch_setup
    h, u_prev = _start_states(2, _SEED.value + 1)
    rng = np.random.default_rng(_SEED.value)
    u = rng.uniform(-1, 1, (2, horizon, 13)).astype(np.float32)
    hs_jax = jax.vmap(model.rollout, in_axes=(None, 0, 0))(params, jnp.asarray(h), jnp.asarray(u))
    with torch.no_grad():
        th = torch.as_tensor(h, device=device)
        states = []
        for step in range(horizon):
            th = predict(th, torch.as_tensor(u[:, step], device=device))
            states.append(th)
        hs_torch = torch.stack(states, 1).cpu().numpy()
    states0 = jax.vmap(planner.init)(jnp.asarray(u_prev))
    _, res = jax.jit(planner.plan_batch)(params, states0, jnp.asarray(h))
    plan = torch_port.make_plan(torch, step_cost, planner_config(horizon), device, "torch_eager")
    init = torch.as_tensor(np.array(states0.controls), device=device)
    _, obj_t = plan(torch.as_tensor(h, device=device), init, torch.as_tensor(u_prev, device=device))
    obj_j, obj_t = np.asarray(res.objective).T, obj_t.cpu().numpy()
    rel = np.abs(obj_j - obj_t) / np.abs(obj_j)
    out = {
        "rollout_max_abs_diff": float(np.abs(np.asarray(hs_jax) - hs_torch).max()),
        "objective0_max_rel_diff": float(rel[0].max()),
        "objective_final_max_rel_diff": float(rel[-1].max()),
    }
    tol = 2e-2 if _PRECISION.value == "tf32" else 1e-4
    if out["rollout_max_abs_diff"] > tol or out["objective0_max_rel_diff"] > tol:
        raise RuntimeError(f"torch port disagrees with the JAX model: {out}")
    return out


def _bench_torch(torch_setup, variant, batch, horizon, iterations):
    torch, device, (_, _, step_cost) = torch_setup
    config = planner_config(horizon)
    plan = torch_port.make_plan(torch, step_cost, config, device, variant, _COMPILE_MODE.value)
    h, u_prev = _start_states(batch, _SEED.value)
    h = torch.as_tensor(h, device=device)
    u_prev = torch.as_tensor(u_prev, device=device)
    box = {"u": u_prev[:, None, :].expand(batch, horizon, 13).contiguous(), "u_prev": u_prev}

    def call():
        controls, box["objective"] = plan(h, box["u"], box["u_prev"])
        box["u"] = torch.cat([controls[:, 1:], controls[:, -1:]], dim=1)  # warm start
        box["u_prev"] = controls[:, 0].contiguous()

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    times, first = _time_calls(call, _WARMUP.value, _REPEATS.value, sync)
    return _row(variant, batch, times, first, horizon, iterations)


def main(argv):
    del argv
    if _PRECISION.value == "highest":
        jax.config.update("jax_default_matmul_precision", "highest")
    horizon, iterations = _HORIZON.value, _ITERATIONS.value
    batches = [int(b) for b in _BATCHES.value]
    jax_setup = _jax_setup(planner_config(horizon))
    torch_setup = None
    if any(v.startswith("torch") for v in _VARIANTS.value):
        torch_setup = _torch_setup(jax_setup)
    info = {
        "jax_device": str(jax.devices()[0].device_kind),
        "jax_version": jax.__version__,
        "horizon": horizon,
        "iterations": iterations,
        "action_size": 13,
        "state_size": 256,
        "sensors": 132,
        "precision": _PRECISION.value,
        "cpu_count": os.cpu_count(),
    }
    if torch_setup is not None:
        torch, device, _ = torch_setup
        info["torch_version"] = torch.__version__
        info["torch_device"] = torch.cuda.get_device_name() if device.type == "cuda" else "cpu"
        info["crosscheck"] = _crosscheck(jax_setup, torch_setup, horizon)
        bench_common.log("cross-check JAX vs torch:", info["crosscheck"])
    rows = []
    for variant in _VARIANTS.value:
        for batch in batches:
            if variant == "jax":
                row = _bench_jax(jax_setup, batch, horizon, iterations)
            elif torch_setup is None:
                continue
            else:
                row = _bench_torch(torch_setup, variant, batch, horizon, iterations)
            rows.append(row)
            bench_common.log(
                f"{row['variant']:>14} batch {batch:>5}: {row['ms_per_replan']:10.2f} ms/replan "
                f"{row['replans_per_s']:12.1f} replans/s {row['env_steps_planned_per_s']:14.0f} "
                f"env-steps planned/s  (first call {row['first_call_s']:.1f} s)",
                flush=True,
            )
    cli.emit_json({"info": info, "results": rows}, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
