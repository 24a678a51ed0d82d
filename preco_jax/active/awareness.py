"""Fig. 6: the shape diagnostic on an actively and a passively trained model, compared.

Paper Section 6.3. Each model (the AxEnt one, ``active``, and its passive counterpart,
``passive``: ``counterpart.py``, the same architecture trained on scripted 3-cycle grasps
of the test's episode length for the same environment and learner steps; any two models
of the hand's sensors compare, whatever their architectures) gets its own
diagnostic: the passive experiment's per-timestep MLP head on its frozen, standardised
PreCo corrector states h^c_t (``diagnostics.probes``, kind ``diagnostic``; Section 6.2),
trained with the same seed on the same scripted-grasp episodes and evaluated on the same
held-out ones. The episodes come from ``collect.collect_chunk`` on C MuJoCo with
``AwarenessConfig.data_seed``, a seed no training run uses.

Notation: ``a_nt`` and ``p_nt`` are the diagnostics' shape cross-entropies (nats) on test
episode n at step t, N episodes of T steps. Per step, with ties counting one half (two
identical diagnostics score exactly 1/2 and 0):

    P_t(active better) = (1/N) sum_n 1[a_nt < p_nt] + 1/2 1[a_nt = p_nt]
    margin_t           = (1/N) sum_n (p_nt - a_nt)          (> 0: the active one is better)

each with a 95% percentile bootstrap band over test episodes. Windows of each episode's
steps (``window_masks``):

  contact     the hand touches the target
  no_contact  after the episode's first touch, the hand does not touch it (the paper's
              claim: only a memory of the touch can tell the shape here). Steps before
              the first touch are left out: there no state knows the shape, each
              diagnostic outputs its prior, and P(active better) only says for which
              shapes one prior is closer (a multiple of 1/C for C balanced shapes)
  rest        the hand settled open after the first grasp (``diagnostics.windows``; the
              passive experiment's headline window)

A window's statistics compare each episode's mean CE over its own window steps (episodes
without one are left out): P(active better) and the mean margin over episodes, with bands.
``verdict`` reads the ``no_contact`` window against the paper's claim.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping

import chex
import jax
import numpy as np

from preco_jax import data, io
from preco_jax import report_doc as doc
from preco_jax.active import stats
from preco_jax.active.planning import save_figure
from preco_jax.collection import collect
from preco_jax.collection.policies import PHASES
from preco_jax.diagnostics import evaluation, probe_training, windows
from preco_jax.diagnostics import probes as probes_lib
from preco_jax.training import seeds as seeds_lib

Log = Callable[[str], None]
WINDOWS = ("contact", "no_contact", "rest")
CLAIM = (
    "the paper's claim that the model trained with actively collected data outperforms "
    "its passive counterpart where the hand is not in contact with the block"
)
METHODS = (
    "Each model gets its own shape diagnostic (the passive experiment's MLP head on its frozen "
    "PreCo states), trained with the same seed on the same scripted-grasp episodes and tested "
    "on the same held-out ones. P(active better): the fraction of test episodes where the "
    "active model's diagnostic has the lower cross-entropy, ties counting one half (0.5: no "
    "difference). Loss margin: the passive diagnostic's CE minus the active one's, in nats "
    "(> 0: active better). Bands are 95% percentile bootstraps over test episodes. A window "
    "compares each episode's mean CE over its own steps of the window."
)


@dataclasses.dataclass(frozen=True)
class AwarenessConfig:
    """Static settings of the comparison; see the module docstring."""

    train_episodes: int
    test_episodes: int
    episode_length: int
    probe_hidden: int
    probe_steps: int
    probe_batch: int
    probe_lr: float
    num_boot: int
    # Scripted-grasp episodes are fold_in(PRNGKey(data_seed), i): runs use small seeds, so
    # this one's targets and noise are none a model was trained on.
    data_seed: int = 100_003
    probe_seed: int = 0  # both diagnostics: same head init (per state size) and batches
    probe_chunk: int = 1000  # steps per compiled training call (a progress line each)
    collect_chunk: int = 250  # episodes per collection call

    def __post_init__(self):
        for name in ("train_episodes", "test_episodes", "probe_steps", "probe_batch", "num_boot"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.episode_length < 2:
            raise ValueError(f"episode_length must be >= 2, got {self.episode_length}")

    def probe_config(self) -> probes_lib.ProbeConfig:
        return probes_lib.ProbeConfig(
            hidden_size=self.probe_hidden, batch_size=self.probe_batch, learning_rate=self.probe_lr
        )


AWARENESS_SIZES: dict[str, AwarenessConfig] = {
    # seconds: a pipeline check; its numbers say nothing
    "smoke": AwarenessConfig(
        train_episodes=12,
        test_episodes=6,
        episode_length=30,
        probe_hidden=16,
        probe_steps=4,
        probe_batch=4,
        probe_lr=1e-3,
        num_boot=50,
        probe_chunk=4,
    ),
    # minutes on a 2-core CPU (most of it simulating the 180 episodes)
    "small": AwarenessConfig(
        train_episodes=120,
        test_episodes=60,
        episode_length=200,
        probe_hidden=32,
        probe_steps=400,
        probe_batch=16,
        probe_lr=3e-3,
        num_boot=500,
        probe_chunk=200,
    ),
    # the passive experiment's paper-size diagnostic: 5000 / 1000 episodes of 200 steps
    "paper": AwarenessConfig(
        train_episodes=5000,
        test_episodes=1000,
        episode_length=200,
        probe_hidden=128,
        probe_steps=5000,
        probe_batch=32,
        probe_lr=1e-3,
        num_boot=1000,
    ),
}
# ``medium``'s longer runs are read on ``small``'s held-out grasps, with its diagnostic budget.
AWARENESS_SIZES["medium"] = AWARENESS_SIZES["small"]


def collect_episodes(env, config: AwarenessConfig, log: Log = print):
    """``(train, test)`` scripted-grasp Datasets with phase labels: episodes
    ``0 .. train_episodes - 1`` and the next ``test_episodes`` of ``config.data_seed``
    (disjoint targets); unstable episodes are dropped (counted in ``meta``)."""

    def episodes(start: int, count: int) -> data.Dataset:
        parts = []
        for s in range(start, start + count, config.collect_chunk):
            n = min(config.collect_chunk, start + count - s)
            parts.append(
                collect.collect_chunk(
                    env, "grasp", "mujoco", config.data_seed, s, n, config.episode_length
                )
            )
        if not sum(p.num_episodes for p in parts):
            raise ValueError(f"awareness: all {count} episodes from {start} went unstable")
        ds = data.concatenate(parts)
        dropped = sum(p.meta.get("num_unstable_dropped", 0) for p in parts)
        return dataclasses.replace(ds, meta={**ds.meta, "num_unstable_dropped": dropped})

    log(
        f"awareness: {config.train_episodes} + {config.test_episodes} scripted grasps of "
        f"{config.episode_length} steps on C MuJoCo (seed {config.data_seed})"
    )
    return episodes(0, config.train_episodes), episodes(config.train_episodes, config.test_episodes)


def diagnostic_losses(
    preco,
    params,
    train: data.Dataset,
    test: data.Dataset,
    config: AwarenessConfig,
    log: Log = print,
) -> dict:
    """Trains the shape diagnostic on ``preco``'s frozen states of ``train``; its per-step
    test losses ``{ce, total, size_se, yaw_se, correct}``, each ``[N_test, T]``, and
    ``train_loss_per_chunk``."""
    state_mean, state_std = probes_lib.state_statistics(preco, params, train)
    size = np.asarray(train.labels["size"], np.float64)
    probe = probes_lib.make_probe("diagnostic", config.probe_config(), preco)
    init = probe.init(
        jax.random.PRNGKey(config.probe_seed),
        preco_params=params,
        size_mean=size.mean(0),
        size_std=np.maximum(size.std(0), 1e-6),
        feat_mean=state_mean,
        feat_std=state_std,
    )
    trained, losses = probe_training.train_probe(
        probe,
        seeds_lib.stack([init]),
        train,
        config.probe_steps,
        [config.probe_seed],
        chunk_steps=config.probe_chunk,
        log=log,
    )
    out = probes_lib.make_eval_fn(probe)(seeds_lib.unstack(trained, 0), test)
    for name, v in out.items():
        if not np.all(np.isfinite(v)):
            raise FloatingPointError(f"diagnostic: non-finite test {name}")
    return {**out, "train_loss_per_chunk": [row[0] for row in losses]}


def window_masks(contact: np.ndarray, phase: np.ndarray) -> dict[str, np.ndarray]:
    """The ``WINDOWS`` of each episode: ``contact``, ``phase`` ``[N, T]`` -> bool ``[N, T]``."""
    con = np.asarray(contact, bool)
    chex.assert_equal_shape([con, np.asarray(phase)])
    t = np.arange(con.shape[1])[None]
    first_touch = np.where(con.any(1), np.argmax(con, 1), con.shape[1])[:, None]
    return {
        "contact": con,
        "no_contact": ~con & (t > first_touch),
        "rest": windows.window_masks(phase)["rest"],
    }


def _band(est, lo, hi) -> dict:
    return {"value": est, "lo": lo, "hi": hi}


def _window(
    active: np.ndarray, passive: np.ndarray, mask: np.ndarray, num_boot: int, seed: int
) -> dict:
    """A window's statistics over episodes' mean CE on their own masked steps."""
    has = mask.any(1)
    out = {"num_episodes": int(has.sum()), "num_steps": int(mask.sum())}
    if not has.any():
        return out
    m = mask[has]
    a, p = ((x[has] * m).sum(1) / m.sum(1) for x in (active, passive))  # [N_w] episode means
    pab = evaluation.prob_better_ci(a[:, None], p[:, None], num_boot, seed)  # 3 x [1]
    out["p_active_better"] = _band(*(float(v[0]) for v in pab))
    out["tie"] = float(np.mean(a == p))
    margin = evaluation.bootstrap_ci(p - a, np.mean, num_boot, 0.95, seed)
    out["margin"] = _band(*map(float, margin))
    for name, x in (("active", a), ("passive", p)):
        out[f"median_ce_{name}"] = _band(*map(float, evaluation.median_ci(x, num_boot, seed)))
    return out


def compare_losses(
    active: np.ndarray,
    passive: np.ndarray,
    contact: np.ndarray,
    phase: np.ndarray,
    num_boot: int,
    seed: int = 0,
) -> dict:
    """The Fig. 6 statistics of two diagnostics' CE on the same episodes; pure.

    Args:
      active, passive: ``[N, T]`` CE of the active and the passive model's diagnostics.
      contact: ``[N, T]`` bool; phase: ``[N, T]`` phase index into ``PHASES``.
    Returns:
      ``per_timestep``: ``median_ce_active``, ``median_ce_passive``, ``p_active_better``,
      ``margin`` (each ``value, lo, hi`` of ``[T]``) and ``contact_fraction [T]``;
      ``windows[w]`` (``_window``) for ``WINDOWS``; ``phase`` (modal name per t) and
      ``markers`` (``evaluation.phase_markers``); ``num_episodes``.
    """
    a, p = np.asarray(active, np.float64), np.asarray(passive, np.float64)
    chex.assert_rank(a, 2)
    chex.assert_equal_shape([a, p, np.asarray(contact), np.asarray(phase)])
    per_t = {
        "p_active_better": _band(*evaluation.prob_better_ci(a, p, num_boot, seed)),
        "margin": _band(*evaluation.bootstrap_ci(p - a, np.mean, num_boot, 0.95, seed)),
        "median_ce_active": _band(*evaluation.median_ci(a, num_boot, seed)),
        "median_ce_passive": _band(*evaluation.median_ci(p, num_boot, seed)),
        "contact_fraction": np.mean(np.asarray(contact, bool), 0),
    }
    modal = evaluation.modal_phase(phase)
    masks = window_masks(contact, phase)
    return io.to_jsonable(
        {
            "num_episodes": a.shape[0],
            "per_timestep": per_t,
            "windows": {w: _window(a, p, masks[w], num_boot, seed) for w in WINDOWS},
            "phase": [PHASES[int(k)] for k in modal],
            "markers": evaluation.phase_markers(modal),
        }
    )


def _fmt(band: dict, digits: int = 3) -> str:
    return stats.fmt_ci(band["value"], band["lo"], band["hi"], digits)


def verdict(result: dict, num_classes: int) -> dict:
    """Whether the ``no_contact`` window supports the paper's claim: ``code`` (supports:
    both bands above 0.5 / 0; contradicts: both below; inconclusive; untestable: fewer than
    two shapes among the test episodes, or no step out of contact after a touch) and a
    ``sentence`` with the numbers."""
    w, c = result["windows"]["no_contact"], result["windows"]["contact"]
    if num_classes < 2:
        return {
            "code": "untestable",
            "sentence": f"This comparison cannot test {CLAIM}: the "
            "test episodes hold a single target shape, so the shape is no hidden state.",
        }
    if not w["num_episodes"]:
        return {
            "code": "untestable",
            "sentence": f"This comparison cannot test {CLAIM}: no "
            "test episode has a step out of contact after its first touch.",
        }
    pb, mg = w["p_active_better"], w["margin"]
    if pb["lo"] > 0.5 and mg["lo"] > 0:
        code, lead = "supports", f"This comparison supports {CLAIM}"
    elif pb["hi"] < 0.5 and mg["hi"] < 0:
        code, lead = "contradicts", f"This comparison contradicts {CLAIM}"
    else:
        crossing = [
            f"the 95% band of {what} includes {null:g}"
            for what, band, null in (("P(active better)", pb, 0.5), ("the margin", mg, 0))
            if band["lo"] <= null <= band["hi"]
        ]
        why = (
            " and ".join(crossing)
            if crossing
            else "P(active better) and the margin point in opposite directions"
        )
        code, lead = "inconclusive", f"This comparison is inconclusive about {CLAIM} ({why})"
    sentence = (
        f"{lead}: over the {w['num_episodes']} test episodes' {w['num_steps']} steps out "
        f"of contact after the first touch, P(active better) is {_fmt(pb)} and the mean "
        f"loss margin (passive - active CE) {_fmt(mg)} nats"
    )
    if c["num_episodes"]:
        sentence += (
            f"; in contact they are {_fmt(c['p_active_better'])} and {_fmt(c['margin'])} nats"
        )
    sentence += (
        ". One model of each: the bands cover the choice of test episodes, not the "
        "spread between training runs."
    )
    return {"code": code, "sentence": sentence}


def verdict_over_models(results: Mapping[int, dict]) -> dict:
    """The claim read over model pairs (``{seed: compare_awareness result}``, each an AxEnt
    model and its passive counterpart): ``supports`` when every pair's own verdict does,
    ``contradicts`` when every pair's does, else ``inconclusive`` (untestable pairs are
    left out; none testable: ``untestable``). ``per_seed`` holds each pair's
    ``no_contact`` P(active better), margin and code; ``sentence`` says it with numbers."""
    rows = {
        int(s): {
            "code": r["verdict"]["code"],
            "p_active_better": r["windows"]["no_contact"].get("p_active_better"),
            "margin": r["windows"]["no_contact"].get("margin"),
        }
        for s, r in sorted(results.items())
    }
    tested = {s: r for s, r in rows.items() if r["code"] != "untestable"}
    if not tested:
        return {
            "code": "untestable",
            "per_seed": rows,
            "sentence": f"No model pair could test {CLAIM}.",
        }
    codes = {r["code"] for r in tested.values()}
    agreed = len(codes) == 1 and codes <= {"supports", "contradicts"}
    code = codes.pop() if agreed else "inconclusive"
    margins = np.array([r["margin"]["value"] for r in tested.values()])
    each = "; ".join(
        f"seed {s}: P(active better) {_fmt(r['p_active_better'])}, margin {_fmt(r['margin'])} "
        f"nats ({r['code']})"
        for s, r in tested.items()
    )
    lead = {
        "supports": f"Every model pair supports {CLAIM}",
        "contradicts": f"Every model pair contradicts {CLAIM}",
        "inconclusive": f"Over model pairs, the comparison is inconclusive about {CLAIM}",
    }[code]
    spread = f"{margins.mean():.3f} +- {margins.std(ddof=1):.3f}" if len(margins) > 1 else None
    sentence = (
        f"{lead}. {len(tested)} pair(s) of an AxEnt model and its passive counterpart, out of "
        f"contact after the first touch: {each}."
        + (f" Margin over pairs: {spread} nats (mean +- sd)." if spread else "")
        + (
            " One pair cannot speak for the spread between training runs."
            if len(tested) < 2
            else ""
        )
    )
    return {"code": code, "per_seed": rows, "sentence": sentence}


def plot_fig6(result: dict, path: str) -> None:
    """Fig. 6: P(active better) (top) and the mean loss margin (bottom) per timestep with
    their 95% bands; grey where most test episodes are in contact; black lines at the
    modal phase's fully open (solid) and fully closed (dashed) runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_t, markers = result["per_timestep"], result["markers"]
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    panels = (
        ("p_active_better", 0.5, "#d02e33", "P(active better)"),
        ("margin", 0.0, "#2115a0", "mean loss margin (nats)\npassive CE - active CE"),
    )
    in_contact = np.asarray(per_t["contact_fraction"], float) > 0.5
    for ax, (key, null, color, label) in zip(axes, panels, strict=True):
        v, lo, hi = (np.asarray(per_t[key][q], float) for q in ("value", "lo", "hi"))
        t = np.arange(v.size)
        ax.fill_between(
            t,
            0,
            1,
            where=in_contact,
            transform=ax.get_xaxis_transform(),
            color="0.9",
            lw=0,
            label="most episodes in contact",
        )
        ax.plot(t, v, color=color, label=label.split("\n")[0])
        ax.fill_between(t, lo, hi, color=color, alpha=0.25, lw=0, label="95% band (episodes)")
        ax.axhline(null, color="gray", lw=1.2, ls=":", label=f"{null:g}: no difference")
        for kind, ls in (("open", "-"), ("closed", "--")):
            for m in markers[kind]:
                ax.axvline(m, color="k", lw=0.8, ls=ls)
        ax.set_ylabel(label)
        ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    axes[0].set_ylim(0, 1)
    axes[1].set_xlabel("timestep")
    fig.suptitle(
        f"Active vs passive shape diagnostic, {result['num_episodes']} test "
        "episodes (lines: hand fully open solid, fully closed dashed)",
        fontsize=9,
    )
    save_figure(fig, path)


