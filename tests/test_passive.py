"""The passive experiment end to end at smoke size: artefacts, resume, clear errors."""

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from preco_jax import budget, data
from preco_jax.diagnostics import probes as probes_lib
from preco_jax.experiment.stages import Stages
from preco_jax.passive import pipeline, sizes, stages

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "experiments.passive", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory):
    # In-process, so that the budgeted and re-collecting runs below reuse its compiles.
    d = str(tmp_path_factory.mktemp("passive"))
    logs = []
    pipeline.run("smoke", d, [0], logs.append)
    return d, "\n".join(logs)


def test_smoke_pipeline_writes_every_artefact(smoke_dir):
    d, _ = smoke_dir
    with open(os.path.join(d, "metrics.json")) as f:
        m = json.load(f)
    t = sizes.SIZES["smoke"].episode_length
    for k in ("diagnostic", "mlp", "lstm", "randlstm"):
        assert len(m[k]) == t and all(isinstance(v, float) for v in m[k])
    assert len(m["phase"]) == t and set(m["phase"]) <= {"open", "closing", "closed", "opening"}
    s0 = os.path.join(d, "seed_0")
    for name in (
        "fig4.png",
        "fig4.json",
        "accuracy.png",
        "accuracy.json",
        "eval/summary.json",
        "eval/diagnostic.npz",
        "data.npz",
        "preco_eval/eval.json",
        "oracle.json",
        *(
            f"preco_eval/{f}"
            for f in (
                "calibration.json",
                "calibration.npz",
                "bands.png",
                "reliability.png",
                "pit.png",
                "coverage.png",
            )
        ),
    ):
        assert os.path.getsize(os.path.join(s0, name)) > 0, name
    for name in ("probes/randlstm/4", "preco/run.json", "stages/train_preco.json"):
        assert os.path.exists(os.path.join(d, name)), name
    assert not os.path.exists(os.path.join(d, "oracle"))
    assert os.path.getsize(os.path.join(d, "report.html")) > 0  # opened in a browser below
    report = open(os.path.join(d, "report.md")).read()
    assert "seed_0/fig4.png" in report and "Stage wall times" in report
    assert "ln 3 = 1.099" in report and "**Verdict**: seed 0:" in report
    assert m["per_seed"]["0"]["verdict"]["sentence"] in report
    assert (
        "## Linear probe by window" in report and "Not fitted: seed 0, rest: " in report
    )  # smoke episodes never rest
    assert "## Sensitivity: the smallest shape code the diagnostic and the MLP read" in report
    assert m["per_seed"]["0"]["verdicts"]["release"]["sentence"].count("Sensitivity: ") == 1
    # The oracle is the same model with the label's one-hot in its actions, a lane of the
    # PreCo program, scored on the test split's pairs (the 'all' window is every pair the
    # loss scores).
    with open(os.path.join(d, "preco", "run.json")) as f:
        run = json.load(f)
    assert run["config"]["action_size"] == 13 + 3 and run["lanes"] == ["plain/0", "oracle/0"]
    check = m["per_seed"]["0"]["oracle_check"]
    assert check["windows"]["all"]["share"] == 1.0 and check["windows"]["all"]["pairs"] > 0
    assert "## Does the loss ask for memory? The oracle check" in report
    assert "| 0 | all |" in report and "**Seed 0**: " in report
    h = sizes.SIZES["smoke"].calibration_horizon
    with open(os.path.join(s0, "preco_eval", "calibration.json")) as f:
        cal = json.load(f)
    with open(os.path.join(s0, "stages", "calibrate_preco.json")) as f:
        rec = json.load(f)
    assert cal["horizons"] == list(range(1, h + 1)) and cal["starts"] == [0, 10]
    assert {"jointpos", "touch", "all"} <= set(cal["groups"]) and cal["groups"]["all"][
        "dims"
    ] == 132
    assert len(cal["groups"]["touch"]["coverage"]["model"][1]) == h
    assert rec["groups"]["all"]["coverage90"] == [
        cal["groups"]["all"]["coverage"]["model"][1][k - 1] for k in rec["table_horizons"]
    ]
    assert f"## PreCo model: calibration of open-loop predictions, horizons 1..{h}" in report
    assert "**Goal: 90% intervals cover 85%-95% at every horizon**" in report
    assert "**Calibration goal, seed 0**: met for " in report
    assert "seed_0/preco_eval/bands.png" in report


