"""The orientation experiment's outputs: Fig. 10 per seed, ``metrics.json``, ``report.md``
and ``report.html`` (one ``report_doc.Document``, two renderings).

Both are written from each seed's ``eval/summary.json`` (``diagnostics/orientation.py``),
so a rerun rewrites them without retraining. The report says in words what the result is
at the polar step (40: the hand open again after the first grasp, where only memory can
know the orientation) and at the last step: the median angular errors of the PreCo
diagnostic, the memoryless sensor MLP and the LSTM with their 95% bands, against the 90
degrees of a guess, and the bootstrap probability that the model features fail to improve
on the sensors.
"""

from __future__ import annotations

import os

import numpy as np

from preco_jax import io, overrides, provenance
from preco_jax import report_doc as doc
from preco_jax.shadow.sizes import get_size, resolve

CHANCE_DEG = 90.0  # median |error| of a uniform guess
_LABELS = {"diagnostic": "PreCo states", "mlp": "sensors (MLP)", "lstm": "sensors (LSTM)"}
_COLORS = {"diagnostic": "C0", "mlp": "C1", "lstm": "C2"}


def draw_figure(root: str, size_name: str, seed: int) -> dict:
    """``fig10.png``: median error and P(fail) against time, polar plots at the polar step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = io.read_json(os.path.join(root, "eval", "summary.json"))
    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(2, 2, 1)
    for kind, v in s["kinds"].items():
        t = np.arange(len(v["median"]))
        ax.plot(t, v["median"], color=_COLORS[kind], label=_LABELS[kind])
        ax.fill_between(t, v["lo"], v["hi"], color=_COLORS[kind], alpha=0.25)
    ax.axhline(CHANCE_DEG, color="gray", ls=":", label="guess")
    ax.axvline(s["polar_step"], color="k", lw=0.5)
    ax.set(ylabel="median angular error (deg)", ylim=(0, 180))
    ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 2, 3)
    t = np.arange(len(s["p_fail"]))
    ax.plot(t, s["p_fail"], color="C3")
    ax.fill_between(t, s["p_fail_lo"], s["p_fail_hi"], color="C3", alpha=0.25)
    ax.set(xlabel="timestep", ylabel="P(model fails to improve)", ylim=(0, 1))
    for j, kind in enumerate(("mlp", "diagnostic")):
        p = s["polar"][kind]
        ax = fig.add_subplot(2, 2, 2 + 2 * j, projection="polar")
        ax.set_theta_zero_location("N")  # the truth, rotated to vertical
        for a in p["relative"]:
            ax.plot([a, a], [0, 1], color="green", lw=0.8)
        for c, ls in ((p["cone50"], "-"), (p["cone75"], "--")):
            for sign in (1, -1):
                ax.plot([sign * c, sign * c], [0, 1.05], color="red", ls=ls)
        ax.set(yticks=[], title=f"{_LABELS[kind]}, step {s['polar_step']}")
    fig.suptitle(
        f"shadow orientation, size {size_name}, seed {seed} (n={s['num_episodes']} test episodes)"
    )
    fig.tight_layout()
    fig.savefig(os.path.join(root, "fig10.png"), dpi=90)
    plt.close(fig)
    return {}


def _at(summary: dict, t: int) -> dict:
    out = {k: {q: v[q][t] for q in ("median", "lo", "hi")} for k, v in summary["kinds"].items()}
    return {
        "errors_deg": out,
        "p_fail": summary["p_fail"][t],
        "p_fail_band": [summary["p_fail_lo"][t], summary["p_fail_hi"][t]],
    }


def verdict(at: dict) -> str:
    """One sentence: do the PreCo states beat the sensors here?"""
    e = at["errors_deg"]
    d, m = e["diagnostic"], e["mlp"]
    nums = (
        f"median error {d['median']:.1f} deg [{d['lo']:.1f}, {d['hi']:.1f}] from the PreCo "
        f"states vs {m['median']:.1f} [{m['lo']:.1f}, {m['hi']:.1f}] from the sensors, "
        f"P(fail) {at['p_fail']:.2f}"
    )
    if at["p_fail"] < 0.05:
        return f"the PreCo states know the orientation better than the sensors ({nums})"
    if at["p_fail"] > 0.95:
        return f"the PreCo states know the orientation worse than the sensors ({nums})"
    return f"no clear difference between the PreCo states and the sensors ({nums})"


def _sensitivity_line(sens: dict) -> str:
    """The linear readers' positive control at the polar step, in words."""
    parts = []
    for name, label in (("preco_state", "PreCo states"), ("sensors", "sensors")):
        m = sens[name]
        found = (
            f"a planted code is found from {m['mde_strength']:g} std (MDE {m['mde_deg']:.1f} deg)"
            if m["mde_strength"] is not None
            else "no planted code up to the strongest is found"
        )
        own = "beats" if m["base_p_detect"] >= 0.95 else "does not beat"
        parts.append(
            f"{label}: median error {m['base_error_deg']:.1f} deg [{m['base_error_lo']:.1f}, "
            f"{m['base_error_hi']:.1f}], {own} the constant guess ({m['chance_deg']:.1f} deg); "
            f"{found}"
        )
    return f"Linear readers at step {sens['step']} (positive control): " + "; ".join(parts) + "."


