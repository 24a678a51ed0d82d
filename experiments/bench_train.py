"""Benchmark (not a test): PreCo train steps/s, vectorised overshooting vs a naive per-start loop.

    python -m experiments.bench_train --out=runs/bench_train.json
    python -m experiments.bench_train --batch=2 --T=40 --steps=5   # quick CPU check; JSON on stdout

One train step = overshooting loss (paper Section 4, K = ``num_overshoot_steps``) -> grads ->
global-norm clip -> Adam, on a batch of ``--batch`` episodes of ``--T`` steps, for the
``--preset`` model (default ``passive``: 132 sensors, 13 actions, K = 30, 466,712 parameters).
Both variants compute the same loss: mean NLL over every valid (start s, horizon k) pair plus
the x_0 prior term.

  vectorised  ``preco_jax.training.train.make_train_step``: filter once, then all T starts at once
              (``vmap`` over starts of one ``lax.scan`` over the K horizons), padded and
              masked; each horizon step ``jax.checkpoint``ed if the preset's ``remat``.
  naive       what one would write first: filter once, then a Python ``for`` loop over the
              starts s = 0..T-2, each running its own ``preco.rollout`` (a ``lax.scan``) of
              min(K, T-1-s) steps and scoring it with a ``vmap``ped ``log_prob``; no padding,
              no remat. The whole step is one ``jax.jit``, so the loop is unrolled at trace
              time into T-1 separate scans. (Per-start jitted calls would be the other naive
              choice, but a gradient through the shared filter then needs a hand-written VJP
              per start; nobody writes that first.) Compile time grows with T: ``--naive_T``
              caps its episode length, and the vectorised variant is then timed at that T too,
              so the speedup always compares equal work.

Before timing, both losses and gradients are compared at matmul precision ``highest`` on the
same parameters and batch (``--check``). Timing: ``.lower().compile()`` time is reported
separately; then ``--warmup`` untimed steps and ``--repeats`` timed runs of ``--steps`` steps
(each run synchronised once at its end); the best run gives steps/s, sequences/s = batch x
steps/s. Random data (standard normal sensors, uniform actions; the normaliser fitted to it).
"""

from __future__ import annotations

import dataclasses
import os
import time

from absl import flags

from experiments import bench_common, cli

_PRESET = flags.DEFINE_string("preset", "passive", "Model preset (preco_jax.config).")
_BATCH = flags.DEFINE_integer("batch", 16, "Episodes per train step.", lower_bound=1)
_T = flags.DEFINE_integer("T", 150, "Episode length (150 = one 3 s grasp at 50 Hz).", lower_bound=2)
_K = flags.DEFINE_integer("K", None, "Overshooting horizon; default: the preset's (30).")
_NAIVE_T = flags.DEFINE_integer("naive_T", None, "Cap on T for the naive variant (compile time).")
_REMAT = flags.DEFINE_bool("remat", None, "Vectorised variant's remat; default: the preset's.")
_UNROLL = flags.DEFINE_integer("scan_unroll", None, "PreCo scans' unroll; default: the preset's.")
_VARIANTS = flags.DEFINE_list("variants", ["vectorised", "naive"], "vectorised, naive.")
_STEPS = flags.DEFINE_integer("steps", 20, "Train steps per timed run.", lower_bound=1)
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed runs (best is reported).", lower_bound=1)
_WARMUP = flags.DEFINE_integer("warmup", 2, "Untimed steps after compiling.", lower_bound=0)
_CHECK = flags.DEFINE_bool("check", True, "Compare losses and gradients before timing.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of weights and data.")
_OUT = flags.DEFINE_string("out", None, "Write the results as JSON here.")


def _make_step(loss_fn, optimizer):
    """The same step as ``preco_jax.training.train.make_train_step``, around another loss."""
    import jax
    import optax

    def step_fn(state, xs, us):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, xs, us)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        out = {"loss": loss, "grad_norm": optax.tree.norm(grads), **metrics}
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), out

    donate = () if jax.default_backend() == "cpu" else (0,)
    return jax.jit(step_fn, donate_argnums=donate)