def test_report_html_opens_in_a_browser_with_every_figure_and_the_episode(
    smoke_dir, tmp_path, chromium
):
    """The smoke run's report.html, with the rendered episode where OpenGL is available
    (``--render``): in headless Chromium it loads offline without errors, every figure
    decodes, the headline table holds the seed's windows; its screenshot is written."""
    import markupsafe
    from PIL import Image

    from envs import render

    d = tmp_path / "run"
    shutil.copytree(smoke_dir[0], d)
    gl, _ = render.gl_available()
    if gl:
        metrics = pipeline.run("smoke", str(d), [0], lambda s: None, render=True)
    else:  # the report is still written, without the episode, before the error
        with pytest.raises(ValueError, match="rendering needs OpenGL"):
            pipeline.run("smoke", str(d), [0], lambda s: None, render=True)
        metrics = json.loads((d / "metrics.json").read_text())
    page = (d / "report.html").read_text()
    assert str(markupsafe.escape(metrics["per_seed"]["0"]["verdict"]["sentence"])) in page
    seen = chromium.probe(str(d / "report.html"))
    assert seen["errors"] == [] and seen["resources"] == []
    kinds = [i["src"].split(";")[0] for i in seen["images"]]
    # the PreCo evaluation, its four calibration figures, fig4 and accuracy; the episode's
    # GIF and its contact sheet
    assert kinds == ["data:image/png"] * 7 + (["data:image/gif", "data:image/png"] if gl else [])
    assert all(i["complete"] and i["width"] > 100 and i["height"] > 100 for i in seen["images"])
    assert ("Rendered episode" in seen["headings"]) == gl
    assert "Run: command, versions, hardware" in seen["headings"]
    (headline,) = [t for t in seen["tables"] if t["id"] == "headline"]
    assert headline["header"][:4] == ["seed", "window", "episodes", "steps"]
    windows = list(metrics["per_seed"]["0"]["windows"])
    assert windows and [r[:2] for r in headline["rows"]] == [["0", w] for w in windows]
    shot = d / "report_screenshot.png"
    chromium.screenshot(str(d / "report.html"), str(shot))
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (2000, 1200, 3) and pixels.std() > 5  # drawn, not a blank page


def test_the_binary_reruns_a_finished_run_skipping_every_stage(smoke_dir):
    d, _ = smoke_dir
    before = os.path.getmtime(os.path.join(d, "stages", "train_preco.json"))
    r = _cli("--config=smoke", f"--workdir={d}")
    assert r.returncode == 0, r.stderr[-2000:]
    for stage in ("collect", "train_preco", "calibrate_preco", "probe_lstm", "evaluate", "figures"):
        assert f"[{stage}] done earlier" in r.stdout
    assert os.path.getmtime(os.path.join(d, "stages", "train_preco.json")) == before


def test_a_bad_config_override_is_a_one_line_usage_error(tmp_path):
    r = _cli(
        "--config=smoke", f"--workdir={tmp_path / 'run'}", "--config.preco.num_overshoot_step=3"
    )
    assert r.returncode == 2
    assert (
        r.stderr.strip()
        .splitlines()[-1]
        .startswith("error: --config.preco.num_overshoot_step: PreCoConfig has no field")
    )
    assert not os.path.exists(tmp_path / "run")  # refused before anything was written


