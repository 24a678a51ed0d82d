"""Closed-loop MPC episodes from a trained PreCo workdir, with their reward and outputs.

``run(workdir, out, config)`` loads the newest good checkpoint of a ``train_preco`` workdir,
plans on the MJX hand (``closed_loop.run_episodes``) and writes to ``out``:

  trajectories.npz          executed episodes, ``preco_jax.data`` format
  reward.json               true fingertip pressure per episode and step, planner objective,
                            and (``compare_scripted``) the scripted grasp on the same targets
  planned_vs_realised.png   episode 0: realised sensors, plans from t=0 and t=T/2, one-step
                            predictions
  identification.json       (with ``diagnostic``) the diagnostic's shape accuracy and CE
                            every ``identify_every`` steps, MPC against the scripted grasp on
                            the same targets (``identify.py``)
  episode0.gif              episode 0 replayed on C MuJoCo (``render``; skipped without GL)
  report.md, report.html    the above in one document (``write_report``)
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable

import jax
import numpy as np

import envs
from envs.mpl_hand import fingertip_touch_indices
from preco_jax import data as data_lib
from preco_jax import io
from preco_jax.collection import collect
from preco_jax.control import closed_loop, identify, objectives
from preco_jax.control.planner import PlannerConfig, make_planner
from preco_jax.model.preco import make_preco
from preco_jax.training import train as train_lib

# What a model alone plans (the active experiment's behaviours plan each of them), and
# what it plans through a diagnostic of its states (``diagnostic``).
OBJECTIVES = ("max_entropy", "min_entropy", "max_fingertip")
DIAGNOSTIC_OBJECTIVES = ("min_shape_entropy",)
DEFAULT_PLOT_SENSORS = (
    "touch_index_distal",
    "touch_thumb_distal",
    "jointpos_index_MCP",
    "jointpos_thumb_MCP",
)


@dataclasses.dataclass(frozen=True)
class MpcRunConfig:
    """What ``run`` plans and writes; see ``experiments/plan.py``'s flags."""

    objective: str = "max_fingertip"
    num_episodes: int = 2
    num_steps: int = 50
    planner: PlannerConfig = PlannerConfig(horizon=20, iterations=10)
    noise: bool = False
    shape_class: int = -1  # -1: every class
    seed: int = 0
    model_seed: int | None = None  # which seed of a multi-seed train workdir plans
    render: bool = True
    compare_scripted: bool = True
    plot_sensors: tuple[str, ...] = DEFAULT_PLOT_SENSORS
    # An experiments.diagnose workdir (probe_standardise=global) of the PreCo that plans:
    # min_shape_entropy plans through its diagnostic; with any objective it scores the
    # episodes' shape identification against the scripted grasp.
    diagnostic: str = ""
    identify_every: int = 10  # steps between the identification table's rows
    # min_shape_entropy: weight of the diagnostic's standardised input's mean square
    # (identify.shape_entropy_cost), which keeps the plan where the diagnostic was trained.
    state_penalty: float = 0.0

    def __post_init__(self):
        if self.objective not in OBJECTIVES + DIAGNOSTIC_OBJECTIVES:
            raise ValueError(
                f"objective must be one of {', '.join(OBJECTIVES + DIAGNOSTIC_OBJECTIVES)}, "
                f"got {self.objective!r}"
            )
        if self.num_episodes < 1 or self.num_steps < 2:
            raise ValueError("num_episodes >= 1 and num_steps >= 2 required")
        if self.objective == "min_shape_entropy" and not self.diagnostic:
            raise ValueError(
                "objective min_shape_entropy needs diagnostic= (an experiments.diagnose workdir)"
            )
        if self.state_penalty < 0:
            raise ValueError(f"state_penalty must be >= 0, got {self.state_penalty}")
        if self.state_penalty and self.objective != "min_shape_entropy":
            raise ValueError("state_penalty applies to objective min_shape_entropy only")
        if self.identify_every < 1:
            raise ValueError(f"identify_every must be >= 1, got {self.identify_every}")
        if self.shape_class not in (-1, 0, 1, 2):
            raise ValueError(f"shape_class must be -1 (all), 0, 1 or 2, got {self.shape_class}")


