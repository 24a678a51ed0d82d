"""The passive experiment's outputs across seeds: ``metrics.json``, ``report.md``, ``.html``.

All are written from each seed's ``eval/summary.json`` and stage records, so a rerun with a
changed definition rewrites them without retraining. The report is built once as a
``report_doc.Document``, one section per function of ``SECTIONS`` (each takes the run's
``Inputs`` and returns a ``Section``, or None when the run has nothing for it), and
rendered twice: ``report.md`` (figures as links) and ``report.html`` (one self-contained
page, figures and the rendered episode inline). The report says in words what the headline
means: the chance level, what result would support the paper (the diagnostic
reads the shape better than the memoryless MLP and the RandLSTM while the hand is open
again after a grasp; the trained LSTM is the upper bound), and whether this run does, for
two windows after the grasp (``diagnostics.windows``: release and rest), with the spread
over seeds; and the linear probe at rest when the run has one (``linear_probe`` records).
The sections on the PreCo model itself (one-step NLL, calibration, the oracle check) are in
``model_report.py``; what sections share (``Inputs``, number formats) in ``report_common.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from preco_jax import io, provenance
from preco_jax import report_doc as doc
from preco_jax.diagnostics import evaluation, verdict
from preco_jax.diagnostics.probes import KINDS
from preco_jax.diagnostics.windows import WINDOW_DESCRIPTIONS, WINDOWS
from preco_jax.passive.model_report import calibration_section, oracle_section, preco_section
from preco_jax.passive.report_common import Inputs, ci_cell, fmt, spread, spread_cell
from preco_jax.passive.sizes import describe_deviations

__all__ = ["Inputs", "SECTIONS", "build_document", "fmt", "write_outputs"]

_ORDER = ("mlp", "randlstm", "lstm")


def _windows(summary: dict) -> dict:
    """The per-window headline of a seed's summary; a summary written before the windows
    carries only the rest window (as ``open_exact``)."""
    return summary.get("windows") or {"rest": summary.get("open_exact") or {}}


def _across_seeds(seeds, sums) -> dict:
    """``[window]``: ``median_ce[kind]`` and ``prob_better[kind]`` as ``_spread`` over seeds
    of the per-seed median CE and P(baseline better)."""
    out = {}
    for w in WINDOWS:
        per = [_windows(sums[s]).get(w) or {} for s in seeds]
        out[w] = {
            "median_ce": {
                k: spread([(o.get("median_ce", {}).get(k) or {}).get("median") for o in per])
                for k in KINDS
            },
            "prob_better": {
                k: spread([(o.get("prob_better", {}).get(k) or {}).get("p") for o in per])
                for k in _ORDER
            },
        }
    return out


def _metrics(size_name: str, seeds, sums, records) -> dict:
    metrics = {
        "size": size_name,
        "seeds": list(seeds),
        "phase": sums[seeds[0]]["phase"],
        "chance_ce": math.log(3),
        "loss": "shape-class cross-entropy (nats), median over test episodes per timestep; "
        "top-level curves are the mean over seeds of the per-seed medians",
        "windows": {w: WINDOW_DESCRIPTIONS[w] for w in WINDOWS},
        "headline": _across_seeds(seeds, sums),
        "per_seed": {},
    }
    for kind in KINDS:
        curves = np.array([sums[s]["models"][kind]["ce"]["median"] for s in seeds], float)
        metrics[kind] = curves.mean(0)
        acc = [sums[s]["models"][kind]["accuracy"]["mean"] for s in seeds]
        metrics.setdefault("accuracy", {})[kind] = np.mean(np.array(acc, float), 0)
    for s in seeds:
        metrics["per_seed"][str(s)] = {
            "open_phase": sums[s]["open_phase"],
            "open_exact": sums[s].get("open_exact"),
            "windows": _windows(sums[s]),
            "verdict": sums[s]["verdict"],
            "verdicts": sums[s]["verdicts"],
            **{k: sums[s]["models"][k]["ce"]["median"] for k in KINDS},
        }
        from preco_jax.passive.stages import LINEAR_STAGES, SENSITIVITY_STAGES

        for stage in (*LINEAR_STAGES, "oracle_check", *SENSITIVITY_STAGES):
            if stage in records.get(s, {}):
                metrics["per_seed"][str(s)][stage] = records[s][stage]
    return metrics


def _headline(r: Inputs) -> doc.Section:
    seeds, sums = r.seeds, r.sums
    rows = []
    for s in seeds:
        for w, o in _windows(sums[s]).items():
            mc, pb = o.get("median_ce", {}), o.get("prob_better", {})
            rows.append(
                [
                    s,
                    w,
                    o.get("num_episodes", 0),
                    o.get("num_steps", 0),
                    *(ci_cell(mc.get(k), "median") for k in KINDS),
                    *(ci_cell(pb.get(k), "p") for k in _ORDER),
                ]
            )
    blocks = [
        doc.Paragraph(
            "Windows of each test episode's steps, from its own phase labels (release and "
            "rest after its first grasp, its first `closing` or `closed` step): "
            + "; ".join(WINDOW_DESCRIPTIONS[w] for w in WINDOWS)
            + ". The closed window is the gate: a PreCo state that does not hold the shape "
            "while the sensors show it cannot be expected to remember it at rest. "
            "The release window is where the memoryless MLP may still read the shape "
            "from the joint positions (the paper's \"residual information\"); the paper's "
            "claim is about the rest window. Each test episode's mean shape cross-entropy "
            "over its steps of the window; median over episodes [95% bootstrap CI]. Chance "
            "is ln 3 = 1.099 nats (three balanced shapes). "
            "**P(baseline better)**: the fraction of test episodes where the baseline's "
            "loss is lower than the diagnostic's, ties counted as half (0.5 = no "
            "difference) [95% bootstrap CI]. The paper's claim is supported when the "
            "diagnostic is below both memoryless readers (MLP, RandLSTM) with separated "
            "CIs, i.e. P(baseline better) well under 0.5; the LSTM, trained end to end on "
            "the raw sensors, is the upper bound."
        ),
        doc.table(
            ["seed", "window", "episodes", "steps", *KINDS, *(f"P({k} better)" for k in _ORDER)],
            rows,
            id="headline",
        ),
        doc.Paragraph(
            "**Gate** (closed steps): "
            + " ".join(f"seed {s}: {sums[s]['verdict']['gate']['sentence']}" for s in seeds)
        )
        if all("gate" in sums[s]["verdict"] for s in seeds)
        else None,
        doc.Paragraph(
            "The **Verdict** is the rest window's, where the paper makes its claim; "
            "the release window's follows for comparison."
        ),
        doc.Paragraph(
            "**Verdict**: " + " ".join(f"seed {s}: {sums[s]['verdict']['sentence']}" for s in seeds)
        ),
    ]
    for w in WINDOWS:
        verdicts = [(s, sums[s]["verdicts"][w]) for s in seeds if w in sums[s].get("verdicts", {})]
        if w != "rest" and verdicts:
            blocks.append(
                doc.Paragraph(
                    f"**Verdict, {w} window** (for comparison; a memoryless reader may "
                    "legitimately read the shape here): "
                    + " ".join(f"seed {s}: {v['sentence']}" for s, v in verdicts)
                )
            )
    if len(seeds) > 1:
        across = _across_seeds(seeds, sums)
        blocks += [
            doc.Paragraph(
                f"Across seeds ({len(seeds)}): mean +- sd [min, max] over seeds of each "
                "seed's median episode CE and P(baseline better)."
            ),
            doc.table(
                ["window", *KINDS, *(f"P({k} better)" for k in _ORDER)],
                [
                    [
                        w,
                        *(spread_cell(across[w]["median_ce"][k]) for k in KINDS),
                        *(spread_cell(across[w]["prob_better"][k], 2) for k in _ORDER),
                    ]
                    for w in WINDOWS
                ],
                id="across-seeds",
            ),
        ]
    return doc.section(
        "Headline: the shape while the hand opens and once it is open again", *blocks
    )


def _linear_probe(r: Inputs) -> doc.Section | None:
    """The table of ``linear.passive_linear_probe`` records, when the run has them."""
    from preco_jax.passive.stages import LINEAR_STAGES

    seeds, records = r.seeds, r.records
    recs = {(s, st): records.get(s, {}).get(st) for s in seeds for st in LINEAR_STAGES}
    have = [k for k, v in recs.items() if v and "features" in v]
    skipped = [
        f"seed {s}, {LINEAR_STAGES[st]}: {v['skipped']}"
        for (s, st), v in recs.items()
        if v and "skipped" in v
    ]
    not_fitted = doc.Paragraph("Not fitted: " + "; ".join(skipped)) if skipped else None
    if not have:
        return doc.section("Linear probe by window", not_fitted) if skipped else None
    from preco_jax.diagnostics import sensitivity

    first = recs[have[0]]
    rows = []
    for s, st in have:
        p = recs[(s, st)]
        for name, f in p["features"].items():
            sens = f.get("sensitivity")
            label = f"{name} ({f['group']})" if "group" in f else name
            rows.append(
                [
                    s,
                    LINEAR_STAGES[st],
                    label,
                    f["dims"],
                    p["train_steps"],
                    p["test_steps"],
                    fmt(f["ce"]),
                    fmt(f["accuracy"]),
                    fmt(f.get("ce_all_std")),
                    fmt(f.get("accuracy_all_std")),
                    f"{f.get('l2', 'n/a')} / {f.get('l2_all_std', 'n/a')}",
                    sensitivity.describe(sens) if sens else "not measured",
                ]
            )
    across = None
    rest = [s for s, st in have if st == "linear_probe"]
    if len(rest) > 1:
        across = doc.Bullets(
            tuple(
                f"rest, {name} {key}: "
                + spread_cell(
                    spread([records[s]["linear_probe"]["features"][name][key] for s in rest])
                )
                for name in first["features"]
                for key in ("ce", "accuracy")
            )
        )
    return doc.section(
        "Linear probe by window",
        doc.Paragraph(
            "Multinomial logistic regression of the shape on single steps of each window "
            "(train split's steps of the window; test split's), features standardised "
            "with the mean and std of the training steps of the window (`CE`, `accuracy`), "
            "and for contrast with those of all training steps (`CE, all-step std`), which "
            "can hide a code with little variance at rest. PreCo states h^c_t vs the raw sensors "
            "x_t (memoryless): all of them, and the sensor group whose reader "
            "cross-validates best on the training split (`sensor_group`). Chance: CE "
            f"{first['chance']['ce']:.3f}, accuracy "
            f"{first['chance']['accuracy']:.3f}. `l2`: the weight decay of each, chosen by "
            "3-fold cross-validation over training episodes. `sensitivity`: the positive "
            "control, a class code of known strength planted along a random direction into "
            "the same features at the same steps, the probe fitted again: the minimum "
            "detectable effect (MDE) is how far below chance (the test split's class "
            "entropy) the probe's CE falls at the weakest code it detects (CE below chance "
            "in 95% of bootstrap resamples of the test episodes); a probe at chance rules "
            "out a linear code larger than that, no more."
        ),
        doc.table(
            [
                "seed",
                "window",
                "features",
                "dims",
                "train steps",
                "test steps",
                "CE",
                "accuracy",
                "CE, all-step std",
                "accuracy, all-step std",
                "l2",
                "sensitivity",
            ],
            rows,
        ),
        not_fitted,
        doc.Paragraph("Across seeds at rest, mean +- sd [min, max]:") if across else None,
        across,
    )


def _sensitivity(r: Inputs) -> doc.Section | None:
    """The learned probes' positive controls (``sensitivity_<kind>_<window>`` records)."""
    from preco_jax.diagnostics import sensitivity
    from preco_jax.passive.stages import SENSITIVITY_STAGES

    rows = []
    for s in r.seeds:
        for name, (kind, w) in SENSITIVITY_STAGES.items():
            rec = r.records.get(s, {}).get(name)
            if rec:
                sens = rec.get("sensitivity")
                rows.append(
                    [
                        s,
                        w,
                        kind,
                        sensitivity.describe(sens) if sens else rec["skipped"],
                        fmt(sens["base_ce"]) if sens else "n/a",
                        fmt(sens["chance"]) if sens else "n/a",
                    ]
                )
    if not rows:
        return None
    return doc.section(
        "Sensitivity: the smallest shape code the diagnostic and the MLP read",
        doc.Paragraph(
            "A class code of known strength (in standard deviations of the probe's input at "
            "the window's steps: the PreCo state for the diagnostic, the sensors for the "
            "MLP, along one random direction of its whitened variation there) planted into "
            "what the probe reads at the "
            "window's steps, the probe retrained on it under the same budget rule (inputs "
            "standardised per window, the checkpoint of best validation CE on the window); "
            "detected when its test CE lies below the test split's chance in 95% of "
            "bootstrap resamples. MDE: chance minus the CE at the weakest detected code, in "
            "nats; a probe at chance rules out a code larger than its MDE, no more. The "
            "linear probes' controls are in the table above."
        ),
        doc.table(
            ["seed", "window", "probe", "sensitivity", "unplanted CE", "chance"],
            rows,
            id="sensitivity",
        ),
    )