def test_a_deviation_changes_the_model_and_the_data_and_is_part_of_the_run(smoke_dir, tmp_path):
    # Up to the first PreCo chunk: enough to see the deviations reach the model and the data
    # (the report's naming of a deviation is checked by the two-seed run below).
    d, _ = smoke_dir
    dev = {"preco.num_overshoot_steps": 2, "grasp_cycles": 2, "preco_eval_every": 4}
    for _ in range(4):
        try:
            pipeline.run(
                "smoke", str(tmp_path), [0], lambda s: None, budget.Deadline(0.0), deviations=dev
            )
        except budget.BudgetExceeded:
            pass
        if os.path.exists(tmp_path / "preco" / "run.json"):
            break
    run = json.load(open(tmp_path / "preco" / "run.json"))
    assert run["config"]["num_overshoot_steps"] == 2
    assert (
        json.load(open(os.path.join(d, "preco", "run.json")))["config"]["num_overshoot_steps"] == 3
    )
    assert data.load(tmp_path / "seed_0" / "data.npz").meta["grasp_cycles"] == 2

    def tested_steps(root):
        with open(os.path.join(root, "preco", "metrics.jsonl")) as f:
            return {r["step"] for r in map(json.loads, f) if r["split"] == "test"}

    assert 2 in tested_steps(d) and 2 not in tested_steps(tmp_path)  # checkpoint 2, no eval
    assert json.load(open(tmp_path / "experiment.json"))["deviations"] == dev
    assert "Deviation from the paper" not in open(os.path.join(d, "report.md")).read()
    with pytest.raises(
        ValueError, match=r"different run \(deviations\.grasp_cycles: 2 there, absent now"
    ):
        pipeline.run("smoke", str(tmp_path), [0], lambda s: None)  # without the deviation


def test_workdir_of_another_size_is_refused(smoke_dir):
    d, _ = smoke_dir
    with pytest.raises(ValueError, match=r"different run \(size: 'smoke' there, 'small' now"):
        pipeline.run("small", d, [0], log=lambda s: None)
    with pytest.raises(ValueError, match=r"different run \(seeds: \[0\] there, \[0, 1\] now\)"):
        pipeline.run("smoke", d, [0, 1], log=lambda s: None)
    with pytest.raises(
        ValueError, match=r"different run \(deviations\.probe_steps: absent there, 5 now"
    ):
        pipeline.run("smoke", d, [0], log=lambda s: None, deviations={"probe_steps": 5})


def test_a_workdir_with_plain_and_oracle_trained_apart_is_refused(smoke_dir, tmp_path):
    d, _ = smoke_dir
    shutil.copy(os.path.join(d, "experiment.json"), tmp_path)
    os.makedirs(tmp_path / "preco")
    with open(os.path.join(d, "preco", "run.json")) as f:
        run = json.load(f)
    del run["lanes"]
    json.dump(run, open(tmp_path / "preco" / "run.json", "w"))
    with pytest.raises(ValueError, match="trained as two programs .*use a new --workdir"):
        pipeline.run("smoke", str(tmp_path), [0], log=lambda s: None)


def test_a_workdir_from_before_the_calibration_fields_resumes(smoke_dir, tmp_path):
    # Its experiment.json lacks calibration_horizon/stride; they take the size's values.
    d, _ = smoke_dir
    shutil.copytree(d, tmp_path, dirs_exist_ok=True)
    spec = json.load(open(tmp_path / "experiment.json"))
    for k in (*pipeline.LATER_FIELDS, "deviations"):
        del spec[k]
    json.dump(spec, open(tmp_path / "experiment.json", "w"))
    pipeline.run("smoke", str(tmp_path), [0], log=lambda s: None)  # every stage done: the report
    assert json.load(open(tmp_path / "experiment.json"))["calibration_horizon"] == 10


def test_time_budget_stops_between_chunks_and_reruns_reproduce(smoke_dir, tmp_path):
    # A budget that every chunk crosses: each call stops after one chunk of one stage, and the
    # reruns must end with the uninterrupted run's numbers (the resume paths are bitwise).
    # Some calls also start without data.npz, as after a user deleted the dataset: the
    # re-collected data must be the same, or the curves would differ.
    d, _ = smoke_dir
    data_path = tmp_path / "seed_0" / "data.npz"
    calls = 0
    while True:
        calls += 1
        if calls in (2, 4):  # in train_preco and in the probes
            data_path.unlink()
        try:
            metrics = pipeline.run(
                "smoke", str(tmp_path), [0], lambda s: None, budget.Deadline(0.0)
            )
            break
        except budget.BudgetExceeded:
            assert calls < 40
    assert calls > 5
    assert os.path.exists(tmp_path / "stages" / "train_preco.json")
    assert not [p for p in os.listdir(tmp_path / "stages") if "partial" in p]
    with open(os.path.join(d, "metrics.json")) as f:
        ref = json.load(f)
    for k in ("diagnostic", "mlp", "lstm", "randlstm"):
        assert metrics[k] == ref[k], k


