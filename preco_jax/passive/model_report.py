"""The passive report's sections on the PreCo model itself: its one-step NLL by sensor kind,
the calibration of its open-loop predictions (``training/calibration.py``) and the oracle
check (``diagnostics/oracle.py``): does the loss ask it to remember the shape?"""

from __future__ import annotations

from preco_jax import report_doc as doc
from preco_jax.passive.report_common import Inputs, fmt, spread, spread_cell


def preco_section(r: Inputs) -> doc.Section:
    rows = [
        [s, g, v["dims"], fmt(v["model"]), fmt(v["persistence"]), v["dims_model_better"]]
        for s in r.seeds
        for g, v in r.records[s].get("eval_preco", {}).get("one_step_by_group", {}).items()
    ]
    figures = [
        doc.Figure(
            f"seed_{s}/preco_eval/eval.png",
            f"PreCo evaluation, seed {s}: one "
            "test episode filtered to T/3 then rolled out open-loop (mean and 5-95% "
            "band vs actual), and test NLL per horizon vs persistence and a "
            "marginal Gaussian",
        )
        for s in r.seeds
    ]
    return doc.section(
        "PreCo model: filtered one-step test NLL (nats/dim) by sensor kind vs persistence",
        doc.table(["seed", "kind", "dims", "PreCo", "persistence", "dims PreCo better"], rows),
        *figures,
    )


def calibration_section(r: Inputs) -> doc.Section | None:
    """Coverage of the 90% intervals and NLL of open-loop predictions per sensor group
    (``calibrate_preco`` records), against the goal of 85-95% at every horizon."""
    seeds, records = r.seeds, r.records
    have = [s for s in seeds if "groups" in records.get(s, {}).get("calibrate_preco", {})]
    if not have:
        return None
    first = records[have[0]]["calibrate_preco"]
    ks = " / ".join(map(str, first["table_horizons"]))
    lo, hi = first["goal_range"]

    def groups(s):  # the JSON record's keys are sorted: "all" goes last again
        return sorted(
            records[s]["calibrate_preco"]["groups"].items(), key=lambda gv: gv[0] == "all"
        )

    rows = []
    for s in have:
        for g, v in groups(s):
            cells = [
                " / ".join(fmt(x, p) for x in xs)
                for xs, p in (
                    (v["coverage90"], 3),
                    (v["persistence_coverage90"], 3),
                    (v["nll"]["model"], 2),
                    (v["nll"]["persistence"], 2),
                    (v["nll"]["marginal"], 2),
                )
            ]
            rows.append(
                [
                    s,
                    g,
                    v["dims"],
                    cells[0],
                    f"{fmt(v['coverage90_min'])}-{fmt(v['coverage90_max'])} ({v['worst_horizon']})",
                    *cells[1:],
                    "yes" if v["goal_met"] else "no",
                ]
            )
    goals = []
    for s in have:
        met = [g for g, v in groups(s) if v["goal_met"]]
        missed = [
            f"{g} ({fmt(v['coverage90_min'])}-{fmt(v['coverage90_max'])}, worst at "
            f"k={v['worst_horizon']})"
            for g, v in groups(s)
            if not v["goal_met"]
        ]
        goals.append(
            doc.Paragraph(
                f"**Calibration goal, seed {s}**: met for "
                f"{', '.join(met) or 'no group'}; not met for "
                f"{', '.join(missed) or 'no group'}."
            )
        )
    figures = [
        doc.Figure(f"seed_{s}/preco_eval/{name}.png", f"{caption}, seed {s}")
        for s in have
        for name, caption in (
            ("coverage", "Coverage of the 50/90/95% intervals per horizon and group"),
            ("reliability", "Reliability: nominal vs observed coverage"),
            ("pit", "PIT histograms (flat when calibrated)"),
            ("bands", "Predicted bands against the truth over the horizon"),
        )
    ]
    return doc.section(
        f"PreCo model: calibration of open-loop predictions, horizons 1..{first['horizon']}",
        doc.Paragraph(
            f"From every {first['stride']}-th filtered state of each test episode "
            f"({first['num_starts']} starts x {first['num_test_episodes']} episodes), the "
            "predictor runs open-loop on the recorded actions; each predicted sensor "
            "mixture's central 90% interval (its 5% and 95% quantiles, by bisection on its "
            "CDF) should hold the recorded value 90% of the time. "
            f"**Goal: 90% intervals cover {lo:.0%}-{hi:.0%} at every horizon**, in each "
            "sensor group. Persistence's 90% Gaussian interval for comparison; NLL in "
            f"nats/dim. Cells list horizons k = {ks}."
        ),
        doc.table(
            [
                "seed",
                "group",
                "dims",
                "90% coverage",
                "range over all k (worst k)",
                "persistence coverage",
                "NLL PreCo",
                "NLL persistence",
                "NLL marginal",
                "goal met",
            ],
            rows,
        ),
        *goals,
        *figures,
        doc.Paragraph("Tables at every horizon and level: `seed_<s>/preco_eval/calibration.json`."),
    )


