"""Benchmark (not a test): PreCo train steps/s: a naive per-start loop, one jitted step per
host call, and S seeds x N steps per call with the data on the device.

    python -m experiments.bench_train --out=runs/bench_train.json
    python -m experiments.bench_train --preset=tiny --T=40 --timed_steps=5 --steps_per_call=5 --num_episodes=32
        # every variant on CPU in a few minutes; JSON on stdout

One train step = overshooting loss (paper Section 4, K = ``num_overshoot_steps``) -> grads ->
global-norm clip -> Adam, on a batch of B episodes of ``--T`` steps, for the ``--preset``
model (default ``passive``: 132 sensors, 13 actions, K = 30, 466,712 parameters). Every
variant computes the same loss: mean NLL over every valid (start s, horizon k) pair plus the
x_0 prior term; with ``--overshoot_starts=M`` all but naive roll out from M drawn starts per
episode instead, an unbiased estimate of it (``config.overshoot_starts``, a deviation). Sweeps: each B of ``--batches``, each unroll of ``--scan_unroll`` (the PreCo
scans' ``unroll``; default the preset's) and, for the chunked variants, each S of
``--num_seeds``.

  naive        S = 1, one step per host call, the batch passed from the host each call: what
               one would write first: filter once, then a Python ``for`` loop over the starts
               s = 0..T-2, each running its own ``preco.rollout`` (a ``lax.scan``) of
               min(K, T-1-s) steps and scoring it with a ``vmap``ped ``log_prob``; no padding,
               no remat. The whole step is one ``jax.jit``, so the loop is unrolled at trace
               time into T-1 separate scans. (Per-start jitted calls would be the other naive
               choice, but a gradient through the shared filter then needs a hand-written VJP
               per start; nobody writes that first.) Compile time grows with T: ``--naive_T``
               caps its episode length, and the vectorised variant is then timed at that T too,
               so the speedup always compares equal work.
  vectorised   S = 1, one step per host call, the batch passed from the host each call:
               ``program.make_train_step``: filter once, then all T starts at once (``vmap``
               over starts of one ``lax.scan`` over the K horizons), padded and masked; each
               horizon step ``jax.checkpoint``ed if the preset's ``remat``.
  chunked      ``program.make_chunk(seed_batching="vmap")``: the vectorised step ``vmap``ped
               over S seeds and ``lax.scan``ned over ``--steps_per_call`` steps in one jitted
               call; ``--num_episodes`` random episodes of length T resident on the device, one
               dataset shared by all seeds, each seed drawing its batches there from its own
               key (epochs of a seeded shuffle). On a mesh of one device (``jax.devices()[:1]``;
               multi-device scaling is ``bench_scaling``'s).
  chunked_map  the same with ``seed_batching="map"``: the S seeds one after another inside
               the call (``lax.map``), for comparison with ``vmap``.

Before timing, naive and vectorised losses and gradients are compared at matmul precision
``highest`` on the same parameters and batch (``--check``; at the first batch and unroll).
Timing: trace + ``.lower().compile()`` time is reported separately (compile s). naive and
vectorised: ``--warmup`` untimed steps, then ``--repeats`` timed runs of ``--timed_steps`` steps
(each synchronised once at its end), the best run kept. chunked: ``--warmup`` untimed calls,
then ``--repeats`` calls timed together (one synchronisation at the end). A fresh state per
row; the returned state is fed back each call (it is donated on GPU).

Table (stderr) and JSON ``rows``, one per measurement:
  steps/s       train steps per second of each seed (of the S-seed program);
                ms/step = 1000 / steps/s
  seed-steps/s  steps/s x S: the throughput in single-seed steps; sequences/s (JSON only) =
                B x seed-steps/s
  peak MiB      ``memory_stats()["peak_bytes_in_use"]`` of the device after the row: the
                process's peak so far, *cumulative* (never reset), so a row shows its own need
                only where it raised the peak; the JSON also has ``in_use_mib`` (held at the
                end of the row, its state and data still alive). ``n/a``/``null`` on CPU.
  program MiB   XLA's estimate for the row's compiled program (``memory_analysis()``:
                arguments + outputs + temporaries - donated), per row, also on CPU.
Summary lines (JSON ``speedups``, ``seed_ratios``): vectorised / naive steps/s at equal T,
and chunked seed-steps/s over vectorised (S = 1) seed-steps/s at the same B, unroll and T.
Random data (standard normal sensors, uniform actions; the normaliser fitted to it).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os

from absl import flags

from experiments import bench_common, cli
from preco_jax import benchmarking

VARIANTS = ("naive", "vectorised", "chunked", "chunked_map")
_SEED_BATCHING = {"chunked": "vmap", "chunked_map": "map"}

_PRESET = flags.DEFINE_string("preset", "passive", "Model preset (preco_jax.config).")
_BATCHES = flags.DEFINE_list("batches", ["16"], "Episodes per train step B, one row each.")
flags.DEFINE_alias("batch", "batches")
_T = flags.DEFINE_integer("T", 150, "Episode length (150 = one 3 s grasp at 50 Hz).", lower_bound=2)
_K = flags.DEFINE_integer("K", None, "Overshooting horizon; default: the preset's (30).")
_NAIVE_T = flags.DEFINE_integer("naive_T", None, "Cap on T for the naive variant (compile time).")
_REMAT = flags.DEFINE_bool("remat", None, "Remat of all but naive; default: the preset's.")
_OVERSHOOT_STARTS = flags.DEFINE_integer(
    "overshoot_starts",
    None,
    "Overshooting starts drawn per episode (config.overshoot_starts; the loss of naive and "
    "--check stays the full one); default: every start.",
    lower_bound=1,
)
_UNROLL = flags.DEFINE_list("scan_unroll", None, "PreCo scans' unrolls; default: the preset's.")
_NUM_SEEDS = flags.DEFINE_list("num_seeds", ["1", "3"], "Seeds S per chunked program.")
_VARIANTS = flags.DEFINE_list("variants", ["vectorised", "naive", "chunked"], ", ".join(VARIANTS))
_STEPS = flags.DEFINE_integer(
    "timed_steps", 20, "naive/vectorised: steps per timed run.", lower_bound=1
)
_STEPS_PER_CALL = flags.DEFINE_integer(
    "steps_per_call", 50, "chunked: steps per call.", lower_bound=1
)
_EPISODES = flags.DEFINE_integer(
    "num_episodes", 256, "chunked: episodes on the device.", lower_bound=1
)
_REPEATS = flags.DEFINE_integer(
    "repeats", 3, "naive/vectorised: timed runs (best kept); chunked: timed calls.", lower_bound=1
)
_WARMUP = flags.DEFINE_integer(
    "warmup",
    2,
    "Untimed steps (naive/vectorised) or calls (chunked) after compiling.",
    lower_bound=0,
)
_CHECK = flags.DEFINE_bool(
    "check", True, "Compare naive and vectorised losses and gradients first."
)
_SEED = flags.DEFINE_integer("seed", 0, "Seed of weights and data (seeds seed..seed+S-1).")
_OUT = flags.DEFINE_string("out", None, "Write the results as JSON here.")


def _check(params, xs, us, naive_loss, vec_loss):
    """Loss, per-horizon NLL and gradient agreement at highest matmul precision."""
    import time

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


def _step_row(step, state, xs, us) -> dict:
    """naive / vectorised: one step per host call, best of ``--repeats`` runs."""
    import jax

    compiled, compile_s = benchmarking.compile_timed(step, state, xs, us)
    sps, state, out = bench_common.time_train_steps(
        compiled, state, xs, us, _WARMUP.value, _REPEATS.value, _STEPS.value
    )
    memory = benchmarking.device_memory_mib(jax.devices()[0])  # with the state still alive
    return {
        "seeds": 1,
        "steps_per_call": 1,
        "compile_s": compile_s,
        "steps_per_s": sps,
        "final_loss": float(out["loss"]),
        "program_mib": benchmarking.program_mib(compiled),
        **memory,
    }


def _chunk_row(chunk, state, data) -> dict:
    """chunked: ``--repeats`` calls of ``--steps_per_call`` steps of every seed."""
    import jax
    import numpy as np

    compiled, compile_s = benchmarking.compile_timed(chunk, state, data)
    secs, state, out = bench_common.time_chunks(
        compiled, state, data, _WARMUP.value, _REPEATS.value
    )
    memory = benchmarking.device_memory_mib(jax.devices()[0])  # with the state still alive
    return {
        "seeds": int(data.num_episodes.shape[0]),
        "steps_per_call": _STEPS_PER_CALL.value,
        "compile_s": compile_s,
        "steps_per_s": _STEPS_PER_CALL.value * _REPEATS.value / secs,
        "final_loss": float(np.mean(np.asarray(out["loss"])[-1])),
        "program_mib": benchmarking.program_mib(compiled),
        **memory,
    }


def _host_step_rows(preco, variants, xs, us, t_naive: int, normalizer, result):
    """``(variant, T, row)`` of naive and vectorised (S = 1) on the batch ``xs [B, T, D]``,
    ``us [B, T, A]``; runs ``--check`` first if no earlier batch did."""
    from preco_jax.model.overshoot import make_overshoot, naive_overshoot_loss
    from preco_jax.model.preco import make_preco
    from preco_jax.training import program

    config, t = preco.config, xs.shape[1]
    xs_n, us_n = xs[:, :t_naive], us[:, :t_naive]
    naive_preco = make_preco(dataclasses.replace(config, remat=False))
    naive_loss = naive_overshoot_loss(naive_preco, config.num_overshoot_steps)
    if _CHECK.value and "naive" in variants and "check" not in result:
        params = program.init_state(preco, _SEED.value, normalizer).params
        c = result["check"] = _check(params, xs_n, us_n, naive_loss, make_overshoot(preco).loss)
        bench_common.log(
            f"check (B={config.batch_size}, unroll {config.scan_unroll}, T={t_naive}, highest "
            f"precision): loss vectorised {c['loss_vectorised']:.6f} naive {c['loss_naive']:.6f} (rel "
            f"diff {c['loss_rel_diff']:.1e}); per-horizon max |diff| {c['nll_per_horizon_max_abs_diff']:.1e}; "
            f"grad rel diff {c['grad_rel_diff']:.1e}; {'PASSED' if c['passed'] else 'FAILED'} "
            f"({c['seconds']:.1f} s incl. compiles)"
        )
        if not c["passed"]:
            raise ValueError("naive and vectorised losses disagree; not timing")
    jobs = []
    if "vectorised" in variants:
        jobs.append(("vectorised", program.make_train_step(preco), xs, us))
        if t_naive < t and "naive" in variants:
            jobs.append(("vectorised", program.make_train_step(preco), xs_n, us_n))
    if "naive" in variants:
        naive_step = program.make_train_step(preco, lambda p, x, u, rng: naive_loss(p, x, u))
        jobs.append(("naive", naive_step, xs_n, us_n))
    for variant, step, xs_j, us_j in jobs:
        state = program.init_state(preco, _SEED.value, normalizer)  # fresh: it is donated
        yield variant, xs_j.shape[1], _step_row(step, state, xs_j, us_j)


def _chunk_rows(preco, variants, num_seeds, data, normalizer, mesh):
    """``(variant, T, row)`` of each chunked variant at each S, on ``data``: one shared
    ``(observations [N, T, D], actions [N, T, A])`` dataset."""
    import numpy as np

    from preco_jax import sharding
    from preco_jax.training import program
    from preco_jax.training import seeds as seeds_lib

    n, t = data[0].shape[:2]
    for s in num_seeds:
        train_data = sharding.replicate(program.TrainData(*data, np.full((s,), n, np.int32)), mesh)
        for v in variants:
            chunk = program.make_chunk(
                preco, _STEPS_PER_CALL.value, True, mesh, seed_batching=_SEED_BATCHING[v]
            )
            states = [program.init_state(preco, _SEED.value + i, normalizer) for i in range(s)]
            state = sharding.replicate(seeds_lib.stack(states), mesh)
            yield v, t, _chunk_row(chunk, state, train_data)


def _ratios(rows) -> tuple[list[dict], list[dict]]:
    """vectorised / naive steps/s at equal (B, unroll, T); chunked seed-steps/s over
    vectorised's at the same (B, unroll, T)."""
    key = lambda r: (r["batch"], r["scan_unroll"], r["T"])  # noqa: E731
    vec = {key(r): r for r in rows if r["variant"] == "vectorised"}
    speedups, seed_ratios = [], []
    for r in rows:
        v = vec.get(key(r))
        if v is None:
            continue
        where = {"batch": r["batch"], "scan_unroll": r["scan_unroll"], "T": r["T"]}
        if r["variant"] == "naive":
            speedups.append({**where, "vectorised_over_naive": v["steps_per_s"] / r["steps_per_s"]})
        elif r["variant"] in _SEED_BATCHING:
            seed_ratios.append(
                {
                    **where,
                    "variant": r["variant"],
                    "seeds": r["seeds"],
                    "ratio": r["seed_steps_per_s"] / v["seed_steps_per_s"],
                }
            )
    return speedups, seed_ratios