def _per_timestep(r: Inputs) -> doc.Section:
    rows = []
    for s in r.seeds:
        o = r.sums[s]["open_phase"]
        mm, below, pb = (
            o.get(k, {}) for k in ("mean_median_ce", "diag_ci_below", "mean_prob_better")
        )
        rows.append(
            [
                s,
                o["num_open_timesteps"],
                *(fmt(mm.get(k)) for k in KINDS),
                " / ".join(fmt(below.get(k), 2) for k in _ORDER),
                " / ".join(fmt(pb.get(k), 2) for k in _ORDER),
            ]
        )
    return doc.section(
        "Per timestep, over the modal-phase `open` steps after the first grasp",
        doc.Paragraph(
            "Mean over those timesteps of the per-timestep median CE; `CI below X`: the "
            "fraction of them where the diagnostic's 95% CI of the median lies entirely "
            "below X's; P(baseline better) as above, averaged over them."
        ),
        doc.table(
            [
                "seed",
                "open steps",
                *(f"{k} median CE" for k in KINDS),
                "CI below mlp / randlstm / lstm",
                "P(baseline better) mlp / randlstm / lstm",
            ],
            rows,
        ),
    )


def _wall_times(r: Inputs) -> doc.Section:
    stages = list(r.records[r.seeds[0]])
    joint = r.joint
    return doc.section(
        "Stage wall times (s)",
        doc.table(
            ["seed", *stages],
            [[s, *(f"{r.records[s][k]['wall_s']:.1f}" for k in stages)] for s in r.seeds],
        ),
        doc.Paragraph(f"All seeds ({', '.join(map(str, r.seeds))}) as one program:")
        if joint
        else None,
        doc.table(list(joint), [[f"{v['wall_s']:.1f}" for v in joint.values()]]) if joint else None,
    )