def gain_cell(g: dict, key: str = "gain") -> str:
    return f"{g[key]:+.3f} [{g[key + '_lo']:+.3f}, {g[key + '_hi']:+.3f}]"


def oracle_reading(rec: dict) -> str:
    """One sentence of what a seed's ``oracle_check`` record says (``diagnostics.oracle``)."""
    from preco_jax.diagnostics.oracle import memory_bound

    w = rec["windows"]
    if not w["regrasp"]["pairs"]:
        return "no test pair runs from a gap into a regrasp, so the check is not possible here."
    rg, every = w["regrasp"]["groups"]["all"], w["all"]["groups"]["all"]
    text = (
        f"told the shape, the model's NLL on the gap-to-regrasp pairs drops by "
        f"{gain_cell(rg)} nats/sensor, {gain_cell(rg, 'excess')} beyond its drop on all "
        f"pairs ({every['gain']:+.3f}); those pairs are {100 * w['regrasp']['share']:.1f}% of "
        f"the loss's pairs, so a perfect shape memory would lower the training loss by about "
        f"{memory_bound(rec):+.4f} nats/sensor"
    )
    if rg["excess_lo"] > 0:
        return text + " (CI over test episodes: positive)."
    if rg["excess_hi"] < 0:
        return (
            text + " (CI over test episodes: negative, the label helps less there than elsewhere)."
        )
    return text + " (CI over test episodes: includes zero)."


def oracle_across_seeds(recs: list[dict]) -> str:
    """What the seeds' ``oracle_check`` records say together: the CIs above cover test
    episodes only, and two separately trained models also differ by training noise."""
    from preco_jax.diagnostics.oracle import memory_bound

    ex = [
        r["windows"]["regrasp"]["groups"]["all"] for r in recs if r["windows"]["regrasp"]["pairs"]
    ]
    if len(ex) < 2:
        return ""
    bound = spread([memory_bound(r) for r in recs])
    head = (
        f"Across {len(ex)} seeds, the regrasp excess is {spread_cell(spread([e['excess'] for e in ex]))} "
        f"nats/sensor and the memory estimate {spread_cell(bound, 4)} nats/sensor of the "
        "training loss: "
    )
    if all(e["excess_lo"] > 0 for e in ex):
        return head + "positive in every seed, so the loss does reward remembering the shape."
    if all(e["excess_hi"] < 0 for e in ex):
        return head + "negative in every seed: no sign that remembering the shape pays."
    return (
        head + "the seeds disagree, so training noise between two models outweighs what "
        "the shape is worth on these pairs: the loss gives no consistent reason to remember."
    )


def oracle_section(r: Inputs) -> doc.Section | None:
    """The plain vs oracle table of the ``oracle_check`` records, when the run has them."""

    seeds, records = r.seeds, r.records
    have = [s for s in seeds if records.get(s, {}).get("oracle_check")]
    if not have:
        return None
    first = records[have[0]]["oracle_check"]
    rows = [
        [
            s,
            w,
            e["pairs"],
            f"{e['share']:.3f}",
            g,
            v["dims"],
            fmt(v["plain"]),
            fmt(v["oracle"]),
            gain_cell(v),
            gain_cell(v, "excess") if w != "all" else "-",
        ]
        for s in have
        for w, e in records[s]["oracle_check"]["windows"].items()
        for g, v in e["groups"].items()
    ]
    across = oracle_across_seeds([records[s]["oracle_check"] for s in have])
    across = doc.Paragraph(f"**Across seeds**: {across}") if across else None
    return doc.section(
        "Does the loss ask for memory? The oracle check",
        doc.Paragraph(
            "The same PreCo, trained the same way, but told the true shape (a one-hot appended "
            "to every action: it never needs to remember it). Held-out NLL (nats per sensor) "
            f"of the K = {first['num_steps']} step open-loop predictions the overshooting loss "
            "scores, on the pairs (s, s+k) that run from before the first contact into the "
            "first grasp (`approach`: nothing to remember yet), from a no-contact gap into "
            f"the next grasp (`regrasp`, gaps of at least {first['min_gap']} steps: where a "
            "shape memory would pay), and on all pairs. gain = plain - oracle [95% bootstrap "
            "CI over test episodes]. Two separately trained models differ everywhere by their "
            "training noise, so `excess` = the window's gain minus the all-pairs gain "
            "(bootstrapped jointly) is what the label is worth there; `share`: the window's "
            "fraction of all pairs. The CIs cover test episodes, not training seeds: read "
            "them beside the spread over seeds."
        ),
        doc.table(
            [
                "seed",
                "window",
                "pairs",
                "share",
                "group",
                "dims",
                "plain",
                "oracle",
                "gain",
                "excess",
            ],
            rows,
        ),
        *(
            doc.Paragraph(f"**Seed {s}**: {oracle_reading(records[s]['oracle_check'])}")
            for s in have
        ),
        across,
    )
