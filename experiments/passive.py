"""The passive awareness experiment (paper Section 6.2, Fig. 4), end to end.

    python -m experiments.passive --preset=tiny --workdir=runs/passive_tiny
    python -m experiments.passive --preset=tiny --workdir=runs/p3 --seeds=0,1,2
    python -m experiments.passive --preset=paper --workdir=runs/paper --time_budget_s=540

Per seed, in ``WORKDIR/seed_<s>/``: collect grasp data -> train PreCo (overshooting) ->
train the diagnostic and the MLP, LSTM, RandLSTM baselines -> evaluate on the test split
-> figures. Each finished stage writes ``stages/<name>.json`` (atomically, with its wall
time); a rerun skips it, and an interrupted stage resumes from its own checkpoints. Then
``WORKDIR/metrics.json`` and ``WORKDIR/report.md`` are (re)written from the stage outputs.
With ``--time_budget_s`` the run stops after the chunk that crosses the budget; rerun the
same command to continue. Bad flags or inputs stop with one line on stderr, exit status 1.

Several hosts (``experiments/distributed_flags.py`` flags): PreCo training spans every
host's devices; the other stages run whole on each process, so give each its own
``--workdir`` (local disk).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

from absl import app, flags

from experiments import distributed_flags
from preco_jax.passive.report import fmt, read_json, write_json, write_outputs

_PRESET = flags.DEFINE_enum(
    "preset", "tiny", ["smoke", "tiny", "medium", "paper"], "experiment size"
)
_WORKDIR = flags.DEFINE_string("workdir", None, "output directory (created; resumed if present)")
_SEEDS = flags.DEFINE_string("seeds", "0", "comma-separated seeds, e.g. 0,1,2")
_BUDGET = flags.DEFINE_float("time_budget_s", 0.0, "stop after the chunk crossing this (0: none)")
_UNROLL = flags.DEFINE_integer(
    "scan_unroll", 1, "PreCo scan steps per loop iteration: speed only, a run may resume under "
    "another value", lower_bound=1,
)  # fmt: skip
_RENDER = flags.DEFINE_bool(
    "render",
    False,
    "render the first test episode to WORKDIR/episode0.gif (needs OpenGL, e.g. MUJOCO_GL=egl)",
)


@dataclasses.dataclass(frozen=True)
class Preset:
    num_episodes: int
    episode_length: int
    test_fraction: float
    preco: dict  # overrides of preco_jax.config's base preset
    preco_base: str
    preco_steps: int
    preco_chunk: int
    probe_hidden: int
    probe_steps: int
    probe_chunk: int
    probe_batch: int
    probe_lr: float
    num_boot: int
    collect_chunk: int


_HAND = dict(observation_size=132, action_size=13)
_SMALL = dict(
    control_embed_hidden_size=32, control_embed_size=16, sensor_embed_hidden_size=64,
    sensor_embed_size=32, preco_hidden_size=32, mean_hidden_size=64,
    likelihood_mixture_hidden_size=32, stddev_depth=0,
)  # fmt: skip
_PAPER_WIDTHS = (
    "control_embed_hidden_size", "control_embed_size", "sensor_embed_hidden_size",
    "sensor_embed_size", "preco_hidden_size", "mean_hidden_size", "stddev_hidden_size",
    "likelihood_mixture_hidden_size",
)  # fmt: skip
PRESETS = {
    "smoke": Preset(
        num_episodes=12, episode_length=30, test_fraction=0.25,
        preco={**_HAND, **_SMALL, "num_overshoot_steps": 3, "batch_size": 4, "remat": False,
               "eval_batch_size": 8},
        preco_base="tiny", preco_steps=3, preco_chunk=2, probe_hidden=16, probe_steps=4,
        probe_chunk=2, probe_batch=4, probe_lr=1e-3, num_boot=50, collect_chunk=12,
    ),
    "tiny": Preset(
        num_episodes=200, episode_length=200, test_fraction=0.25,
        preco={**_HAND, **_SMALL, "num_overshoot_steps": 4, "batch_size": 8, "remat": False,
               "adam_learning_rate": 3e-3, "eval_batch_size": 50},
        preco_base="tiny", preco_steps=450, preco_chunk=150, probe_hidden=32, probe_steps=600,
        probe_chunk=300, probe_batch=16, probe_lr=3e-3, num_boot=500, collect_chunk=200,
    ),
    # Between the two, for a CPU (45 min on 2 shared cores, measured): the paper's passive layer layout at
    # 64 units, K=10, 900 episodes. Not a paper setting.
    "medium": Preset(
        num_episodes=900, episode_length=200, test_fraction=1 / 6,
        preco={**{k: 64 for k in _PAPER_WIDTHS}, "num_overshoot_steps": 10, "batch_size": 16,
               "remat": False, "adam_learning_rate": 1e-3, "eval_batch_size": 50},
        preco_base="passive", preco_steps=3000, preco_chunk=500, probe_hidden=64,
        probe_steps=2000, probe_chunk=500, probe_batch=32, probe_lr=1e-3, num_boot=500,
        collect_chunk=300,
    ),
    # Paper Table 2 passive hyperparameters (132 sensors, 13 actions, K=30, lr 2.5e-4).
    "paper": Preset(
        num_episodes=6000, episode_length=200, test_fraction=1 / 6, preco={"batch_size": 16},
        preco_base="passive", preco_steps=20000, preco_chunk=1000, probe_hidden=128,
        probe_steps=5000, probe_chunk=1000, probe_batch=32, probe_lr=1e-3, num_boot=1000,
        collect_chunk=500,
    ),
}  # fmt: skip


class BudgetExceeded(Exception):
    """The time budget ran out between chunks; rerunning continues."""


class _Stages:
    """Stage bookkeeping of one seed: ``stages/<name>.json`` marks a finished stage."""

    def __init__(self, root: str, deadline: float | None):
        self.dir = os.path.join(root, "stages")
        os.makedirs(self.dir, exist_ok=True)
        self.deadline = deadline

    def done(self, name: str) -> bool:
        return os.path.exists(os.path.join(self.dir, f"{name}.json"))

    def run(self, name: str, fn, log):
        path = os.path.join(self.dir, f"{name}.json")
        if os.path.exists(path):
            log(f"[{name}] done earlier ({read_json(path)['wall_s']:.1f} s), skipping")
            return read_json(path)
        partial = os.path.join(self.dir, f"{name}.partial.json")
        spent = read_json(partial)["wall_s"] if os.path.exists(partial) else 0.0
        t0 = time.time()
        try:
            info = fn() or {}
        except BudgetExceeded:
            write_json(partial, {"wall_s": spent + time.time() - t0})
            raise
        rec = {"wall_s": spent + time.time() - t0, "resumed": spent > 0, **info}
        write_json(path, rec)
        if os.path.exists(partial):
            os.unlink(partial)
        log(f"[{name}] finished in {rec['wall_s']:.1f} s")
        return rec

    def check_budget(self):
        if self.deadline is not None and time.time() > self.deadline:
            raise BudgetExceeded


# How far re-collected per-sensor means and stds may move, in units of the original std,
# before the data count as other data. Not calibrated across hosts: with the same targets
# the difference is numerical noise amplified by contacts; a changed policy or env moves
# the statistics far more (the test shifts one sensor by 0.2 std and is refused).
_STATS_TOL = 0.05


def recollection_mismatch(original: dict, again: dict) -> str:
    """Why re-collected data (``again``) are not the original's, or '' when they are the
    same targets and the same distribution (their bits may differ between hosts)."""
    import numpy as np

    if "targets_fingerprint" not in original or "sensor_stats" not in original:
        return "the original record has no targets fingerprint or sensor statistics"
    if again["targets_fingerprint"] != original["targets_fingerprint"]:
        return "other targets"
    a, b = original["sensor_stats"], again["sensor_stats"]
    std = np.maximum(np.asarray(a["std"]), 1e-6)
    if len(a["mean"]) != len(b["mean"]):
        return "another number of sensors"
    dev = max(np.max(np.abs(np.subtract(b["mean"], a["mean"])) / std),
              np.max(np.abs(np.subtract(b["std"], a["std"])) / std))  # fmt: skip
    if not dev <= _STATS_TOL:
        return f"sensor statistics moved by {dev:.3g} std (> {_STATS_TOL})"
    return ""


def _append_json_list(path: str, item: dict) -> None:
    items = read_json(path) if os.path.exists(path) else []
    write_json(path, [*items, item])


def run_seed(preset: Preset, root: str, seed: int, deadline: float | None, log=print,
             scan_unroll: int = 1) -> dict:  # fmt: skip
    """Runs (or resumes) every stage for one seed in ``root``; returns the stage records."""
    import jax
    import numpy as np

    import envs
    from preco_jax import data
    from preco_jax.collection import collect
    from preco_jax.config import get_preset
    from preco_jax.diagnostics import evaluation
    from preco_jax.diagnostics import probes as diagnostics
    from preco_jax.model.preco import compute_normalizer, make_preco
    from preco_jax.training.checkpoint import make_checkpointer
    from preco_jax.training.train import data_ids, train

    os.makedirs(root, exist_ok=True)
    st = _Stages(root, deadline)
    rec = {}
    data_path = os.path.join(root, "data.npz")

    def do_collect():
        env = envs.make("mpl_hand")
        ds = collect.collect(env, "grasp", preset.num_episodes, preset.episode_length, "mujoco",
                             seed, data_path, chunk_size=preset.collect_chunk, log=log)  # fmt: skip
        return {"num_episodes": ds.num_episodes, "contact_fraction": float(ds.contact.mean()),
                "fingerprint": data.fingerprint(ds),
                "targets_fingerprint": data.targets_fingerprint(ds),
                "sensor_stats": data.sensor_statistics(ds)}  # fmt: skip

    rec["collect"] = st.run("collect", do_collect, log)
    later = ["train_preco", "eval_preco", *(f"probe_{k}" for k in diagnostics.KINDS),
             "evaluate", "figures"]  # fmt: skip
    if all(st.done(name) for name in later):
        # A finished seed needs no data: a carried workdir need not re-collect it per call.
        return {**rec, **{name: st.run(name, None, log) for name in later}}
    recollected = None
    if not os.path.exists(data_path):
        # A workdir carried between machines without its (large) dataset: regenerate it from
        # the seed and prove it is the same data (bitwise on one host; across hosts the same
        # targets and sensor statistics, see recollection_mismatch).
        log(f"[collect] {data_path} is missing: re-collecting (deterministic given the seed)")
        again = do_collect()
        want = rec["collect"].get("fingerprint")
        if want is not None and again["fingerprint"] != want:
            why = recollection_mismatch(rec["collect"], again)
            if why:
                os.replace(data_path, data_path + ".mismatch")
                raise ValueError(
                    f"{data_path}: re-collected data differ from the original (fingerprint "
                    f"{again['fingerprint']} vs {want}: {why}); moved to data.npz.mismatch, "
                    "the workdir's models were trained on other data"
                )
            log(f"[collect] re-collected data differ from the original in the last bits "
                f"(fingerprint {again['fingerprint']} vs {want}; same targets, sensor "
                f"statistics within {_STATS_TOL} std): continuing on them, recorded in "
                "stages/recollections.json")  # fmt: skip
            recollected = {"time": time.time(), "fingerprint": again["fingerprint"],
                           "original": want}  # fmt: skip
    ds = data.load(data_path)
    train_ds, test_ds = data.split(ds, preset.test_fraction, seed)
    config = get_preset(preset.preco_base, **preset.preco, scan_unroll=scan_unroll)
    preco = make_preco(config)
    preco_dir = os.path.join(root, "preco")
    if recollected is not None:
        # train.py refuses to resume on data of another fingerprint; these were checked to
        # be the same targets and distribution, so the PreCo run is pointed at them.
        run_path = os.path.join(preco_dir, "run.json")
        if os.path.exists(run_path):
            info = read_json(run_path)
            recollected["run_data_before"] = {k: info.get(k) for k in ("train_data", "test_data")}
            write_json(run_path, {**info, **data_ids(train_ds, test_ds)})
        _append_json_list(os.path.join(root, "stages", "recollections.json"), recollected)
    preco_params = None

    def train_preco(target):
        # Start from the newest checkpoint: starting at 0 would spend each budgeted call
        # re-reaching the first chunk and never get further.
        ckpt = make_checkpointer(os.path.join(preco_dir, "checkpoints"))
        try:
            step = max(ckpt.steps(), default=0)
        finally:
            ckpt.close()
        while True:
            step = min(target, step + preset.preco_chunk)  # = target: load the finished run
            r = train(config, train_ds, test_ds, preco_dir, num_steps=step, seed=seed,
                      checkpoint_every=preset.preco_chunk, eval_every=preset.preco_chunk,
                      log_every=max(1, preset.preco_chunk // 3), log=log)  # fmt: skip
            if step >= target:
                return r
            st.check_budget()

    def do_preco():
        nonlocal preco_params
        r = train_preco(preset.preco_steps)
        preco_params = r.params
        return {"steps": r.step, "test_loss": r.test_metrics.get("loss")}

    rec["train_preco"] = st.run("train_preco", do_preco, log)

    probe_cfg = diagnostics.ProbeConfig(
        hidden_size=preset.probe_hidden, batch_size=preset.probe_batch,
        learning_rate=preset.probe_lr, scan_unroll=scan_unroll,
    )  # fmt: skip
    nz = compute_normalizer(train_ds.observations, train_ds.actions)
    size = np.asarray(train_ds.labels["size"], np.float64)
    size_mean, size_std = size.mean(0), np.maximum(size.std(0), 1e-6)
    probes_dir = os.path.join(root, "probes")
    os.makedirs(probes_dir, exist_ok=True)

    def get_preco_params():
        nonlocal preco_params
        if preco_params is None:
            preco_params = train_preco(preset.preco_steps).params
        return preco_params

    def do_eval_preco():
        from preco_jax.training import model_eval

        r = model_eval.report(preco, get_preco_params(), train_ds, test_ds,
                              os.path.join(preco_dir, "eval"))  # fmt: skip
        return {"nll_h1": r["model_nll_per_horizon"][0],
                "persistence_h1": r["persistence_nll_per_horizon"][0],
                "one_step_by_group": r["one_step_by_group"]}  # fmt: skip

    rec["eval_preco"] = st.run("eval_preco", do_eval_preco, log)
    state_stats = None

    def get_state_stats():
        nonlocal state_stats
        if state_stats is None:
            state_stats = diagnostics.state_statistics(preco, get_preco_params(), train_ds)
        return state_stats

    def probe_and_init(kind, k):
        probe = diagnostics.make_probe(kind, probe_cfg, preco)
        kw = {"size_mean": size_mean, "size_std": size_std}
        if kind == "diagnostic":
            kw["preco_params"] = get_preco_params()
            kw["feat_mean"], kw["feat_std"] = get_state_stats()
        else:
            kw.update(obs_mean=nz["obs_mean"], obs_std=nz["obs_std"])
        return probe, probe.init(jax.random.PRNGKey(1000 * seed + k), **kw)

    for k, kind in enumerate(diagnostics.KINDS):

        def do_probe(kind=kind, k=k):
            probe, params = probe_and_init(kind, k)
            path = os.path.join(probes_dir, f"{kind}.msgpack")
            done = diagnostics.saved_step(path)  # as train_preco: continue, not restart
            while True:
                done = min(preset.probe_steps, done + preset.probe_chunk)
                _, losses = diagnostics.train_probe(
                    probe, params, train_ds, done, seed + 17 * k, path,
                    chunk_steps=preset.probe_chunk, log=log,
                )  # fmt: skip
                if done >= preset.probe_steps:
                    return {"steps": done, "train_loss_per_chunk": losses}
                st.check_budget()

        fresh = not st.done(f"probe_{kind}")
        rec[f"probe_{kind}"] = st.run(f"probe_{kind}", do_probe, log)
        if fresh:  # a skipped stage spent nothing: checking would stop every rerun here
            st.check_budget()

    eval_dir = os.path.join(root, "eval")
    os.makedirs(eval_dir, exist_ok=True)

    def do_eval():
        results = {}
        for k, kind in enumerate(diagnostics.KINDS):
            probe, template = probe_and_init(kind, k)
            params = diagnostics.load_params(os.path.join(probes_dir, f"{kind}.msgpack"), template)
            results[kind] = diagnostics.make_eval_fn(probe)(params, test_ds)
            np.savez(os.path.join(eval_dir, f"{kind}.npz"), **results[kind])
        summary = evaluation.summarize(results, test_ds.labels["shape_class"],
                                       test_ds.labels["phase"], preset.num_boot, seed)  # fmt: skip
        write_json(os.path.join(eval_dir, "summary.json"), summary)
        return {"num_test_episodes": test_ds.num_episodes}

    rec["evaluate"] = st.run("evaluate", do_eval, log)

    def do_figures():
        summary = read_json(os.path.join(eval_dir, "summary.json"))
        title = f"passive, seed {seed} (n={summary['num_episodes']} test episodes)"
        evaluation.plot_fig4(summary, os.path.join(root, "fig4.png"), title)
        evaluation.plot_accuracy(summary, os.path.join(root, "accuracy.png"), title)
        return {}

    rec["figures"] = st.run("figures", do_figures, log)
    return rec


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds must be distinct non-negative integers, got {text!r}")
    return seeds


def run(preset_name: str, workdir: str, seeds, time_budget_s: float = 0.0, log=print,
        scan_unroll: int = 1) -> dict:  # fmt: skip
    """The whole experiment; returns the metrics written to ``workdir/metrics.json``.

    ``scan_unroll`` (PreCoConfig's) changes the speed, not the results.
    """
    preset = PRESETS[preset_name]
    os.makedirs(workdir, exist_ok=True)
    cfg_path = os.path.join(workdir, "experiment.json")
    spec = {"preset": preset_name, **json.loads(json.dumps(dataclasses.asdict(preset)))}
    if os.path.exists(cfg_path) and read_json(cfg_path) != spec:
        raise ValueError(f"{workdir} holds a run of another preset/config; use a new --workdir")
    write_json(cfg_path, spec)
    deadline = time.time() + time_budget_s if time_budget_s > 0 else None
    records = {}
    t0 = time.time()
    for s in seeds:
        log(f"=== seed {s} ===")
        records[s] = run_seed(preset, os.path.join(workdir, f"seed_{s}"), s, deadline, log,
                              scan_unroll)  # fmt: skip
    metrics = write_outputs(workdir, preset_name, preset, seeds, records)
    log(f"total {time.time() - t0:.1f} s; report: {os.path.join(workdir, 'report.md')}")
    for s in seeds:
        o = metrics["per_seed"][str(s)]["open_phase"]
        log(f"seed {s} open-phase mean median CE: "
            + ", ".join(f"{k} {fmt(v)}" for k, v in o.get("mean_median_ce", {}).items()))  # fmt: skip
    return metrics


def render_first_test_episode(preset_name: str, workdir: str, seed: int, log=print) -> str:
    """Re-simulates seed ``seed``'s first test episode and renders it to
    ``workdir/episode0.gif`` (+ ``episode0_sheet.png``); returns the GIF's path."""
    import envs
    from preco_jax import data
    from preco_jax.collection import collect

    preset = PRESETS[preset_name]
    ds = data.load(os.path.join(workdir, f"seed_{seed}", "data.npz"))
    _, test_ds = data.split(ds, preset.test_fraction, seed)
    i = int(test_ds.labels["episode_index"][0])
    shape = ("box", "cylinder", "ellipsoid")[int(test_ds.labels["shape_class"][0])]
    path = os.path.join(workdir, "episode0.gif")
    sheet = collect.render_episode(envs.make("mpl_hand"), "grasp", seed, i,
                                   preset.episode_length, path)  # fmt: skip
    log(f"rendered test episode {i} (a {shape}) to {path} and {sheet}")
    return path


def main(argv) -> None:
    distributed_flags.initialize()
    if len(argv) > 1:
        print(f"error: unexpected arguments {argv[1:]}", file=sys.stderr)
        sys.exit(1)
    from absl import logging

    logging.set_verbosity(logging.WARNING)
    try:
        if not _WORKDIR.value:
            raise ValueError("--workdir is required")
        if _BUDGET.value < 0:
            raise ValueError("--time_budget_s must be >= 0")
        seeds = parse_seeds(_SEEDS.value)
        log = lambda m: print(m, flush=True)  # noqa: E731
        run(_PRESET.value, _WORKDIR.value, seeds, _BUDGET.value, log=log,
            scan_unroll=_UNROLL.value)  # fmt: skip
        if _RENDER.value:
            try:
                render_first_test_episode(_PRESET.value, _WORKDIR.value, seeds[0], log)
            except RuntimeError as e:  # no OpenGL: the results above are complete
                raise ValueError(f"--render: {e}") from None
    except BudgetExceeded:
        print("time budget reached; rerun the same command to continue", flush=True)
        sys.exit(0)
    except (ValueError, OSError, FloatingPointError) as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main)