def _log_table(result) -> None:
    bench_common.log(
        f"\n{result['device']}, preset {result['preset']}, K={result['K']}, "
        f"chunked: {result['steps_per_call']} steps/call, {result['episodes']} episodes"
    )
    bench_common.log(
        benchmarking.markdown_table(
            result["rows"],
            [
                ("variant", "variant"),
                ("T", "T"),
                ("batch", "batch"),
                ("seeds", "seeds"),
                ("scan_unroll", "scan_unroll"),
                ("steps_per_s", "steps/s"),
                ("seed_steps_per_s", "seed-steps/s"),
                ("compile_s", "compile s"),
                ("ms_per_step", "ms/step"),
                ("peak_mib", "peak MiB (cumulative)"),
                ("program_mib", "program MiB"),
            ],
        )
    )
    for s in result["speedups"]:
        bench_common.log(
            f"speedup vectorised / naive at B={s['batch']}, unroll {s['scan_unroll']}, "
            f"T={s['T']}: {s['vectorised_over_naive']:.2f}x"
        )
    for s in result["seed_ratios"]:
        bench_common.log(
            f"seed-steps/s {s['variant']} (S={s['seeds']}) / vectorised (S=1) at "
            f"B={s['batch']}, unroll {s['scan_unroll']}, T={s['T']}: {s['ratio']:.2f}x"
        )


