"""The passive experiment's outputs: ``metrics.json`` and ``report.md`` from each seed's
``eval/summary.json`` and stage records (``experiments/passive.py`` runs the stages)."""

from __future__ import annotations

import dataclasses
import json
import os


def write_json(path: str, obj) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"  # per process: seeds may run side by side in one workdir
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def read_json(path: str):
    with open(path) as f:
        return json.load(f)


def fmt(v, p=3):
    return "n/a" if v is None else f"{v:.{p}f}"


def _ci_cell(v, key):
    return "n/a" if v is None else f"{v[key]:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"


def write_outputs(workdir: str, preset_name: str, preset, seeds, records) -> dict:
    """Writes ``metrics.json`` and ``report.md`` from the per-seed summaries; ``preset`` is
    the ``experiments.passive.Preset`` dataclass (printed in the report)."""
    import numpy as np

    from preco_jax.diagnostics import evaluation
    from preco_jax.diagnostics.probes import KINDS

    sums = {s: read_json(os.path.join(workdir, f"seed_{s}", "eval", "summary.json")) for s in seeds}
    for summary in sums.values():  # recomputed so a rerun picks up a changed definition
        summary["open_phase"] = evaluation.open_phase_summary(summary)
    first = sums[seeds[0]]
    metrics = {"preset": preset_name, "seeds": list(seeds), "phase": first["phase"],
               "loss": "shape-class cross-entropy (nats), median over test episodes per timestep; "
                       "top-level curves are the mean over seeds of the per-seed medians",
               "per_seed": {}}  # fmt: skip
    for kind in KINDS:
        curves = np.array([sums[s]["models"][kind]["ce"]["median"] for s in seeds], float)
        metrics[kind] = [float(v) for v in curves.mean(0)]
        metrics.setdefault("accuracy", {})[kind] = [
            float(v)
            for v in np.mean([sums[s]["models"][kind]["accuracy"]["mean"] for s in seeds], 0)
        ]
    for s in seeds:
        metrics["per_seed"][str(s)] = {
            "open_phase": sums[s]["open_phase"],
            "open_exact": sums[s].get("open_exact"),
            **{k: sums[s]["models"][k]["ce"]["median"] for k in KINDS},
        }
    write_json(os.path.join(workdir, "metrics.json"), metrics)

    lines = [f"# Passive awareness experiment (paper Fig. 4), preset `{preset_name}`", ""]
    if preset_name != "paper":
        lines += [f"**Smoke-scale run** (`{preset_name}` preset): far less data and training "
                  "than the paper; read the numbers as a pipeline check, not as the finding.", ""]  # fmt: skip
    lines += [f"Seeds: {', '.join(map(str, seeds))}. Loss: shape-class cross-entropy (nats).", "",
              "## Headline: timesteps where the hand is fully open again after a grasp "
              "(modal phase `open`; the pre-grasp open run is excluded)", "",
              "| seed | open steps | " + " | ".join(f"{k} median CE" for k in KINDS)
              + " | diag CI below mlp / randlstm / lstm | P(baseline better) mlp / randlstm / lstm |",
              "|" + "---|" * (4 + len(KINDS))]  # fmt: skip
    for s in seeds:
        o = sums[s]["open_phase"]
        mm = o.get("mean_median_ce", {})
        below = o.get("diag_ci_below", {})
        pb = o.get("mean_prob_better", {})
        order = ("mlp", "randlstm", "lstm")
        lines.append(
            f"| {s} | {o['num_open_timesteps']} | "
            + " | ".join(fmt(mm.get(k)) for k in KINDS)
            + " | " + " / ".join(fmt(below.get(k), 2) for k in order)
            + " | " + " / ".join(fmt(pb.get(k), 2) for k in order) + " |"
        )  # fmt: skip
    if len(seeds) > 1:
        lines += ["", "Spread across seeds (mean +- std of the open-phase mean median CE):", ""]
        for k in KINDS:
            v = np.array([sums[s]["open_phase"]["mean_median_ce"].get(k, np.nan) for s in seeds])
            lines.append(f"- {k}: {np.mean(v):.3f} +- {np.std(v):.3f}")
    exact = [s for s in seeds if "open_exact" in sums[s]]
    if exact:
        lines += ["", "Per episode (exact): each test episode's mean CE over its own `open` steps "
                  "after its first grasp; median over episodes [95% bootstrap CI], and "
                  "P(baseline's episode mean < diagnostic's) [CI].", "",
                  "| seed | episodes | steps | " + " | ".join(KINDS)
                  + " | P(better) mlp | P(better) randlstm | P(better) lstm |",
                  "|" + "---|" * (6 + len(KINDS))]  # fmt: skip
        for s in exact:
            o = sums[s]["open_exact"]
            mc, pb = o.get("median_ce", {}), o.get("prob_better", {})
            lines.append(f"| {s} | {o['num_episodes']} | {o['num_steps']} | "
                         + " | ".join(_ci_cell(mc.get(k), "median") for k in KINDS) + " | "
                         + " | ".join(_ci_cell(pb.get(k), "p") for k in ("mlp", "randlstm", "lstm")) + " |")  # fmt: skip
    lines += ["", "## PreCo model: filtered one-step test NLL (nats/dim) by sensor kind vs persistence",
              "", "| seed | kind | dims | PreCo | persistence | dims PreCo better |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for s in seeds:
        for g, v in records[s].get("eval_preco", {}).get("one_step_by_group", {}).items():
            lines.append(f"| {s} | {g} | {v['dims']} | {fmt(v['model'])} | "
                         f"{fmt(v['persistence'])} | {v['dims_model_better']} |")  # fmt: skip
    lines += ["", "`diag CI below X`: fraction of open timesteps where the diagnostic's 95% "
              "bootstrap CI of the median lies entirely below X's. `P(baseline better)`: mean "
              "over open timesteps of the fraction of test episodes where the baseline's loss is "
              "lower than the diagnostic's.", "", "## Stage wall times (s)", "",
              "| seed | " + " | ".join(records[seeds[0]]) + " |",
              "|" + "---|" * (1 + len(records[seeds[0]]))]  # fmt: skip
    for s in seeds:
        lines.append(
            f"| {s} | " + " | ".join(f"{r['wall_s']:.1f}" for r in records[s].values()) + " |"
        )
    lines += ["", "## Figures", ""]
    for s in seeds:
        lines += [f"![fig4 seed {s}](seed_{s}/fig4.png)", "",
                  f"![accuracy seed {s}](seed_{s}/accuracy.png)", ""]  # fmt: skip
    lines += ["Numbers behind each figure: `seed_<s>/fig4.json`, `seed_<s>/accuracy.json`, "
              "`seed_<s>/eval/summary.json`; per-episode losses in `seed_<s>/eval/<model>.npz`.",
              "", "## Configuration", "", "```json",
              json.dumps(dataclasses.asdict(preset), indent=1, sort_keys=True), "```", ""]  # fmt: skip
    with open(os.path.join(workdir, "report.md.tmp"), "w") as f:
        f.write("\n".join(lines))
    os.replace(os.path.join(workdir, "report.md.tmp"), os.path.join(workdir, "report.md"))
    return metrics
