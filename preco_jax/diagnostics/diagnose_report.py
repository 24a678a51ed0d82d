"""``experiments.diagnose``'s outputs: ``metrics.json``, ``report.md`` and ``report.html``
from the suite's summary (``eval/summary.json``) and stage records (``diagnose.py``).

``metrics["windows"][W][P]`` holds probe P's ``median_ce`` (the median over test episodes of
each episode's mean shape CE over its steps of window W) with its 95% bootstrap band
(``lo``, ``hi``; the linear readers have none), for W in ``rest``, ``release``, ``closed``,
``all`` and P in ``diagnostic``, ``mlp``, ``lstm``, ``randlstm``, ``linear`` (the logistic
reader of the PreCo state), plus ``linear_state_pcs`` (of its leading principal
components), ``linear_sensors`` and ``linear_sensor_group``.
"""

from __future__ import annotations

import os

import numpy as np

from preco_jax import io
from preco_jax import report_doc as doc
from preco_jax.diagnostics import evaluation, verdict
from preco_jax.diagnostics.probes import KINDS
from preco_jax.diagnostics.sensitivity import describe
from preco_jax.diagnostics.suite import SENSITIVITY_KINDS
from preco_jax.diagnostics.windows import WINDOW_DESCRIPTIONS, WINDOWS

REPORT_WINDOWS = (*WINDOWS, "all")
PROBES = (*KINDS, "linear")

_LINEAR = {
    "linear": "preco_state",
    "linear_state_pcs": "preco_state_pca",
    "linear_sensors": "sensors",
    "linear_sensor_group": "sensor_group",
}


def _fmt(v, p: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{p}f}"


def _windows(summary: dict, records: dict) -> dict:
    out = {}
    for w in REPORT_WINDOWS:
        o = summary["windows"].get(w) or {}
        row = {
            k: {"median_ce": v["median"], "lo": v["lo"], "hi": v["hi"]}
            for k, v in (o.get("median_ce") or {}).items()
        }
        feats = (records.get(f"linear_{w}") or {}).get("features", {})
        for name, key in _LINEAR.items():
            if key in feats:
                row[name] = {
                    "median_ce": feats[key].get("median_episode_ce"),
                    "mean_step_ce": feats[key].get("ce"),
                }
        for p in PROBES:  # a window without steps still names every probe
            row.setdefault(p, {"median_ce": None})
        out[w] = {
            **row,
            "num_episodes": o.get("num_episodes", 0),
            "num_steps": o.get("num_steps", 0),
            "prob_better": o.get("prob_better", {}),
        }
    return out


def _sensitivity(records: dict) -> dict:
    out = {}
    for w in WINDOWS:
        row = {}
        for kind in SENSITIVITY_KINDS:
            rec = records.get(f"sensitivity_{kind}_{w}") or {}
            row[kind] = rec.get("sensitivity") or {"skipped": rec.get("skipped", "not measured")}
        feats = (records.get(f"linear_{w}") or {}).get("features", {})
        for name, key in _LINEAR.items():
            if "sensitivity" in feats.get(key, {}):
                row[name] = feats[key]["sensitivity"]
        out[w] = row
    return out


def _verdicts(summary: dict, sens: dict, num_classes: int) -> tuple[dict, dict]:
    chance = summary.get("chance", {}).get("test_split_ce")
    gate = verdict.grip_gate(summary["windows"].get("closed"), num_classes, chance)
    out = {}
    for w in verdict.VERDICT_WINDOWS:
        v = verdict.headline_verdict(
            summary["windows"][w],
            num_classes,
            window=w,
            control=summary.get("control"),
            gate=gate,
            chance=chance,
        )
        d = sens.get(w, {}).get("diagnostic", {})
        if "mde" in d:
            v = verdict.with_sensitivity(v, d)
        out[w] = v
    return gate, out


def metrics_of(ident: dict, summary: dict, records: dict, chance_split: float) -> dict:
    sens = _sensitivity(records)
    c = len(summary.get("class_names", evaluation.SHAPE_NAMES))
    gate, verdicts = _verdicts(summary, sens, c)
    return io.to_jsonable(
        {
            "identity": ident,
            "num_test_episodes": summary["num_episodes"],
            "chance": {"ce": float(np.log(c)), "test_split_ce": chance_split},
            "loss": "shape-class cross-entropy (nats): median over test episodes of each episode's "
            "mean over its steps of the window",
            "window_descriptions": {**WINDOW_DESCRIPTIONS, "all": "all: every step of the episode"},
            "windows": _windows(summary, records),
            "sensitivity": sens,
            "gate": gate,
            "verdicts": verdicts,
            "selected": {k: records[f"probe_{k}"].get("selected") for k in KINDS},
        }
    )