def _figures(r: Inputs) -> doc.Section:
    figures = []
    for s in r.seeds:
        figures += [
            doc.Figure(
                f"seed_{s}/fig4.png",
                f"Fig. 4, seed {s}: median shape CE per timestep "
                "(95% CI) of each probe against chance, CDFs of the CE at marked steps, "
                "P(baseline better) per timestep",
            ),
            doc.Figure(
                f"seed_{s}/accuracy.png",
                f"Accuracy, seed {s}: shape accuracy per "
                "timestep (all episodes and per shape), median size and yaw errors",
            ),
        ]
    return doc.section(
        "Figures",
        *figures,
        doc.Paragraph(
            "Numbers behind each figure: `seed_<s>/fig4.json`, `seed_<s>/accuracy.json`, "
            "`seed_<s>/eval/summary.json`; per-episode losses in "
            "`seed_<s>/eval/<probe>.npz`."
        ),
    )


def _episode(r: Inputs) -> doc.Section | None:
    """The rendered test episode (``--render``: ``episode0.gif``, ``episode0.json``)."""
    gif = os.path.join(r.workdir, "episode0.gif")
    if not os.path.exists(gif):
        return None
    info_path = os.path.join(r.workdir, "episode0.json")
    info = io.read_json(info_path) if os.path.exists(info_path) else None
    what = (
        "A rendered test episode"
        if info is None
        else f"Test episode {info['episode_index']} of seed {info['seed']} (shape: {info['shape']}), "
        f"rendered in {info['wall_s']:.1f} s"
    )
    return doc.section(
        "Rendered episode",
        doc.Figure("episode0.gif", what),
        doc.Figure("episode0_sheet.png", "Its frames, each with timestep, grasp phase and shape"),
    )


