"""The passive experiment's outputs across seeds: ``metrics.json`` and ``report.md``.

Both are written from each seed's ``eval/summary.json`` and stage records, so a rerun with a
changed definition rewrites them without retraining. The report says in words what the
headline means: the chance level, what result would support the paper (the diagnostic
reads the shape better than the memoryless MLP and the RandLSTM while the hand is open
again after a grasp; the trained LSTM is the upper bound), and whether this run does.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from preco_jax import io
from preco_jax.diagnostics import evaluation
from preco_jax.diagnostics.probes import KINDS

_ORDER = ("mlp", "randlstm", "lstm")


def fmt(v, p: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{p}f}"


def _ci_cell(v, key: str) -> str:
    return "n/a" if v is None else f"{v[key]:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"


def _metrics(size_name: str, seeds, sums) -> dict:
    metrics = {"size": size_name, "seeds": list(seeds), "phase": sums[seeds[0]]["phase"],
               "chance_ce": math.log(3),
               "loss": "shape-class cross-entropy (nats), median over test episodes per timestep; "
                       "top-level curves are the mean over seeds of the per-seed medians",
               "per_seed": {}}  # fmt: skip
    for kind in KINDS:
        curves = np.array([sums[s]["models"][kind]["ce"]["median"] for s in seeds], float)
        metrics[kind] = curves.mean(0)
        acc = [sums[s]["models"][kind]["accuracy"]["mean"] for s in seeds]
        metrics.setdefault("accuracy", {})[kind] = np.mean(np.array(acc, float), 0)
    for s in seeds:
        metrics["per_seed"][str(s)] = {
            "open_phase": sums[s]["open_phase"], "open_exact": sums[s].get("open_exact"),
            "verdict": sums[s]["verdict"], **{k: sums[s]["models"][k]["ce"]["median"] for k in KINDS},
        }  # fmt: skip
    return metrics


def _headline(seeds, sums) -> list[str]:
    lines = ["## Headline: the shape while the hand is open again after a grasp", "",
             "Each test episode's mean shape cross-entropy over its own `open` steps after "
             "its first grasp (hand at rest, no touch); median over episodes [95% bootstrap "
             "CI]. Chance is ln 3 = 1.099 nats (three balanced shapes). "
             "**P(baseline better)**: the fraction of test episodes where the baseline's "
             "loss is lower than the diagnostic's, ties counted as half (0.5 = no "
             "difference) [95% bootstrap CI]. The paper's claim is supported when the "
             "diagnostic is below both memoryless readers (MLP, RandLSTM) with separated "
             "CIs, i.e. P(baseline better) well under 0.5; the LSTM, trained end to end on "
             "the raw sensors, is the upper bound.", "",
             "| seed | episodes | steps | " + " | ".join(KINDS)
             + " | P(mlp better) | P(randlstm better) | P(lstm better) |",
             "|" + "---|" * (6 + len(KINDS))]  # fmt: skip
    for s in seeds:
        o = sums[s].get("open_exact") or {}
        mc, pb = o.get("median_ce", {}), o.get("prob_better", {})
        lines.append(f"| {s} | {o.get('num_episodes', 0)} | {o.get('num_steps', 0)} | "
                     + " | ".join(_ci_cell(mc.get(k), "median") for k in KINDS) + " | "
                     + " | ".join(_ci_cell(pb.get(k), "p") for k in _ORDER) + " |")  # fmt: skip
    lines += ["", "**Verdict**: " + " ".join(f"seed {s}: {sums[s]['verdict']['sentence']}"
                                            for s in seeds), ""]  # fmt: skip
    if len(seeds) > 1:
        lines += ["Across seeds (mean +- std of the per-episode median CE):", ""]
        for k in KINDS:
            v = np.array([(sums[s].get("open_exact") or {}).get("median_ce", {}).get(k, {})
                          .get("median", np.nan) for s in seeds], float)  # fmt: skip
            lines.append(f"- {k}: {np.mean(v):.3f} +- {np.std(v):.3f}")
        lines.append("")
    return lines


def _per_timestep(seeds, sums) -> list[str]:
    lines = ["## Per timestep, over the modal-phase `open` steps after the first grasp", "",
             "Mean over those timesteps of the per-timestep median CE; `CI below X`: the "
             "fraction of them where the diagnostic's 95% CI of the median lies entirely "
             "below X's; P(baseline better) as above, averaged over them.", "",
             "| seed | open steps | " + " | ".join(f"{k} median CE" for k in KINDS)
             + " | CI below mlp / randlstm / lstm | P(baseline better) mlp / randlstm / lstm |",
             "|" + "---|" * (4 + len(KINDS))]  # fmt: skip
    for s in seeds:
        o = sums[s]["open_phase"]
        mm, below, pb = (
            o.get(k, {}) for k in ("mean_median_ce", "diag_ci_below", "mean_prob_better")
        )
        lines.append(f"| {s} | {o['num_open_timesteps']} | "
                     + " | ".join(fmt(mm.get(k)) for k in KINDS)
                     + " | " + " / ".join(fmt(below.get(k), 2) for k in _ORDER)
                     + " | " + " / ".join(fmt(pb.get(k), 2) for k in _ORDER) + " |")  # fmt: skip
    return lines + [""]


def write_outputs(workdir: str, size_name: str, size, seeds, records, joint=None) -> dict:
    """Writes ``metrics.json`` and ``report.md`` from the per-seed summaries; ``size`` is the
    ``PassiveSize`` of the run (printed in the report); ``records[s]`` and ``joint`` are the
    stage records of each seed and of the stages run for all seeds as one program."""
    sums = {
        s: io.read_json(os.path.join(workdir, f"seed_{s}", "eval", "summary.json")) for s in seeds
    }
    for summary in sums.values():  # recomputed so a rerun picks up a changed definition
        summary["open_phase"] = evaluation.open_phase_summary(summary)
        summary["verdict"] = evaluation.headline_verdict(
            summary["open_exact"], len(summary.get("class_names", evaluation.SHAPE_NAMES))
        )
    metrics = io.to_jsonable(_metrics(size_name, seeds, sums))
    io.write_json(os.path.join(workdir, "metrics.json"), metrics)

    lines = [f"# Passive awareness experiment (paper Fig. 4), size `{size_name}`", ""]
    if size_name != "paper":
        lines += [f"**Reduced-scale run** (`{size_name}`): far less data and training than the "
                  "paper; read the numbers as a check of the pipeline at this scale, not as the "
                  "paper's finding.", ""]  # fmt: skip
    lines += [f"Seeds: {', '.join(map(str, seeds))}. Loss: shape-class cross-entropy (nats).", ""]
    lines += _headline(seeds, sums) + _per_timestep(seeds, sums)
    lines += ["## PreCo model: filtered one-step test NLL (nats/dim) by sensor kind vs persistence",
              "", "| seed | kind | dims | PreCo | persistence | dims PreCo better |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for s in seeds:
        for g, v in records[s].get("eval_preco", {}).get("one_step_by_group", {}).items():
            lines.append(f"| {s} | {g} | {v['dims']} | {fmt(v['model'])} | "
                         f"{fmt(v['persistence'])} | {v['dims_model_better']} |")  # fmt: skip
    stages = list(records[seeds[0]])
    lines += ["", "## Stage wall times (s)", "", "| seed | " + " | ".join(stages) + " |",
              "|" + "---|" * (1 + len(stages))]  # fmt: skip
    for s in seeds:
        lines.append(
            f"| {s} | " + " | ".join(f"{records[s][k]['wall_s']:.1f}" for k in stages) + " |"
        )
    if joint:
        lines += ["", f"All seeds ({', '.join(map(str, seeds))}) as one program:", "",
                  "| " + " | ".join(joint) + " |", "|" + "---|" * len(joint),
                  "| " + " | ".join(f"{r['wall_s']:.1f}" for r in joint.values()) + " |"]  # fmt: skip
    lines += ["", "## Figures", ""]
    for s in seeds:
        lines += [f"![fig4 seed {s}](seed_{s}/fig4.png)", "",
                  f"![accuracy seed {s}](seed_{s}/accuracy.png)", ""]  # fmt: skip
    lines += ["Numbers behind each figure: `seed_<s>/fig4.json`, `seed_<s>/accuracy.json`, "
              "`seed_<s>/eval/summary.json`; per-episode losses in `seed_<s>/eval/<probe>.npz`.",
              "", "## Configuration", "", "```json",
              json.dumps(dataclasses.asdict(size), indent=1, sort_keys=True), "```", ""]  # fmt: skip
    io.write_text(os.path.join(workdir, "report.md"), "\n".join(lines))
    return metrics