# The named configs of ``experiments.plan --config=NAME``.
CONFIGS = {
    "short": MpcRunConfig(),
    "paper": MpcRunConfig(
        num_episodes=4, num_steps=150, planner=PlannerConfig(horizon=100, iterations=20)
    ),
}


def _fmt(v) -> str:
    """A logged number (or list of them) to 4 significant digits; None (non-finite) as nan."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return "nan" if v is None else f"{v:.4g}"


def _objective(name: str, model, diagnostic=None, state_penalty: float = 0.0):
    if name == "min_shape_entropy":
        return identify.shape_entropy_cost(*diagnostic, state_penalty=state_penalty)
    if name == "max_entropy":
        return objectives.make_max_entropy(model.decode)
    if name == "min_entropy":
        return objectives.make_min_entropy(model.decode)
    return objectives.make_max_fingertip_pressure(model.decode, fingertip_touch_indices())


def _load(workdir: str, config: MpcRunConfig):
    """``(model, params, step, diagnostic)``: the ``train_preco`` workdir's model, or with
    ``config.diagnostic`` the PreCo that diagnostic reads (which ``workdir`` must name: a
    ``train_preco`` workdir or a passive run's ``preco/``) and ``(probe, probe_params)``."""
    if not config.diagnostic:
        model = make_preco(train_lib.read_run_config(workdir))
        params, step = train_lib.load_params(model, workdir, seed=config.model_seed)
        return model, params, step, None
    from preco_jax.diagnostics import diagnose

    d = diagnose.load_diagnostic(config.diagnostic)
    ident = d.identity
    if os.path.realpath(workdir) != os.path.realpath(ident["preco"]):
        raise ValueError(
            f"diagnostic {config.diagnostic} reads the PreCo of {ident['preco']}, not {workdir}"
        )
    model_seed = int(ident["preco_model"].replace("/", " ").split()[-1])  # "seed N", "lane plain/N"
    if config.model_seed is not None and config.model_seed != model_seed:
        raise ValueError(
            f"diagnostic {config.diagnostic} reads {ident['preco_model']}, not model_seed "
            f"{config.model_seed}"
        )
    if d.data_meta.get("seed") == config.seed:
        # Episode i of a seed faces the same target (and the scripted grasp plays the same
        # episode) as episode i of any collection with that seed: the diagnostic's own data.
        raise ValueError(
            f"seed {config.seed} draws the targets of the episodes {config.diagnostic} was "
            "trained on (its dataset was collected with that seed); plan with another seed"
        )
    identify.shape_logits(d.probe, d.probe_params)  # refuses per-window statistics up front
    return d.preco, d.preco_params, int(ident["preco_step"]), (d.probe, d.probe_params)


def identification(diagnostic, ds, reference, every: int, where: str) -> dict:
    """The diagnostic's shape accuracy and CE every ``every`` steps (and at the last) on the
    MPC episodes ``ds`` against the scripted grasp ``reference`` on the same targets (the
    episodes both kept stable)."""
    probe, probe_params = diagnostic
    idx = np.intersect1d(ds.labels["episode_index"], reference.labels["episode_index"])

    def on(d):
        pos = {int(e): i for i, e in enumerate(d.labels["episode_index"])}
        return identify.identification(probe, probe_params, d.select([pos[int(e)] for e in idx]))

    if idx.size == 0:
        raise ValueError(
            "identification: no target kept stable by both the MPC and the scripted grasp"
        )
    t = ds.observations.shape[1]
    steps = sorted({*range(every - 1, t, every), t - 1})
    out = identify.compare(on(ds), on(reference), steps)
    chance = float(np.log(probe.config.num_classes))
    return {"diagnostic": os.path.abspath(where), "uniform_ce": chance, **out}


def run(workdir: str, out: str, config: MpcRunConfig, log: Callable[[str], None] = print) -> dict:
    """Plans ``config.num_episodes`` episodes with the workdir's model; returns (and writes
    to ``out/reward.json``) the reward summary. Raises ValueError / CheckpointError naming
    what is wrong with the workdir or the config."""
    from envs import render

    model, params, step, diagnostic = _load(workdir, config)
    env_kw = {} if config.shape_class < 0 else {"shape_classes": (config.shape_class,)}
    env = envs.make("mpl_hand", **env_kw)
    unknown = [s for s in list(config.plot_sensors) if s not in env.sensor_names]
    if unknown:
        raise ValueError(f"plot_sensors: unknown sensor(s) {', '.join(unknown)}")
    pcfg = config.planner
    if pcfg.action_size != env.action_size:
        raise ValueError(
            f"planner.action_size is {pcfg.action_size}; the hand has {env.action_size}"
        )
    ccfg = closed_loop.ControlConfig(num_steps=config.num_steps, noise=config.noise)
    planner = make_planner(
        pcfg, model.predict, _objective(config.objective, model, diagnostic, config.state_penalty)
    )
    log(
        f"checkpoint step {step} of {workdir}; objective {config.objective}; "
        f"{config.num_episodes} episodes x {config.num_steps} steps, H={pcfg.horizon}, "
        f"{pcfg.iterations} iterations"
    )
    log(
        "compiling the closed loop (one program per target shape; about a minute each on a "
        "2-core CPU), then planning"
    )

    t0 = time.perf_counter()
    targets, traj = closed_loop.run_episodes(
        env, model, planner, pcfg, ccfg, params, config.seed, config.num_episodes
    )
    wall = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    meta = {
        "env": "mpl_hand",
        "env_config": repr(env.config),
        "policy": f"mpc:{config.objective}",
        "seed": config.seed,
        "backend": "mjx",
        "episode_length": config.num_steps,
        "num_episodes": config.num_episodes,
        "control_period_s": env.dt,
        "checkpoint": os.path.abspath(workdir),
        "checkpoint_step": step,
        "planner_config": dataclasses.asdict(pcfg),
        "control_config": dataclasses.asdict(ccfg),
    }
    ds = closed_loop.to_dataset(env, traj, targets, np.arange(config.num_episodes), meta)
    data_lib.save(os.path.join(out, "trajectories.npz"), ds)

    rewards = np.asarray(traj.rewards, np.float64)  # [N, T]
    finite = np.all(np.isfinite(rewards), axis=1)
    summary = {
        "objective": config.objective
        + (f" + {config.state_penalty:g} x state spread" if config.state_penalty else ""),
        "checkpoint": meta["checkpoint"],
        "checkpoint_step": step,
        "num_episodes": config.num_episodes,
        "num_steps": config.num_steps,
        "horizon": pcfg.horizon,
        "iterations": pcfg.iterations,
        "noise": config.noise,
        "reward": "sum of the 5 distal touch sensors of x_{t+1}, summed over t (per episode)",
        "reward_per_episode": np.where(finite, rewards.sum(1), np.nan),
        "mean_reward_per_episode": float(rewards[finite].sum(1).mean()) if finite.any() else None,
        "mean_reward_per_step": float(rewards[finite].mean()) if finite.any() else None,
        "contact_fraction": float(np.mean(traj.contact)),
        "planner_objective_mean_first_iterate": float(np.nanmean(traj.objective[..., 0])),
        "planner_objective_mean_returned": float(np.nanmean(traj.objective[..., -1])),
        "num_unstable_dropped": ds.meta["num_unstable_dropped"],
        "steps_with_non_finite_planner_input": int((~traj.plan_input_finite).sum()),
        "shape_class": np.asarray(targets.shape_class).tolist(),
        "wall_s_incl_compile": wall,
    }
    reference = None
    if config.compare_scripted or diagnostic is not None:
        ref_summary, reference = scripted_reference(env, rewards, finite, config.seed)
        if config.compare_scripted:
            summary.update(ref_summary)
    if diagnostic is not None:
        summary["identification"] = identification(
            diagnostic, ds, reference, config.identify_every, config.diagnostic
        )
        io.write_json(os.path.join(out, "identification.json"), summary["identification"])
    summary = io.to_jsonable(summary)  # NaN (an unstable episode) -> null
    io.write_json(os.path.join(out, "reward.json"), summary)
    log(
        f"fingertip reward per episode {_fmt(summary['reward_per_episode'])} (mean per step "
        f"{_fmt(summary['mean_reward_per_step'])}); contact in {summary['contact_fraction']:.1%} "
        f"of steps; {wall:.1f} s incl. compile -> {out}"
    )
    if config.compare_scripted:
        log(
            f"scripted grasp on the same targets: {_fmt(summary['scripted_reward_per_episode'])}; "
            f"mean MPC / scripted (x_1..x_T-1) {_fmt(summary['mean_mpc_over_scripted'])}"
        )

    if diagnostic is not None:
        last = summary["identification"]["by_step"][-1]
        log(
            f"the diagnostic's shape accuracy at step {last['step']}: MPC "
            f"{last['plan_accuracy']:.2f} (CE {last['plan_ce']:.3f}), scripted grasp "
            f"{last['reference_accuracy']:.2f} (CE {last['reference_ce']:.3f}), "
            f"{summary['identification']['num_episodes']} targets"
        )

    png = os.path.join(out, "planned_vs_realised.png")
    plot_planned_vs_realised(traj, list(env.sensor_names), list(config.plot_sensors), png, env.dt)
    log(f"wrote {png}")
    if config.render:
        ok, reason = render.gl_available()
        if not ok:
            log(f"skipping the GIF: {reason}")
        else:
            target = jax.tree.map(lambda x: x[0], targets)
            frames = render.episode_frames(env, target, np.asarray(traj.actions[0]), every=2)
            gif = os.path.join(out, "episode0.gif")
            render.write_gif(gif, frames, fps=1 / (2 * env.dt))
            log(f"wrote {gif} (C MuJoCo replay of episode 0's executed actions)")
    _, html = write_report(out, summary)
    log(f"report: {html}")
    return summary


def write_report(out: str, summary: dict) -> tuple[str, str]:
    """``report.md`` and ``report.html`` in ``out`` from ``reward.json``'s ``summary``, with
    the planned-vs-realised figure and, when it was rendered, ``episode0.gif``."""
    from preco_jax import provenance
    from preco_jax import report_doc as doc

    def f(v):
        return "n/a" if v is None else f"{v:.2f}"

    scripted = summary.get("scripted_reward_per_episode")
    rows = [
        [i, f(r), f(scripted[i]) if scripted else "-", summary["shape_class"][i]]
        for i, r in enumerate(summary["reward_per_episode"])
    ]
    ratio = summary.get("mean_mpc_over_scripted")
    intro = doc.Paragraph(
        f"{summary['num_episodes']} closed-loop episodes of {summary['num_steps']} steps planning "
        f"`{summary['objective']}` (horizon {summary['horizon']}, {summary['iterations']} Adam "
        f"iterations, noise {summary['noise']}) with the PreCo of `{summary['checkpoint']}` at step "
        f"{summary['checkpoint_step']}. Reward: {summary['reward']}; mean per episode "
        f"{f(summary['mean_reward_per_episode'])}, contact in {summary['contact_fraction']:.1%} of "
        "steps" + (f"; MPC / scripted grasp on the same targets: {f(ratio)}." if ratio else ".")
    )
    blocks = [
        doc.Figure(
            "planned_vs_realised.png",
            "Episode 0: realised sensors, the plans "
            "from t = 0 and t = T/2, and the one-step predictions",
        )
    ]
    if os.path.exists(os.path.join(out, "episode0.gif")):
        blocks.append(doc.Figure("episode0.gif", "Episode 0 replayed on C MuJoCo"))
    sections = (
        doc.section(
            "Reward per episode",
            doc.table(
                ["episode", "MPC reward", "scripted grasp", "shape class"], rows, id="headline"
            ),
        ),
        *_identification_section(summary.get("identification")),
        doc.section("Figures", *blocks),
        provenance.run_section(provenance.run_info()),
    )
    return doc.write(doc.Document("MPC run", (intro,), sections), out)


def _identification_section(ident: dict | None) -> tuple:
    from preco_jax import report_doc as doc

    if ident is None:
        return ()
    rows = [
        [
            r["step"],
            f"{r['plan_accuracy']:.2f}",
            f"{r['reference_accuracy']:.2f}",
            f"{r['plan_ce']:.3f}",
            f"{r['reference_ce']:.3f}",
            f"{r['plan_lower_ce']:.2f}",
        ]
        for r in ident["by_step"]
    ]
    intro = doc.Paragraph(
        f"The diagnostic of `{ident['diagnostic']}` reads the shape off the PreCo states of "
        f"what the hand sensed, on the {ident['num_episodes']} targets both the MPC and the "
        f"scripted grasp kept stable (a uniform guess: CE {ident['uniform_ce']:.3f} nats)."
    )
    header = ["step", "MPC accuracy", "scripted accuracy", "MPC CE", "scripted CE"]
    table = doc.table([*header, "P(MPC CE lower)"], rows, id="identification")
    return (doc.section("Shape identification", intro, table),)


def scripted_reference(env, rewards: np.ndarray, finite: np.ndarray, seed: int):
    """The scripted grasp (the passive data's policy) on the same targets, as a reference:
    ``(summary, episodes)``.

    ``rewards [N, T]`` are the MPC episodes' per-step rewards, ``finite [N]`` which of them
    stayed stable. The scripted episodes hold x_0..x_{T-1}, so both rewards are summed over
    x_1..x_{T-1}."""
    n, t = rewards.shape
    ref = collect.collect_chunk(env, "grasp", "mujoco", seed, 0, n, t)
    scripted = np.full(n, np.nan)
    idx = np.asarray(ref.labels["episode_index"])
    scripted[idx] = ref.observations[:, 1:, fingertip_touch_indices()].sum((1, 2))
    mpc = np.where(finite, rewards[:, : t - 1].sum(1), np.nan)
    return {
        "reference": "scripted grasp on the same targets; rewards over x_1..x_{T-1}",
        "mpc_reward_per_episode_to_T-1": mpc,
        "scripted_reward_per_episode": scripted,
        "mean_mpc_over_scripted": reward_ratio(mpc, scripted),
    }, ref


def reward_ratio(mpc: np.ndarray, scripted: np.ndarray) -> float | None:
    """Mean MPC over mean scripted reward on the episodes where both are finite (``[N]``
    each, NaN where unstable). None, not NaN, without such a pair or when the scripted
    grasp never touched there: a ratio to zero reward says nothing."""
    both = np.isfinite(scripted) & np.isfinite(mpc)
    if not both.any() or scripted[both].mean() <= 0:
        return None
    return float(mpc[both].mean() / scripted[both].mean())


def plot_planned_vs_realised(
    traj, names: list[str], sensors: list[str], path: str, dt: float
) -> None:
    """Episode 0: realised sensors, the plans made at t=0 and t=T/2, one-step predictions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_len, h = traj.plan_controls.shape[1:3]
    mid = t_len // 2
    real = np.concatenate([traj.observations[0], traj.final_observation[0][None]])
    fig, axes = plt.subplots(len(sensors), 1, figsize=(8, 2.2 * len(sensors)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), sensors, strict=True):
        i = names.index(name)
        ax.plot(np.arange(t_len + 1) * dt, real[:, i], "k", label="realised")
        for s, c in ((0, "tab:blue"), (mid, "tab:orange")):
            ts = (s + 1 + np.arange(h)) * dt
            ax.plot(
                ts, traj.plan_means[0, s, :, i], "--", color=c, label=f"plan at t={s * dt:.2f}s"
            )
        ax.plot(
            np.arange(t_len) * dt,
            traj.predicted_means[0, :, i],
            ":",
            color="tab:green",
            label="one-step prediction",
        )
        ax.set_ylabel(name, fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="best")
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