def _configuration(r: Inputs) -> doc.Section:
    return doc.section(
        "Configuration",
        doc.Code(json.dumps(dataclasses.asdict(r.size), indent=1, sort_keys=True), "json"),
    )


def _run(r: Inputs) -> doc.Section:
    return provenance.run_section(r.run)


SECTIONS = (
    _headline,
    _linear_probe,
    _sensitivity,
    oracle_section,
    _per_timestep,
    preco_section,
    calibration_section,
    _wall_times,
    _figures,
    _episode,
    _configuration,
    _run,
)


def build_document(r: Inputs) -> doc.Document:
    intro = []
    if r.deviations:
        changes = "; ".join(describe_deviations(r.size_name, r.deviations))
        intro.append(
            doc.Paragraph(
                f"**Deviation from the paper** (an ablation): this run changes {changes}. "
                "Everything else is the size's setting."
            )
        )
    if r.size_name != "paper":
        intro.append(
            doc.Paragraph(
                f"**Reduced-scale run** (`{r.size_name}`): far less data and training than the "
                "paper; read the numbers as a check of the pipeline at this scale, not as the "
                "paper's finding."
            )
        )
    intro.append(
        doc.Paragraph(
            f"Seeds: {', '.join(map(str, r.seeds))}. Loss: shape-class cross-entropy (nats)."
        )
    )
    sections = (f(r) for f in SECTIONS)
    return doc.Document(
        f"Passive awareness experiment (paper Fig. 4), size `{r.size_name}`",
        tuple(intro),
        tuple(s for s in sections if s is not None),
    )