def _check(config, params, xs, us, naive_loss, vec_loss):
    """Loss, per-horizon NLL and gradient agreement at highest matmul precision."""
    import jax
    import numpy as np

    with jax.default_matmul_precision("highest"):
        t0 = time.perf_counter()
        (l_v, m_v), g_v = jax.jit(jax.value_and_grad(vec_loss, has_aux=True))(params, xs, us)
        (l_n, m_n), g_n = jax.jit(jax.value_and_grad(naive_loss, has_aux=True))(params, xs, us)
        secs = time.perf_counter() - t0
    leaves_v, leaves_n = jax.tree.leaves(g_v), jax.tree.leaves(g_n)
    num = sum(
        float(np.sum((np.asarray(a) - np.asarray(b)) ** 2))
        for a, b in zip(leaves_v, leaves_n, strict=True)
    )
    den = sum(float(np.sum(np.asarray(a) ** 2)) for a in leaves_v)
    h_v, h_n = np.asarray(m_v["nll_per_horizon"]), np.asarray(m_n["nll_per_horizon"])
    ok = np.isfinite(h_v)
    out = {
        "loss_vectorised": float(l_v),
        "loss_naive": float(l_n),
        "loss_rel_diff": abs(float(l_v) - float(l_n)) / max(abs(float(l_v)), 1e-12),
        "nll_per_horizon_max_abs_diff": float(np.max(np.abs(h_v[ok] - h_n[ok]))),
        "grad_rel_diff": float(np.sqrt(num / max(den, 1e-30))),
        "seconds": secs,
    }
    out["passed"] = bool(
        out["loss_rel_diff"] < 1e-4
        and out["nll_per_horizon_max_abs_diff"] < 1e-3
        and out["grad_rel_diff"] < 1e-3
    )
    return out


def _time(step, state, xs, us):

    t0 = time.perf_counter()
    compiled = step.lower(state, xs, us).compile()
    compile_s = time.perf_counter() - t0
    sps, _, out = bench_common.time_train_steps(
        compiled, state, xs, us, _WARMUP.value, _REPEATS.value, _STEPS.value
    )
    return compile_s, sps, float(out["loss"])