def _without_data(smoke_dir, dest, edit):
    """``dest`` as the smoke workdir with its dataset deleted, its collect record edited."""
    d, _ = smoke_dir
    os.makedirs(dest / "seed_0" / "stages")
    with open(os.path.join(d, "seed_0", "stages", "collect.json")) as f:
        rec = json.load(f)
    assert len(rec["fingerprint"]) == 16 and len(rec["sensor_stats"]["mean"]) == 132
    edit(rec)
    with open(dest / "seed_0" / "stages" / "collect.json", "w") as f:
        json.dump(rec, f)
    with open(dest / "experiment.json", "w") as f:
        f.write(open(os.path.join(d, "experiment.json")).read())
    return dest / "seed_0"


def _other_bits(rec):  # as if another CPU's MuJoCo had produced the original trajectories
    rec["fingerprint"] = "0" * 16


def _other_targets(rec):
    _other_bits(rec)
    rec["targets_fingerprint"] = "1" * 16


def _shifted_sensor(rec):
    _other_bits(rec)
    s = rec["sensor_stats"]
    s["mean"][7] += 0.2 * s["std"][7]


def _old_record(rec):  # a workdir from before targets fingerprints were recorded
    _other_bits(rec)
    del rec["targets_fingerprint"], rec["sensor_stats"]


@pytest.mark.parametrize(
    "edit, why",
    [
        (_other_targets, "other targets"),
        (_shifted_sensor, "sensor statistics moved by 0.2"),
        (_old_record, "no targets fingerprint"),
    ],
)
def test_recollected_data_that_differ_are_refused(smoke_dir, tmp_path, edit, why):
    seed_dir = _without_data(smoke_dir, tmp_path, edit)
    with pytest.raises(ValueError, match=f"re-collected data differ.*{why}"):
        pipeline.run("smoke", str(tmp_path), [0], log=lambda s: None)
    assert (seed_dir / "data.npz.mismatch").exists() and not (seed_dir / "data.npz").exists()


def test_recollected_data_differing_only_in_bits_are_used_and_recorded(smoke_dir, tmp_path):
    # As if the PreCo had been trained on another CPU's bits of the same targets: its
    # run.json names other data, which train.py alone would refuse to resume on.
    seed_dir = _without_data(smoke_dir, tmp_path, _other_bits)
    shutil.copytree(os.path.join(smoke_dir[0], "preco"), tmp_path / "preco")
    with open(tmp_path / "preco" / "run.json") as f:
        run = json.load(f)
    run["train_data"], run["test_data"] = ["other host 1", "other 3"], ["other host 2", "other 4"]
    with open(tmp_path / "preco" / "run.json", "w") as f:
        json.dump(run, f)
    logs = []
    with pytest.raises(budget.BudgetExceeded):  # stops in the first probe, after resuming
        pipeline.run("smoke", str(tmp_path), [0], logs.append, budget.Deadline(0.0))
    assert any("continuing on them" in m for m in logs)
    assert (tmp_path / "stages" / "train_preco.json").exists()
    assert (seed_dir / "data.npz").exists() and not (seed_dir / "data.npz.mismatch").exists()
    with open(seed_dir / "stages" / "recollections.json") as f:
        (entry,) = json.load(f)
    assert entry["original"] == "0" * 16 and entry["fingerprint"] != entry["original"]
    assert entry["run_data_before"] == {"train_data": "other host 1", "test_data": "other host 2"}
    assert entry["oracle_run_data_before"] == {"train_data": "other 3", "test_data": "other 4"}
    with open(os.path.join(smoke_dir[0], "preco", "run.json")) as f:
        ref = json.load(f)
    with open(tmp_path / "preco" / "run.json") as f:  # this machine's bits are the smoke run's
        now = json.load(f)
    assert [now[k] for k in ("train_data", "test_data")] == [ref["train_data"], ref["test_data"]]


