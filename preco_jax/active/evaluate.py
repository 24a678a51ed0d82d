"""Fig. 5: data collection strategies compared by planning for maximum fingertip pressure.

Paper Section 6.3. Each trained model (a ``ModelEntry``: strategy, training seed, PreCo and
params) plans maximum fingertip pressure by MPC, with no added noise, on the same N
held-out targets (``planning.plan_episodes`` with ``EvalConfig.seed``); the scripted grasp
(the passive data's policy) runs once on those targets as a reference
(``mpc_run.scripted_reference``, on C MuJoCo).

Notation: ``x_t`` the observation at control step t (``x_0`` the reset state), ``T``
control steps, ``N`` targets, ``S`` training seeds of a strategy. An episode's reward is
its total true fingertip touch over ``x_1 .. x_{T-1}``,

    R = sum_{t=1}^{T-1} sum_{i in fingertips} x_t[i],

the convention of ``mpc_run.scripted_reference`` (its scripted episodes hold
``x_0 .. x_{T-1}``), so MPC and scripted rewards compare directly. An episode whose
simulation went non-finite is dropped and counted (``num_dropped``), never averaged.

Per strategy (``stats``): the mean of R over its kept episodes, seeds pooled, with a 95%
interval over episodes (``ci_episodes``) and a hierarchical one over seeds and episodes
(``ci_seeds``); P(AxEnt better) against every other strategy and the scripted grasp.
``finding`` reads the seed-level intervals for the paper's claim that AxEnt earns more
than IndNoise and CorNoise.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from preco_jax import io, provenance
from preco_jax import report_doc as doc
from preco_jax.active import power, stats
from preco_jax.active.planning import EvalConfig, episode_stats, plan_episodes, save_figure
from preco_jax.control import mpc_run
from preco_jax.model.preco import PreCo

__all__ = [
    "EvalConfig",
    "ModelEntry",
    "check_identity",
    "evaluate",
    "finding",
    "plot_boxplot",
    "summarize",
    "write_report",
]

AXENT = "AxEnt"
BASELINES = ("IndNoise", "CorNoise")  # the paper's finding: AxEnt earns more than these
STRATEGY_ORDER = (AXENT, "AxTask", *BASELINES)  # table and plot order; others follow
REWARD = "total true fingertip touch (the 5 distal touch sensors) over x_1..x_{T-1}"
METHODS = (
    "Intervals are 95% percentile bootstraps. Over episodes: the pooled episodes of a "
    "strategy resampled (the spread over targets). Over seeds: the training seeds resampled, "
    "then the episodes within each drawn seed (the spread over training runs and targets; the "
    "finding reads this one). P(AxEnt better): the fraction of (AxEnt seed, other seed, target) "
    "triples where AxEnt's episode earned more, on the same target, ties counting one half; "
    "its band resamples the targets. Unstable episodes are dropped and counted."
)


class ModelEntry(NamedTuple):
    """One trained model to evaluate.

    strategy: its data collection strategy, e.g. ``AxEnt``, ``AxTask``, ``IndNoise``,
      ``CorNoise`` (the finding needs these exact names).
    seed: its training seed (one model per (strategy, seed)).
    preco, params: the model (``make_preco(config)``) and its weights.
    identity: what must be equal across entries for a fair comparison (e.g. the env-step
      budget, learner settings); any JSON-able values.
    """

    strategy: str
    seed: int
    preco: PreCo
    params: Any
    identity: dict


def _name(e: ModelEntry) -> str:
    return f"{e.strategy} seed {e.seed}"


def check_identity(entries: Sequence[ModelEntry]) -> dict:
    """The shared identity; ValueError naming the first differing key and two entries."""
    if not entries:
        raise ValueError("evaluate: no entries")
    first, ref = entries[0], io.to_jsonable(entries[0].identity)
    seen = set()
    for e in entries:
        if (e.strategy, e.seed) in seen:
            raise ValueError(f"evaluate: {_name(e)} appears twice")
        seen.add((e.strategy, e.seed))
        cur = io.to_jsonable(e.identity)
        for k in sorted(set(ref) | set(cur), key=str):
            if ref.get(k, "<missing>") != cur.get(k, "<missing>"):
                raise ValueError(
                    f"evaluate: identity key {k!r} differs: {_name(first)} has "
                    f"{ref.get(k, '<missing>')!r}, {_name(e)} has "
                    f"{cur.get(k, '<missing>')!r}"
                )
    return ref


def _order(names) -> list[str]:
    known = [s for s in STRATEGY_ORDER if s in names]
    return known + sorted(set(names) - set(known))


def summarize(runs: dict[str, list[dict]], scripted: np.ndarray, num_boot: int) -> dict:
    """The comparison's numbers from the rewards; pure (no simulation).

    Args:
      runs: ``runs[strategy]`` is a list of ``{"seed", "reward_per_episode" [N] (NaN:
        dropped), ...}`` per trained model; extra keys are kept.
      scripted: ``[N]`` scripted grasp rewards on the same targets (NaN: dropped).
    Returns:
      ``strategies[name]`` (seeds, per_seed, num_episodes kept, num_dropped, mean,
      ci_episodes, ci_seeds, mean_over_scripted), ``scripted``, ``prob_axent_better[name]``
      (``scripted`` included) and ``finding``; NaN for what cannot be computed.
    """
    scripted = np.asarray(scripted, np.float64)
    s_mean = stats.mean_ci(scripted, num_boot)
    out = {
        "strategies": {},
        "prob_axent_better": {},
        "scripted": {
            "reward_per_episode": scripted,
            "mean": s_mean[0],
            "ci_episodes": s_mean[1:],
            "num_episodes": int(np.isfinite(scripted).sum()),
            "num_dropped": int((~np.isfinite(scripted)).sum()),
        },
    }
    rewards = {}
    for name in _order(runs):
        r = np.stack([np.asarray(run["reward_per_episode"], np.float64) for run in runs[name]])
        rewards[name] = r  # [S, N]
        kept = np.isfinite(r)
        per_seed = [
            {
                **run,
                "reward_per_episode": row,
                "mean": stats.kept_mean(row),
                "num_dropped": int((~np.isfinite(row)).sum()),
            }
            for run, row in zip(runs[name], r, strict=True)
        ]
        m = stats.mean_ci(r[kept], num_boot)
        h = stats.hierarchical_ci(
            [row[np.isfinite(row)] for row in r if np.isfinite(row).any()], num_boot
        )
        ratio = m[0] / s_mean[0] if np.isfinite(m[0]) and s_mean[0] > 0 else float("nan")
        out["strategies"][name] = {
            "seeds": [run["seed"] for run in runs[name]],
            "per_seed": per_seed,
            "num_episodes": int(kept.sum()),
            "num_dropped": int((~kept).sum()),
            "mean": m[0],
            "ci_episodes": m[1:],
            "ci_seeds": h[1:],
            "mean_over_scripted": ratio,
        }
    if AXENT in rewards:
        others = {k: v for k, v in rewards.items() if k != AXENT}
        for name, r in {**others, "scripted": scripted[None]}.items():
            p, lo, hi, n = stats.prob_better(rewards[AXENT], r, num_boot)
            out["prob_axent_better"][name] = {"p": p, "lo": lo, "hi": hi, "num_pairs": n}
    out["finding"] = finding(out)
    out["power"] = power_analysis(rewards)
    return out


POWER_EPISODES = (12, 50, 200)  # evaluation episodes per seed the power table reads


def power_analysis(rewards: dict[str, np.ndarray]) -> dict | None:
    """``power.table`` of AxEnt against the others, from each strategy's variance
    components (its seeds whose episodes all stayed finite: at least 2 of them); None when
    AxEnt or every other strategy lacks them."""
    comps = {}
    for name, r in rewards.items():
        kept = r[np.isfinite(r).all(1)]
        if kept.shape[0] >= 2 and kept.shape[1] >= 2:
            comps[name] = power.components(kept)
    if AXENT not in comps or len(comps) < 2:
        return None
    episodes = sorted({*POWER_EPISODES, int(rewards[AXENT].shape[1])})
    return {
        "alpha": 0.05,
        "power": 0.8,
        "episodes": episodes,
        "components": {k: c._asdict() for k, c in comps.items()},
        "against": power.table(comps, AXENT, episodes),
    }


def _power_section(result: dict) -> doc.Section | None:
    p = result.get("power")
    if not p:
        return None
    rows = [
        [name, f"{t['difference']:.1f}", *("> 10000" if s is None else s for s in t["seeds"])]
        for name, t in p["against"].items()
    ]
    text = (
        "Seeds per strategy needed to tell AxEnt from each strategy by the difference "
        f"observed here, with power {p['power']:.0%} at a two-sided level {p['alpha']} "
        "(normal approximation), from each strategy's between-seed and within-seed "
        "variance of the reward (`preco_jax/active/power.py`); with few seeds the "
        "between-seed variance is itself uncertain: read it as an order of magnitude."
    )
    return doc.section(
        "Power: how many seeds this comparison needs",
        doc.Paragraph(text),
        doc.table(
            [
                "against",
                "AxEnt minus it (seeds with every episode kept)",
                *(f"seeds at {e} episodes" for e in p["episodes"]),
            ],
            rows,
        ),
    )


def finding(result: dict) -> dict:
    """Whether AxEnt earns more than IndNoise and CorNoise (paper Fig. 5), from the 95%
    intervals over seeds: ``code`` (holds / contradicted / inconclusive / untestable),
    ``comparisons`` and a ``sentence`` that says so with the numbers."""
    strat = result["strategies"]
    claim = "the paper's finding that AxEnt earns more reward than IndNoise and CorNoise"
    missing = [k for k in (AXENT, *BASELINES) if k not in strat or strat[k]["num_episodes"] == 0]
    if missing:
        return {
            "code": "untestable",
            "comparisons": {},
            "sentence": f"This comparison cannot test {claim}: no kept episodes of "
            f"{', '.join(missing)}.",
        }
    ax = strat[AXENT]
    comps = {b: stats.compare(ax["ci_seeds"], strat[b]["ci_seeds"]) for b in BASELINES}
    if all(c == "above" for c in comps.values()):
        code, verb = "holds", f"This comparison supports {claim}"
    elif any(c == "below" for c in comps.values()):
        code, verb = "contradicted", f"This comparison contradicts {claim}"
    else:
        code, verb = "inconclusive", f"This comparison is inconclusive about {claim}"
    words = {"above": "lies above", "below": "lies below", "overlap": "overlaps"}
    parts = [
        f"AxEnt's 95% interval over seeds {words[comps[b]]} {b}'s "
        f"({stats.fmt_ci(strat[b]['mean'], *strat[b]['ci_seeds'])})"
        for b in BASELINES
    ]
    sentence = (
        f"{verb}: AxEnt's mean reward is {stats.fmt_ci(ax['mean'], *ax['ci_seeds'])}; "
        + "; ".join(parts)
        + "."
    )
    if min(len(strat[k]["seeds"]) for k in (AXENT, *BASELINES)) < 2:
        sentence += (
            " A strategy here has a single training seed, so its interval covers the "
            "targets only, not the variation between training runs."
        )
    return {"code": code, "comparisons": comps, "sentence": sentence}


def evaluate(
    entries: Sequence[ModelEntry], config: EvalConfig, env, log: Callable[[str], None] = print
) -> dict:
    """Plans max fingertip pressure with every entry on the same targets; the Fig. 5 numbers.

    Args:
      entries: the trained models; their ``identity`` dicts must be equal.
      config: the evaluation settings.
      env: the MPL hand (``envs.make("mpl_hand", ...)``).
    Returns:
      JSON-ready dict (NaN as None): ``summarize``'s keys plus ``config``, ``identity``,
      ``reward`` (its definition), ``targets`` (the labels of the N targets).
    Raises:
      ValueError: the identities differ (naming the key and two entries), a (strategy,
        seed) repeats, or a model's params are not finite.
    """
    identity = check_identity(entries)
    runs: dict[str, list[dict]] = {}
    targets = None
    for e in entries:
        t0 = time.perf_counter()
        targets, traj = plan_episodes(e.preco, e.params, env, "max_fingertip", config)
        ep = episode_stats(traj)
        runs.setdefault(e.strategy, []).append(
            {
                "seed": e.seed,
                "reward_per_episode": ep.reward,
                "contact_rate": stats.kept_mean(ep.contact_rate),
            }
        )
        log(
            f"{_name(e)}: mean reward {stats.kept_mean(ep.reward):.3f} over "
            f"{ep.kept.sum()}/{ep.kept.size} kept episodes ({time.perf_counter() - t0:.1f} s)"
        )
    n, t = config.num_episodes, config.num_steps
    # Only the scripted half of this reference is used: the MPC half is per entry above.
    ref, _ = mpc_run.scripted_reference(env, np.zeros((n, t)), np.ones(n, bool), config.seed)
    out = summarize(runs, ref["scripted_reward_per_episode"], config.num_boot)
    log(out["finding"]["sentence"])
    return io.to_jsonable(
        {
            **out,
            "config": dataclasses.asdict(config),
            "identity": identity,
            "reward": REWARD,
            "reference": ref["reference"],
            "targets": env.target_labels(targets),
        }
    )


def plot_boxplot(result: dict, path: str) -> None:
    """Box plot of episode rewards per strategy (seeds pooled), each seed's mean a marker,
    the scripted grasp's mean a line over its 95% band; ``result`` from ``evaluate``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["strategies"])
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 3, 4))
    sc = result["scripted"]
    if sc["mean"] is not None:
        ax.axhspan(*sc["ci_episodes"], color="0.85", label="scripted grasp, 95% CI")
        ax.axhline(sc["mean"], color="0.4", ls="--", label="scripted grasp, mean")
    data = []
    for i, name in enumerate(names, 1):
        r = np.asarray(
            [v for s in result["strategies"][name]["per_seed"] for v in s["reward_per_episode"]],
            np.float64,
        )
        data.append(r[np.isfinite(r)])
        means = [s["mean"] for s in result["strategies"][name]["per_seed"] if s["mean"] is not None]
        ax.scatter(
            i + np.linspace(-0.15, 0.15, len(means)) if len(means) > 1 else [i] * len(means),
            means,
            marker="D",
            color="tab:red",
            zorder=3,
            label="a seed's mean" if i == 1 else None,
        )
    ax.boxplot(data, positions=range(1, len(names) + 1), widths=0.5)
    seeds = [len(result["strategies"][k]["seeds"]) for k in names]
    ax.set_xticks(
        range(1, len(names) + 1), [f"{k}\n({s} seeds)" for k, s in zip(names, seeds, strict=True)]
    )
    ax.set_ylabel("episode reward (fingertip touch)")
    ax.set_title(
        f"Max fingertip pressure by MPC, {len(result['scripted']['reward_per_episode'])} "
        "held-out targets",
        fontsize=10,
    )
    ax.legend(fontsize=8, loc="best")
    save_figure(fig, path)