def _cell(v: dict | None) -> str:
    if not v or v.get("median_ce") is None:
        return "n/a"
    if "lo" in v:
        return f"{v['median_ce']:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"
    return f"{v['median_ce']:.3f}"


def document(m: dict) -> doc.Document:
    ident = m["identity"]
    intro = (
        doc.Paragraph(
            f"Data `{ident['data']}` ({m['num_test_episodes']} test episodes, split by seed "
            f"{ident['seed']}, test fraction {ident['test_fraction']:.3g}); PreCo `{ident['preco']}` "
            f"({ident['preco_model']}, step {ident['preco_step']}); probes under the `{ident['size']}` "
            f"size's settings. Loss: {m['loss']}. Chance: ln 3 = {m['chance']['ce']:.3f}; the test "
            f"split's class frequencies give {m['chance']['test_split_ce']:.4f}."
        ),
    )
    headline = doc.section(
        "Shape cross-entropy by window",
        doc.Paragraph(
            "; ".join(m["window_descriptions"][w] for w in REPORT_WINDOWS) + ". "
            "Median over test episodes [95% bootstrap CI of the median]; the linear "
            "readers (logistic regression fitted at the window's steps) without a CI."
        ),
        doc.table(
            [
                "window",
                "episodes",
                *PROBES,
                "linear (state PCs)",
                "linear (sensors)",
                "linear (best sensor group)",
            ],
            [
                [
                    w,
                    m["windows"][w]["num_episodes"],
                    *(_cell(m["windows"][w].get(p)) for p in PROBES),
                    _cell(m["windows"][w].get("linear_state_pcs")),
                    _cell(m["windows"][w].get("linear_sensors")),
                    _cell(m["windows"][w].get("linear_sensor_group")),
                ]
                for w in REPORT_WINDOWS
            ],
            id="windows",
        ),
    )
    rows = []
    for w in WINDOWS:
        for name, s in m["sensitivity"][w].items():
            rows.append(
                [
                    w,
                    name,
                    s.get("skipped") or describe(s),
                    _fmt(s.get("base_ce")),
                    _fmt(s.get("chance")),
                ]
            )
    sens = doc.section(
        "Sensitivity: the smallest shape code each probe reads",
        doc.Paragraph(
            "A class code of known strength (in standard deviations of the probe's "
            "input at the window's steps along one random direction of its whitened "
            "variation) planted into "
            "what the probe reads at those steps, the probe retrained on it under the "
            "same budget rule; detected when its test CE lies below the test split's "
            "chance in 95% of bootstrap resamples. MDE: chance minus the CE at the "
            "smallest detected strength, in nats. A probe at chance can claim no code "
            "larger than its MDE."
        ),
        doc.table(
            ["window", "probe", "sensitivity", "unplanted CE", "chance"], rows, id="sensitivity"
        ),
    )
    verdict_sec = doc.section(
        "Gate and verdict",
        doc.Paragraph(f"**Gate** (closed steps): {m['gate']['sentence']}"),
        *(
            doc.Paragraph(f"**Verdict, {w} window**: {v['sentence']}")
            for w, v in m["verdicts"].items()
        ),
    )
    sel_rows = [
        [k, sel, ", ".join(map(str, r["step"])), ", ".join(_fmt(v) for v in r["val_ce"])]
        for k, s in m["selected"].items()
        if s
        for sel, r in s.items()
    ]
    selection = doc.section(
        "Budget rule: the checkpoint each window reads",
        doc.Paragraph(
            "Each probe is scored on validation episodes (held out of the training "
            "split) during training; the window's numbers above use the checkpoint "
            "of best validation CE on that window's steps."
        ),
        doc.table(["probe", "selection", "step", "validation CE"], sel_rows, id="selection"),
    )
    return doc.Document("Diagnostic suite", intro, (verdict_sec, headline, sens, selection))


def write(workdir: str, ident: dict, summary: dict, records: dict, settings) -> dict:
    """Writes ``metrics.json``, ``report.md`` and ``report.html``; returns the metrics."""
    m = metrics_of(ident, summary, records, summary["chance"]["test_split_ce"])
    io.write_json(os.path.join(workdir, "metrics.json"), m)
    doc.write(document(m), workdir)
    return m