def test_seeds_train_as_one_program_each_with_its_outputs(smoke_dir, tmp_path):
    """``--seeds=0,1``: one PreCo program and one program per probe for both seeds; seed 0
    beside seed 1 ends where it ends alone (to the last bits of the vmapped PreCo); a
    deviation is recorded and named in the report."""
    d, _ = smoke_dir
    logs = []
    # The bootstrap's resamples change no per-step loss compared below: a deviation that
    # leaves seed 0's numbers as they are alone, to see how the report names one.
    dev = {"num_boot": 40}
    pipeline.run("smoke", str(tmp_path), [0, 1], logs.append, deviations=dev)
    assert (
        "=== PreCo and the oracle PreCo (told the shape), seeds 0, 1: 4 lanes of one program ==="
        in logs
    )
    assert any(
        m.startswith("training 4 lanes (plain/0, plain/1, oracle/0, oracle/1) on ") for m in logs
    )
    with open(tmp_path / "preco" / "run.json") as f:
        run = json.load(f)
    assert run["seeds"] == [0, 1, 0, 1] and len(set(run["train_data"])) == 4  # each lane's own data
    for s in (0, 1):
        assert os.path.getsize(tmp_path / f"seed_{s}" / "fig4.png") > 0
    report = open(tmp_path / "report.md").read()
    assert "All seeds (0, 1) as one program" in report and "seed_1/fig4.png" in report
    assert (
        "**Deviation from the paper** (an ablation): this run changes num_boot = 40 (size "
        "`smoke`: 50)" in report
    )
    assert json.load(open(tmp_path / "metrics.json"))["deviations"] == dev
    for kind in ("diagnostic", "lstm"):
        alone = np.load(os.path.join(d, "seed_0", "eval", f"{kind}.npz"))["total"]
        beside = np.load(tmp_path / "seed_0" / "eval" / f"{kind}.npz")["total"]
        np.testing.assert_allclose(beside, alone, rtol=1e-4, atol=1e-5)
        other = np.load(tmp_path / "seed_1" / "eval" / f"{kind}.npz")["total"]
        assert other.shape[1] == alone.shape[1] and not np.allclose(other.mean(), alone.mean())


def _diagnose_cli(*args):
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "experiments.diagnose", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_diagnose_is_the_pipeline_s_own_suite_on_any_dataset_and_preco(smoke_dir, tmp_path):
    """``experiments.diagnose`` on the smoke run's data and PreCo lanes trains the same probes
    as the pipeline's stages (same library, splits and seeds), so every window's numbers
    match the run's own; it writes the report and metrics, skips what it has done, and
    refuses another seed's lane in one line."""
    from preco_jax.diagnostics import diagnose

    d, _ = smoke_dir
    out = str(tmp_path / "diag")
    smoke = sizes.SIZES["smoke"]
    args = (
        os.path.join(d, "seed_0", "data.npz"),
        os.path.join(d, "preco"),
        out,
        smoke.probe_settings(),
    )
    kw = {"test_fraction": smoke.test_fraction, "label": "smoke", "log": lambda s: None}
    m = diagnose.run(*args, **kw)
    # The planner's loader rebuilds the diagnostic and its statistics: the run's test CE.
    loaded = diagnose.load_diagnostic(out)
    probe, probe_params = loaded.probe, loaded.probe_params
    assert loaded.identity["preco_model"] == "lane plain/0" and loaded.data_meta["seed"] == 0
    _, test_ds = data.split(data.load(args[0]), smoke.test_fraction, 0)
    ce = probes_lib.make_eval_fn(probe)(probe_params, test_ds)["ce"]
    saved = np.load(os.path.join(out, "eval", "diagnostic.npz"))["ce"]
    np.testing.assert_allclose(ce, saved, rtol=1e-5, atol=1e-6)
    with pytest.raises(diagnose.InputError, match="not an experiments.diagnose workdir"):
        diagnose.load_diagnostic(str(tmp_path))
    # plan refuses a diagnostic it cannot use, in one line each: targets it was trained
    # on, another PreCo, or per-window statistics (smoke's), which a plan's steps lack.
    from preco_jax.control import mpc_run

    def load(workdir, **kw):
        mpc_run._load(workdir, mpc_run.MpcRunConfig(diagnostic=out, **kw))

    with pytest.raises(ValueError, match="draws the targets of the episodes"):
        load(os.path.join(d, "preco"), seed=0)
    with pytest.raises(ValueError, match="reads the PreCo of"):
        load(str(tmp_path), seed=1)
    with pytest.raises(ValueError, match="reads lane plain/0, not model_seed 1"):
        load(os.path.join(d, "preco"), seed=1, model_seed=1)
    with pytest.raises(ValueError, match="standardises per window"):
        load(os.path.join(d, "preco"), seed=1)
    with open(os.path.join(d, "seed_0", "eval", "summary.json")) as f:
        own = json.load(f)["windows"]
    for w in ("release", "rest", "closed", "all"):
        assert set(diagnose.PROBES) <= set(m["windows"][w])
        for p in ("diagnostic", "mlp", "lstm", "randlstm"):
            got = m["windows"][w][p]["median_ce"]
            want = (own[w].get("median_ce") or {}).get(p, {}).get("median")
            assert got == want, (w, p, got, want)
    assert (
        m["windows"]["closed"]["linear"]["median_ce"] > 0
        and m["windows"]["rest"]["num_episodes"] == 0
    )
    assert m["sensitivity"]["release"]["mlp"]["strengths"][0] > 0  # measured where there are steps
    assert "skipped" in m["sensitivity"]["rest"]["diagnostic"]  # smoke episodes never rest
    with open(os.path.join(out, "metrics.json")) as f:
        assert json.load(f)["gate"] == m["gate"]
    report = open(os.path.join(out, "report.md")).read()
    assert "**Gate** (closed steps): " + m["gate"]["sentence"] in report
    assert os.path.getsize(os.path.join(out, "report.html")) > 0
    t0 = time.time()
    assert diagnose.run(*args, **kw)["windows"] == m["windows"]
    assert time.time() - t0 < 30  # every stage recorded: nothing retrains
    with pytest.raises(ValueError, match="no plain lane of seed 1"):
        diagnose.run(*args, seed=1, **kw)