def _table(result: dict) -> doc.Table:
    pab = result["prob_axent_better"]

    def p_cell(name):
        p = pab.get(name)
        return stats.fmt_ci(p["p"], p["lo"], p["hi"], 3) if p else "-"

    rows = [
        [
            name,
            len(s["seeds"]),
            f"{s['num_episodes']} ({s['num_dropped']} dropped)",
            stats.fmt_ci(s["mean"], *s["ci_episodes"]),
            stats.fmt_ci(s["mean"], *s["ci_seeds"]),
            p_cell(name),
        ]
        for name, s in result["strategies"].items()
    ]
    sc = result["scripted"]
    rows.append(
        [
            "scripted grasp (reference)",
            "-",
            f"{sc['num_episodes']} ({sc['num_dropped']} dropped)",
            stats.fmt_ci(sc["mean"], *sc["ci_episodes"]),
            "-",
            p_cell("scripted"),
        ]
    )
    header = [
        "strategy",
        "seeds",
        "episodes",
        "mean reward [95% CI over episodes]",
        "[95% CI over seeds]",
        "P(AxEnt better) [95% CI]",
    ]
    return doc.table(header, rows, id="comparison")


def write_report(out: str, result: dict, sections: Sequence[doc.Section] = ()) -> tuple[str, str]:
    """Writes ``comparison.json``, ``rewards_boxplot.png``, ``report.md`` and ``report.html``
    into ``out`` from ``evaluate``'s ``result``; ``sections`` (``report_doc.Section``, e.g.
    ``behaviours.behaviours_section``) go before the provenance. Returns the report paths."""
    os.makedirs(out, exist_ok=True)
    io.write_json(os.path.join(out, "comparison.json"), result)
    plot_boxplot(result, os.path.join(out, "rewards_boxplot.png"))
    cfg = result["config"]
    intro = doc.Paragraph(
        f"Every model plans maximum fingertip pressure by MPC (horizon {cfg['planner']['horizon']}, "
        f"{cfg['planner']['iterations']} Adam iterations, no added noise) for {cfg['num_steps']} steps on "
        f"the same {cfg['num_episodes']} held-out targets (seed {cfg['seed']}). Reward: "
        f"{result['reward']}. Reference: {result['reference']}."
    )

    def f(v, spec=".2f"):
        return "n/a" if v is None else format(v, spec)

    per_seed = [
        [name, s["seed"], f(s["mean"]), s["num_dropped"], f(s.get("contact_rate"), ".1%")]
        for name, st in result["strategies"].items()
        for s in st["per_seed"]
    ]
    body = (
        doc.section(
            "Reward by data collection strategy (paper Fig. 5)",
            doc.Paragraph(result["finding"]["sentence"]),
            _table(result),
            doc.Paragraph(METHODS),
            doc.Figure(
                "rewards_boxplot.png",
                "Episode rewards per strategy (seeds "
                "pooled); diamonds: each seed's mean; grey: the scripted grasp",
            ),
        ),
        *((s,) if (s := _power_section(result)) else ()),
        doc.section(
            "Per model",
            doc.table(["strategy", "seed", "mean reward", "dropped", "steps in contact"], per_seed),
        ),
        doc.section(
            "What the models share (identity)",
            doc.table(
                ["key", "value"], sorted((k, f"`{v}`") for k, v in result["identity"].items())
            ),
        ),
    )
    return doc.write(
        doc.Document(
            "Data collection strategies: max fingertip pressure",
            (intro,),
            (*body, *sections, provenance.run_section(provenance.run_info())),
        ),
        out,
    )