def compare_awareness(
    active: tuple,
    passive: tuple,
    config: AwarenessConfig,
    env,
    out: str,
    log: Log = print,
    episodes: tuple[data.Dataset, data.Dataset] | None = None,
) -> dict:
    """The Fig. 6 comparison of two trained models; writes ``awareness.json`` and
    ``fig6.png`` into ``out`` (atomically).

    Args:
      active, passive: ``(preco, params)`` of the AxEnt model and its passive counterpart;
        their architectures may differ (each gets its own diagnostic).
      config: the episodes, diagnostic training and bootstrap (``AWARENESS_SIZES``).
      env: the MPL hand the scripted grasps run on; it should offer all three shapes
        (``envs.make("mpl_hand")``): with one, the verdict is ``untestable``.
      episodes: ``collect_episodes(env, config)`` if already collected (several pairs
        compared on the same episodes), else collected here.
    Returns:
      JSON-ready dict: ``compare_losses``' keys, ``config``, ``num_train_episodes``,
      ``num_dropped`` (unstable train / test episodes), ``models[name]`` (``state_size``,
      ``train_loss_per_chunk``), ``verdict`` and ``figure`` (``fig6.png``, relative to ``out``).
    """
    os.makedirs(out, exist_ok=True)
    train, test = episodes if episodes is not None else collect_episodes(env, config, log)
    losses = {}
    for name, (preco, params) in (("active", active), ("passive", passive)):
        log(f"awareness: training the {name} model's shape diagnostic ({config.probe_steps} steps)")
        losses[name] = diagnostic_losses(
            preco, params, train, test, config, lambda s, name=name: log(f"{name}: {s}")
        )
    result = compare_losses(
        losses["active"]["ce"],
        losses["passive"]["ce"],
        test.contact,
        test.labels["phase"],
        config.num_boot,
    )
    result.update(
        io.to_jsonable(
            {
                "config": dataclasses.asdict(config),
                "num_train_episodes": train.num_episodes,
                "num_dropped": {
                    "train": train.meta["num_unstable_dropped"],
                    "test": test.meta["num_unstable_dropped"],
                },
                "models": {
                    name: {
                        "state_size": pair[0].config.state_size,
                        "train_loss_per_chunk": losses[name]["train_loss_per_chunk"],
                    }
                    for name, pair in (("active", active), ("passive", passive))
                },
                "figure": "fig6.png",
            }
        )
    )
    result["verdict"] = verdict(result, len(np.unique(test.labels["shape_class"])))
    plot_fig6(result, os.path.join(out, result["figure"]))
    io.write_json(os.path.join(out, "awareness.json"), result)
    log(result["verdict"]["sentence"])
    return result