def main(argv):
    del argv
    import jax
    import jax.numpy as jnp
    import numpy as np

    from preco_jax import sharding
    from preco_jax.model.preco import compute_normalizer, make_preco

    variants = list(dict.fromkeys(_VARIANTS.value))
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or not variants:
        raise cli.UsageError(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
    batches, num_seeds = (
        bench_common.positive_ints(_BATCHES.value, "batches"),
        bench_common.positive_ints(_NUM_SEEDS.value, "num_seeds"),
    )
    overrides = {}
    if _K.value is not None:
        overrides["num_overshoot_steps"] = _K.value
    if _REMAT.value is not None:
        overrides["remat"] = _REMAT.value
    if _OVERSHOOT_STARTS.value is not None:
        overrides["overshoot_starts"] = _OVERSHOOT_STARTS.value
    base = bench_common.preset(_PRESET.value, **overrides)
    unrolls = (
        [base.scan_unroll]
        if _UNROLL.value is None
        else bench_common.positive_ints(_UNROLL.value, "scan_unroll")
    )
    chunked = [v for v in variants if v in _SEED_BATCHING]
    host = [v for v in variants if v not in _SEED_BATCHING]
    if chunked and _EPISODES.value < max(batches):
        raise cli.UsageError(
            f"--num_episodes={_EPISODES.value} is fewer than a batch of "
            f"{max(batches)}; the chunked variants draw batches from them"
        )
    k, t = base.num_overshoot_steps, _T.value
    t_naive = min(t, _NAIVE_T.value or t)
    dev = jax.devices()[0]
    mesh = sharding.data_mesh(jax.devices()[:1])
    bench_common.log(
        f"device: {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
        f"host cores {os.cpu_count()}"
    )
    bench_common.log(
        f"preset {_PRESET.value}: B={batches} T={t} (naive T={t_naive}) K={k} "
        f"D={base.observation_size} A={base.action_size} remat={base.remat} "
        f"scan_unroll={unrolls} seeds={num_seeds} "
        f"overshoot_starts={base.overshoot_starts}"
    )

    rng = np.random.default_rng(_SEED.value)
    n = max(_EPISODES.value, max(batches))
    xs_all = rng.standard_normal((n, t, base.observation_size)).astype(np.float32)
    us_all = rng.uniform(-1, 1, (n, t, base.action_size)).astype(np.float32)
    normalizer = compute_normalizer(xs_all, us_all)
    data = (xs_all[: _EPISODES.value], us_all[: _EPISODES.value])
    result = {
        "device": dev.device_kind,
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "preset": _PRESET.value,
        "batches": batches,
        "T": t,
        "naive_T": t_naive,
        "K": k,
        "remat": base.remat,
        "scan_unrolls": unrolls,
        "num_seeds": num_seeds,
        "overshoot_starts": base.overshoot_starts,
        "variants": variants,
        "steps_per_run": _STEPS.value,
        "steps_per_call": _STEPS_PER_CALL.value,
        "episodes": _EPISODES.value,
        "repeats": _REPEATS.value,
        "warmup": _WARMUP.value,
        "peak_mib_note": "process peak so far (cumulative over rows), not per row",
        "rows": [],
        "speedups": [],
        "seed_ratios": [],
    }

    for b in batches:
        for u in unrolls:
            preco = make_preco(dataclasses.replace(base, batch_size=b, scan_unroll=u))
            xs, us = jnp.asarray(xs_all[:b]), jnp.asarray(us_all[:b])
            rows = _host_step_rows(preco, host, xs, us, t_naive, normalizer, result) if host else ()
            chunks = _chunk_rows(preco, chunked, num_seeds, data, normalizer, mesh)
            for variant, tt, row in itertools.chain(rows, chunks):  # measured as they come
                row = {"variant": variant, "T": tt, "batch": b, "scan_unroll": u, **row}
                row["seed_steps_per_s"] = row["steps_per_s"] * row["seeds"]
                row["sequences_per_s"] = b * row["seed_steps_per_s"]
                row["ms_per_step"] = 1e3 / row["steps_per_s"]
                result["rows"].append(row)
                result["speedups"], result["seed_ratios"] = _ratios(result["rows"])
                bench_common.log(row)
                bench_common.write_json(_OUT.value, result)

    bad = [r for r in result["rows"] if not math.isfinite(r["final_loss"])]
    if bad:
        bench_common.log(f"warning: non-finite final loss in {len(bad)} rows")
    _log_table(result)
    cli.emit_json(result, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