def write_outputs(
    workdir: str, size_name: str, seeds, records: dict, joint: dict, deviations=None
) -> dict:
    """``metrics.json``, ``report.md`` and ``report.html`` from the seeds' summaries; returns
    the metrics. ``deviations``: ``{path: value}`` the run changed in its size."""
    per = {}
    for s in seeds:
        summary = io.read_json(os.path.join(workdir, f"seed_{s}", "eval", "summary.json"))
        steps = {"polar_step": summary["polar_step"], "last_step": len(summary["p_fail"]) - 1}
        per[str(s)] = {name: {"step": t, **_at(summary, t)} for name, t in steps.items()}
        per[str(s)]["polar_cones_deg"] = {
            k: [float(np.rad2deg(p["cone50"])), float(np.rad2deg(p["cone75"]))]
            for k, p in summary["polar"].items()
        }
        per[str(s)]["num_test_episodes"] = summary["num_episodes"]
        sens = os.path.join(workdir, f"seed_{s}", "eval", "sensitivity.json")
        if os.path.exists(sens):
            per[str(s)]["sensitivity"] = io.read_json(sens)
    # The probes' training steps chosen on validation, per seed (absent in runs before it).
    selected = {
        k[len("probe_") :]: v["selected_step"]
        for k, v in joint.items()
        if k.startswith("probe_") and "selected_step" in v
    }
    metrics = {
        "size": size_name,
        "seeds": list(seeds),
        "per_seed": per,
        "preco_test_loss": joint["train_preco"].get("test_loss"),
        "wall_s": {k: v["wall_s"] for k, v in joint.items()},
        "probe_selected_step": selected,
        "deviations": dict(deviations or {}),
    }
    io.write_json(os.path.join(workdir, "metrics.json"), metrics)
    intro = [
        doc.Paragraph(
            "Question: after a grasp of the wedge, do the frozen PreCo states know the turntable's "
            "orientation better than the raw sensors of the same frame? Errors are the median "
            f"|angle error| over the test episodes (a guess: {CHANCE_DEG:.0f} deg); brackets are "
            "95% bootstrap bands; P(fail) is the bootstrap probability that the PreCo states' "
            "median error is not below the sensors'. The LSTM on the sensors is the upper bound."
        )
    ]
    size = resolve(size_name, deviations)
    chosen = [f"{_LABELS[k]} {', '.join(map(str, v))}" for k, v in selected.items()]
    intro.append(
        doc.Paragraph(
            f"Each probe trains up to {size.probe_steps} steps; its training length is chosen "
            f"on validation episodes ({size.probe_val_fraction:.0%} of the training episodes, "
            f"scored every {size.probe_eval_every} steps by the squared error of (sin, cos) "
            "over all steps), the same rule for the PreCo states and the sensors"
            + (f"; steps chosen per seed: {'; '.join(chosen)}." if chosen else ".")
        )
    )
    intro.append(
        doc.Paragraph(
            "The turntable slips under a firm grasp (by up to 10-20 degrees, unrecorded: the "
            "labels keep the drawn orientation), as the paper's did."
            if size.slip
            else "The turntable holds its orientation (slip off)."
        )
    )
    if deviations:
        changes = "; ".join(
            overrides.describe(get_size(size_name), deviations, f"size `{size_name}`")
        )
        intro.append(doc.Paragraph(f"Deviation from the size (an ablation): {changes}."))
    if size_name == "smoke":
        intro.append(
            doc.Paragraph(
                "Smoke size: a pipeline check on a handful of episodes and "
                "training steps; its numbers say nothing about awareness."
            )
        )
    sections = []
    for s in seeds:
        o = per[str(s)]
        items = []
        for name, what in (
            ("polar_step", "hand open after the first grasp"),
            ("last_step", "the last frame"),
        ):
            at = o[name]
            lstm = at["errors_deg"]["lstm"]
            items.append(
                f"Step {at['step']} ({what}): {verdict(at)}; LSTM "
                f"{lstm['median']:.1f} deg [{lstm['lo']:.1f}, {lstm['hi']:.1f}]."
            )
        cones = ", ".join(
            f"{_LABELS[k]} {a:.0f} / {b:.0f} deg" for k, (a, b) in o["polar_cones_deg"].items()
        )
        items.append(f"50 / 75 percentile error cones at step {o['polar_step']['step']}: {cones}.")
        if "sensitivity" in o:
            items.append(_sensitivity_line(o["sensitivity"]))
        sections.append(
            doc.section(
                f"Seed {s} ({o['num_test_episodes']} test episodes)",
                doc.Bullets(tuple(items)),
                doc.Figure(
                    f"seed_{s}/fig10.png",
                    f"Fig. 10, seed {s}: median angular error per "
                    "step with 95% bands, and the predicted angles at the polar step rotated "
                    "so that the truth points up, with the 50 and 75 percentile cones",
                ),
            )
        )
    sections.append(provenance.run_section(provenance.run_info()))
    title = f"Turntable orientation (paper Sec. 7, Fig. 10), size {size_name}"
    doc.write(doc.Document(title, tuple(intro), tuple(sections)), workdir)
    return metrics