def main(argv):
    del argv
    import jax
    import jax.numpy as jnp
    import numpy as np

    from preco_jax.model.overshoot import make_overshoot, naive_overshoot_loss
    from preco_jax.model.preco import compute_normalizer, make_preco
    from preco_jax.training.train import TrainState, make_optimizer, make_train_step

    overrides = {"batch_size": _BATCH.value}
    if _K.value is not None:
        overrides["num_overshoot_steps"] = _K.value
    if _REMAT.value is not None:
        overrides["remat"] = _REMAT.value
    if _UNROLL.value is not None:
        overrides["scan_unroll"] = _UNROLL.value
    config = bench_common.preset(_PRESET.value, **overrides)
    k, b, t = config.num_overshoot_steps, config.batch_size, _T.value
    t_naive = min(t, _NAIVE_T.value or t)
    dev = jax.devices()[0]
    bench_common.log(
        f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}, host cores {os.cpu_count()}"
    )
    bench_common.log(f"preset {_PRESET.value}: B={b} T={t} (naive T={t_naive}) K={k} D={config.observation_size} "
          f"A={config.action_size} remat={config.remat} scan_unroll={config.scan_unroll}", flush=True)  # fmt: skip

    rng = np.random.default_rng(_SEED.value)
    xs_all = rng.standard_normal((b, t, config.observation_size)).astype(np.float32)
    us_all = rng.uniform(-1, 1, (b, t, config.action_size)).astype(np.float32)
    preco = make_preco(config)
    params = jax.jit(preco.init)(
        jax.random.PRNGKey(_SEED.value), compute_normalizer(xs_all, us_all)
    )
    n_params = sum(int(np.size(x)) for x in jax.tree.leaves(params["net"]))
    optimizer = make_optimizer(config)

    def fresh_state():
        p = jax.tree.map(jnp.array, params)  # a copy: donation must not eat the shared params
        return TrainState(params=p, opt_state=optimizer.init(p), step=jnp.asarray(0, jnp.int32),
                          rng=jax.random.PRNGKey(0), epoch=jnp.asarray(0, jnp.int32),
                          position=jnp.asarray(0, jnp.int32))  # fmt: skip

    naive_preco = make_preco(dataclasses.replace(config, remat=False))
    naive_loss = naive_overshoot_loss(naive_preco, k)
    result = {"device": dev.device_kind, "backend": jax.default_backend(), "jax": jax.__version__,
              "preset": _PRESET.value, "batch": b, "T": t, "naive_T": t_naive, "K": k,
              "remat_vectorised": config.remat, "scan_unroll": config.scan_unroll, "num_params": n_params, "steps_per_run": _STEPS.value,
              "repeats": _REPEATS.value, "rows": []}  # fmt: skip
    if _CHECK.value and "naive" in _VARIANTS.value:
        xs, us = jnp.asarray(xs_all[:, :t_naive]), jnp.asarray(us_all[:, :t_naive])
        vec_loss = make_overshoot(preco).loss
        result["check"] = _check(config, params, xs, us, naive_loss, vec_loss)
        c = result["check"]
        bench_common.log(f"check (T={t_naive}, highest precision): loss vectorised {c['loss_vectorised']:.6f} naive "
              f"{c['loss_naive']:.6f} (rel diff {c['loss_rel_diff']:.1e}); per-horizon max |diff| "
              f"{c['nll_per_horizon_max_abs_diff']:.1e}; grad rel diff {c['grad_rel_diff']:.1e}; "
              f"{'PASSED' if c['passed'] else 'FAILED'} ({c['seconds']:.1f} s incl. compiles)", flush=True)  # fmt: skip
        if not c["passed"]:
            raise ValueError("naive and vectorised losses disagree; not timing")

    jobs = []
    if "vectorised" in _VARIANTS.value:
        jobs.append(("vectorised", t, make_train_step(preco)))
        if t_naive < t and "naive" in _VARIANTS.value:
            jobs.append(("vectorised", t_naive, make_train_step(preco)))
    if "naive" in _VARIANTS.value:
        jobs.append(("naive", t_naive, _make_step(naive_loss, optimizer)))
    for variant, tt, step in jobs:
        xs, us = jnp.asarray(xs_all[:, :tt]), jnp.asarray(us_all[:, :tt])
        compile_s, sps, loss = _time(step, fresh_state(), xs, us)
        row = {"variant": variant, "T": tt, "compile_s": compile_s, "steps_per_s": sps,
               "sequences_per_s": b * sps, "ms_per_step": 1e3 / sps, "final_loss": loss}  # fmt: skip
        result["rows"].append(row)
        bench_common.log(row, flush=True)
        bench_common.write_json(_OUT.value, result)

    rows = {(r["variant"], r["T"]): r for r in result["rows"]}
    if ("naive", t_naive) in rows and ("vectorised", t_naive) in rows:
        result["speedup"] = (
            rows[("vectorised", t_naive)]["steps_per_s"] / rows[("naive", t_naive)]["steps_per_s"]
        )
        result["speedup_at_T"] = t_naive
    bench_common.log(f"\n{dev.device_kind}, preset {_PRESET.value}, B={b}, K={k}")
    bench_common.log("| variant | T | compile s | ms/step | train steps/s | sequences/s |")
    bench_common.log("|---|---|---|---|---|---|")
    for r in result["rows"]:
        bench_common.log(f"| {r['variant']} | {r['T']} | {r['compile_s']:.1f} | {r['ms_per_step']:.1f} | "
              f"{r['steps_per_s']:.2f} | {r['sequences_per_s']:.1f} |")  # fmt: skip
    if "speedup" in result:
        bench_common.log(f"speedup vectorised / naive at T={t_naive}: {result['speedup']:.2f}x")
    cli.emit_json(result, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