def test_diagnose_refuses_unusable_inputs_in_one_line(smoke_dir, tmp_path):
    d, _ = smoke_dir
    ds = data.load(os.path.join(d, "seed_0", "data.npz"))
    import dataclasses

    four = ds.select(np.arange(4))
    unlabelled, narrow = str(tmp_path / "unlabelled.npz"), str(tmp_path / "narrow.npz")
    data.save(
        unlabelled,
        dataclasses.replace(four, labels={k: v for k, v in four.labels.items() if k != "phase"}),
    )
    data.save(
        narrow,
        dataclasses.replace(
            four, observations=four.observations[..., :-1], sensor_names=four.sensor_names[:-1]
        ),
    )
    preco = os.path.join(d, "preco")
    for path, why in ((unlabelled, "no 'phase' label"), (narrow, "reads 132 sensors")):
        r = _diagnose_cli(
            f"--data={path}", f"--preco={preco}", f"--workdir={tmp_path / 'w'}", "--config=smoke"
        )
        last = r.stderr.strip().splitlines()[-1]
        assert r.returncode == 1 and last.startswith("error: ") and why in last, r.stderr
        assert "Traceback" not in r.stderr
    r = _diagnose_cli(f"--data={narrow}", "--preco=/nonexistent", f"--workdir={tmp_path / 'w'}")
    assert r.returncode == 2 and "--preco=/nonexistent: no such directory" in r.stderr


def test_the_evaluation_set_is_new_episodes_of_the_same_seed_and_is_recollected_if_deleted(
    tmp_path,
):
    import dataclasses

    size = dataclasses.replace(sizes.SIZES["smoke"], eval_episodes=3)
    assert sizes.SIZES["paper"].eval_episodes == 5000 and sizes.SIZES["small"].eval_episodes == 0
    st = Stages(str(tmp_path), lambda s: None)
    test_split = data.Dataset(
        np.zeros((1, 2, 1), np.float32),
        np.zeros((1, 2, 1), np.float32),
        np.zeros((1, 2), bool),
        {},
        ("s",),
    )
    assert (
        stages.probe_test_set(
            sizes.SIZES["smoke"], 0, str(tmp_path), test_split, st, lambda s: None
        )
        is test_split
    )
    ev = stages.probe_test_set(size, 0, str(tmp_path), test_split, st, lambda s: None)
    idx = np.asarray(ev.labels["episode_index"])
    assert ev.num_episodes == 3 and idx.min() >= size.num_episodes  # none of the PreCo's episodes
    os.unlink(os.path.join(tmp_path, "eval_data.npz"))
    again = stages.probe_test_set(size, 0, str(tmp_path), test_split, st, lambda s: None)
    assert data.targets_fingerprint(again) == data.targets_fingerprint(ev)