def write_outputs(
    workdir: str, size_name: str, size, seeds, records, joint=None, deviations: dict | None = None
) -> dict:
    """Writes ``metrics.json``, ``report.md`` and ``report.html`` from the per-seed summaries;
    ``size`` is the ``PassiveSize`` of the run (printed in the report), ``size_name`` with
    ``deviations`` replaced; ``records[s]`` and ``joint`` are the stage records of each
    seed and of the stages run for all seeds as one program."""
    sums = {
        s: io.read_json(os.path.join(workdir, f"seed_{s}", "eval", "summary.json")) for s in seeds
    }
    for summary in sums.values():  # recomputed so a rerun picks up a changed definition
        summary["open_phase"] = evaluation.open_phase_summary(summary)
        c = len(summary.get("class_names", evaluation.SHAPE_NAMES))
        chance = summary.get("chance", {}).get("test_split_ce")
        gate = (
            verdict.grip_gate(_windows(summary).get("closed"), c, chance)
            if "closed" in _windows(summary)
            else None
        )
        summary["verdicts"] = {
            w: verdict.headline_verdict(
                o, c, window=w, control=summary.get("control"), gate=gate, chance=chance
            )
            for w, o in _windows(summary).items()
            if w in verdict.VERDICT_WINDOWS
        }
        summary["verdict"] = summary["verdicts"]["rest"]
    for s, summary in sums.items():
        for w, v in summary["verdicts"].items():
            rec = (records.get(s, {}).get(f"sensitivity_diagnostic_{w}") or {}).get("sensitivity")
            if rec:
                summary["verdicts"][w] = verdict.with_sensitivity(v, rec)
        summary["verdict"] = summary["verdicts"]["rest"]
    metrics = io.to_jsonable(
        {**_metrics(size_name, seeds, sums, records), "deviations": dict(deviations or {})}
    )
    io.write_json(os.path.join(workdir, "metrics.json"), metrics)
    inputs = Inputs(
        workdir,
        size_name,
        size,
        list(seeds),
        sums,
        records,
        joint,
        provenance.run_info(),
        dict(deviations or {}),
    )
    doc.write(build_document(inputs), workdir)
    return metrics
