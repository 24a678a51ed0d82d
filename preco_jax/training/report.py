"""The report of a ``train_preco`` run: ``report.md`` and ``report.html`` in its workdir.

One ``report_doc.Document`` from each seed's ``model_eval.report`` record (its ``eval.json``):
the test NLL per horizon against the persistence and marginal baselines, the filtered
one-step NLL by sensor kind, each seed's figure, and the run's provenance.
"""

from __future__ import annotations

import os

from preco_jax import provenance
from preco_jax import report_doc as doc


def _f(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def write(workdir: str, config, evals: dict, eval_dirs: dict) -> tuple[str, str]:
    """Writes the report; returns the paths of ``report.md`` and ``report.html``.

    Args:
      workdir: the run's folder (the figures' paths are made relative to it).
      config: the run's ``PreCoConfig`` (its preset fields are listed).
      evals: ``{seed: model_eval.report(...) record}``; eval_dirs: ``{seed: folder of its
        eval.png}``.
    """
    if not evals:
        raise ValueError("training report: no seed's evaluation to report")
    first = next(iter(evals.values()))
    ks = sorted({0, len(first["horizon"]) - 1})
    horizon_rows = [
        [
            s,
            first["horizon"][k],
            _f(r["model_nll_per_horizon"][k]),
            _f(r["persistence_nll_per_horizon"][k]),
            _f(r["marginal_nll_per_horizon"][k]),
        ]
        for s, r in evals.items()
        for k in ks
    ]
    group_rows = [
        [s, g, v["dims"], _f(v["model"]), _f(v["persistence"]), v["dims_model_better"]]
        for s, r in evals.items()
        for g, v in r["one_step_by_group"].items()
    ]
    better = [
        s
        for s, r in evals.items()
        if r["model_nll_per_horizon"][0] < r["persistence_nll_per_horizon"][0]
    ]
    intro = (
        doc.Paragraph(
            f"The trained PreCo on {first['num_test_episodes']} held-out test episodes per seed "
            f"(seeds {', '.join(map(str, evals))}). At horizon 1 the model's "
            f"test NLL is below persistence's for {len(better)} of {len(evals)} seed(s). NLL in "
            "nats per sensor dimension; lower is better."
        ),
    )
    sections = (
        doc.section(
            "Test NLL per horizon against the baselines",
            doc.table(
                ["seed", "horizon", "PreCo", "persistence", "marginal"], horizon_rows, id="headline"
            ),
        ),
        doc.section(
            "Filtered one-step NLL by sensor kind",
            doc.table(
                ["seed", "kind", "dims", "PreCo", "persistence", "dims PreCo better"], group_rows
            ),
        ),
        doc.section(
            "Figures",
            *(
                doc.Figure(
                    os.path.relpath(os.path.join(eval_dirs[s], "eval.png"), workdir),
                    f"Seed {s}: a test episode filtered then rolled out open-loop (mean "
                    "and 5-95% band vs actual), and test NLL per horizon vs the baselines",
                )
                for s in evals
            ),
        ),
        doc.section("Configuration", doc.Code(config.to_json(), "json")),
        provenance.run_section(provenance.run_info()),
    )
    return doc.write(doc.Document("PreCo training run", intro, sections), workdir)
