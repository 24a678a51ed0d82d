"""What one model does under other objectives (paper Section 6.4, Figs. 7-9).

One model (the paper's AxEnt) plans each objective of ``OBJECTIVES`` by MPC, without added
noise, on the same N targets (``planning.plan_episodes``):

  max_entropy    C = -sum_i H_2(f_i)   the exploration objective it was trained with
  min_entropy    C = +sum_i H_2(f_i)   its negation: keep future sensations predictable
  max_fingertip  C = -sum_{tips} E[f]  the Fig. 5 task

and is measured per objective over ``x_1 .. x_{T-1}`` (``planning.episode_stats``): the
contact rate (fraction of steps in contact with the target) and the fingertip reward R,
each a mean over kept episodes with a 95% bootstrap interval over episodes.

The paper's expectation, in contact rates ``c`` and rewards ``R``: minimising entropy pulls
the hand away from the target, ``c(min_entropy) < c(max_entropy)``; maximising fingertip
pressure grasps it, ``c(min_entropy) < c(max_fingertip)`` and ``R(max_fingertip)`` above
both others. ``verdict`` checks each as non-overlapping intervals (``stats.compare``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import jax
import numpy as np

from preco_jax import io
from preco_jax import report_doc as doc
from preco_jax.active import stats
from preco_jax.active.planning import EvalConfig, episode_stats, plan_episodes, save_figure
from preco_jax.control import mpc_run
from preco_jax.model.preco import PreCo

OBJECTIVES = mpc_run.OBJECTIVES  # ("max_entropy", "min_entropy", "max_fingertip")
# (what, objective a, objective b): the paper expects a's interval entirely above b's.
EXPECTATIONS = (
    ("contact_rate", "max_entropy", "min_entropy"),
    ("contact_rate", "max_fingertip", "min_entropy"),
    ("reward", "max_fingertip", "max_entropy"),
    ("reward", "max_fingertip", "min_entropy"),
)
EXPECTATION_TEXT = (
    "The paper (Section 6.4) expects minimising entropy to make the hand pull away from the "
    "target (less contact than maximising entropy, which plays with it) and maximising "
    "fingertip pressure to grasp it (more contact than minimising entropy, and the most "
    "fingertip reward of the three)."
)


def _gif(env, targets, traj, path: str) -> None:
    from envs import render

    target = jax.tree.map(lambda x: x[0], targets)
    frames = render.episode_frames(env, target, np.asarray(traj.actions[0]), every=2)
    render.write_gif(path, frames, fps=1 / (2 * env.dt))


def plot_rates(result: dict, path: str) -> None:
    """Contact rate and fingertip reward per objective, means with their 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["objectives"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key, label in (
        (axes[0], "contact_rate", "contact rate (fraction of steps)"),
        (axes[1], "reward", "fingertip reward per episode"),
    ):
        m = [result["objectives"][o][key] for o in names]
        mean = np.array([np.nan if v["mean"] is None else v["mean"] for v in m])
        lo = np.array([np.nan if v["mean"] is None else v["ci"][0] for v in m])
        hi = np.array([np.nan if v["mean"] is None else v["ci"][1] for v in m])
        ax.bar(range(len(names)), mean, color=["tab:orange", "tab:blue", "tab:red"][: len(names)])
        ax.errorbar(range(len(names)), mean, yerr=[mean - lo, hi - mean], fmt="none", color="k")
        ax.set_xticks(range(len(names)), names)
        ax.set_ylabel(label)
    axes[0].set_ylim(0, 1)
    fig.suptitle(
        f"One model, three objectives, {result['config']['num_episodes']} targets "
        "(95% CI over episodes)",
        fontsize=10,
    )
    save_figure(fig, path)


def verdict(result: dict) -> dict:
    """``code`` (agrees / disagrees / inconclusive), ``checks`` (one per ``EXPECTATIONS``
    row: above / below / overlap) and a ``sentence``."""
    obj = result["objectives"]
    checks, parts = [], []
    for key, a, b in EXPECTATIONS:
        ca, cb = obj[a][key], obj[b][key]
        rel = stats.compare(ca["ci"], cb["ci"])  # missing (None) intervals: overlap
        checks.append({"what": key, "a": a, "b": b, "relation": rel})
        word = {"above": "lies above", "below": "lies below (reversed)", "overlap": "overlaps"}[rel]
        what = "contact rate" if key == "contact_rate" else "fingertip reward"
        parts.append(
            f"{what} of {a} {stats.fmt_ci(ca['mean'], *ca['ci'])} {word} "
            f"{b}'s {stats.fmt_ci(cb['mean'], *cb['ci'])}"
        )
    rels = [c["relation"] for c in checks]
    if all(r == "above" for r in rels):
        code, lead = "agrees", "The measured intervals agree with the paper's expectation"
    elif any(r == "below" for r in rels):
        code, lead = "disagrees", "The measured intervals disagree with the paper's expectation"
    else:
        code, lead = (
            "inconclusive",
            ("The measurement is inconclusive about the paper's expectation (intervals overlap)"),
        )
    return {"code": code, "checks": checks, "sentence": f"{lead}: " + "; ".join(parts) + "."}


def behaviours(
    preco: PreCo, params, env, config: EvalConfig, out: str, log: Callable[[str], None] = print
) -> dict:
    """Plans every objective of ``OBJECTIVES`` with one model on the same targets.

    Args:
      preco, params: the model (e.g. an AxEnt one) and its weights.
      env: the MPL hand.
      config: the evaluation settings; with ``evaluate``'s, this max_fingertip run is the
        same program on the same targets as that model's entry there (identical episodes).
      out: folder for ``behaviours.json``, ``behaviour_rates.png``,
        ``planned_vs_realised_<objective>.png`` and, where OpenGL is available,
        ``episode0_<objective>.gif`` (episode 0 replayed on C MuJoCo).
    Returns:
      JSON-ready dict: ``config``; ``objectives[name]``: ``contact_rate`` and ``reward``
      (``mean``, ``ci``, ``per_episode``), ``num_episodes`` kept, ``num_dropped``,
      ``figures`` (paths relative to ``out``); ``verdict``; ``gif_skipped`` (why, or None).
    """
    from envs import render

    os.makedirs(out, exist_ok=True)
    gl_ok, gl_reason = render.gl_available()
    if not gl_ok:
        log(f"skipping the GIFs: {gl_reason}")
    result = {
        "config": dataclasses.asdict(config),
        "objectives": {},
        "gif_skipped": None if gl_ok else gl_reason,
    }
    for name in OBJECTIVES:
        targets, traj = plan_episodes(preco, params, env, name, config)
        ep = episode_stats(traj)
        entry = {
            "num_episodes": int(ep.kept.sum()),
            "num_dropped": int((~ep.kept).sum()),
            "figures": [f"planned_vs_realised_{name}.png"],
        }
        for key, values in (("contact_rate", ep.contact_rate), ("reward", ep.reward)):
            m = stats.mean_ci(values, config.num_boot)
            entry[key] = {"mean": m[0], "ci": m[1:], "per_episode": values}
        mpc_run.plot_planned_vs_realised(
            traj,
            list(env.sensor_names),
            list(mpc_run.DEFAULT_PLOT_SENSORS),
            os.path.join(out, entry["figures"][0]),
            env.dt,
        )
        if gl_ok:
            entry["figures"].append(f"episode0_{name}.gif")
            _gif(env, targets, traj, os.path.join(out, entry["figures"][1]))
        result["objectives"][name] = entry
        c, r = entry["contact_rate"], entry["reward"]
        log(
            f"{name}: contact rate {stats.fmt_ci(c['mean'], *c['ci'])}, fingertip reward "
            f"{stats.fmt_ci(r['mean'], *r['ci'])} ({entry['num_dropped']} dropped)"
        )
    result = io.to_jsonable(result)
    result["verdict"] = verdict(result)
    plot_rates(result, os.path.join(out, "behaviour_rates.png"))
    io.write_json(os.path.join(out, "behaviours.json"), result)
    log(result["verdict"]["sentence"])
    return result


def behaviours_section(result: dict) -> doc.Section:
    """The report section of ``behaviours``' result; figure paths are relative to the folder
    it wrote, so the report must be written there too."""
    rows = [
        [
            name,
            f"{o['num_episodes']} ({o['num_dropped']} dropped)",
            stats.fmt_ci(o["contact_rate"]["mean"], *o["contact_rate"]["ci"], 3),
            stats.fmt_ci(o["reward"]["mean"], *o["reward"]["ci"]),
        ]
        for name, o in result["objectives"].items()
    ]
    figures = [doc.Figure("behaviour_rates.png", "Contact rate and fingertip reward per objective")]
    for name, o in result["objectives"].items():
        figures.append(
            doc.Figure(
                o["figures"][0],
                f"{name}, episode 0: realised sensors, plans "
                "from t = 0 and t = T/2, one-step predictions",
            )
        )
        if len(o["figures"]) > 1:
            figures.append(doc.Figure(o["figures"][1], f"{name}, episode 0 replayed on C MuJoCo"))
    skipped = result.get("gif_skipped")
    return doc.section(
        "One model, three objectives (paper Section 6.4)",
        doc.Paragraph(EXPECTATION_TEXT),
        doc.Paragraph(result["verdict"]["sentence"]),
        doc.table(
            ["objective", "episodes", "contact rate [95% CI]", "fingertip reward [95% CI]"],
            rows,
            id="behaviours",
        ),
        *figures,
        doc.Paragraph(f"No episode GIFs: {skipped}.") if skipped else None,
    )