_TABLE_HEADER = (
    "window",
    "episodes",
    "steps",
    "median CE active [95% CI]",
    "median CE passive [95% CI]",
    "P(active better) [95% CI]",
    "margin, nats [95% CI]",
)
_WINDOW_NAMES = {
    "contact": "in contact",
    "no_contact": "out of contact after the first touch",
    "rest": "hand at rest after the first grasp",
}


def awareness_section(result: dict) -> doc.Section:
    """The report section of ``compare_awareness``' result; its figure path is relative to
    the folder that call wrote, so the report must be written there too."""

    def cell(w: dict, key: str, digits: int = 3) -> str:
        return _fmt(w[key], digits) if key in w else "-"

    rows = [
        [
            _WINDOW_NAMES[name],
            w["num_episodes"],
            w["num_steps"],
            cell(w, "median_ce_active"),
            cell(w, "median_ce_passive"),
            cell(w, "p_active_better"),
            cell(w, "margin"),
        ]
        for name, w in result["windows"].items()
    ]
    cfg = result["config"]
    passive = result.get("counterpart")
    trained = (
        (
            f"The passive model is the active run's counterpart: the same architecture, "
            f"trained for {passive['learner_steps']} learner steps on {passive['env_steps']} "
            f"environment steps of scripted {passive['num_cycles']}-cycle grasps of "
            f"{passive['episode_length']} steps (seed {passive['seed']}). "
        )
        if passive
        else ""
    )
    intro = (
        f"{trained}The shape diagnostic of Section 6.2 on each model, trained for "
        f"{cfg['probe_steps']} steps on {result['num_train_episodes']} scripted grasps of "
        f"{cfg['episode_length']} steps and tested on {result['num_episodes']} others (data "
        f"seed {cfg['data_seed']}). {METHODS}"
    )
    caption = (
        "P(active better) and the mean loss margin per timestep, with 95% bands over "
        "test episodes; grey: most episodes in contact"
    )
    over = result.get("over_models")
    parts = [doc.Paragraph(over["sentence"])] if over else []
    if over and len(over["per_seed"]) > 1:
        parts.append(
            doc.table(
                ("AxEnt seed", "verdict", "P(active better), no contact", "margin (nats)"),
                [
                    [
                        s,
                        r["code"],
                        _fmt(r["p_active_better"]) if r["p_active_better"] else "-",
                        _fmt(r["margin"]) if r["margin"] else "-",
                    ]
                    for s, r in over["per_seed"].items()
                ],
                id="awareness_pairs",
            )
        )
    first = f"AxEnt seed {passive['seed']} and its counterpart: " if passive else ""
    return doc.section(
        "Awareness: active vs passive data collection (paper Fig. 6)",
        doc.Paragraph(intro),
        *parts,
        doc.Paragraph(first + result["verdict"]["sentence"]),
        doc.table(_TABLE_HEADER, rows, id="awareness"),
        doc.Figure(result["figure"], caption),
    )
