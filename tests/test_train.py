"""Training: learning, seeds as one program, calls of several steps, bitwise resume,
budgets, NaN stop, corrupt checkpoints, bad input, evaluation, loading a trained workdir."""

import dataclasses
import glob
import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax import budget, data, synthetic
from preco_jax.config import get_preset
from preco_jax.model.preco import make_preco
from preco_jax.training import model_eval, program
from preco_jax.training import report as training_report
from preco_jax.training import train as train_lib
from preco_jax.training.checkpoint import CheckpointError
from preco_jax.training.train import NonFiniteError, TrainingError, next_batch, train

CFG = get_preset("tiny")
PRECO = make_preco(CFG)  # one model for every run here: the train step compiles once


@pytest.fixture(scope="module")
def splits():
    ds = synthetic.generate(synthetic.SyntheticConfig(num_episodes=40, episode_length=20), seed=3)
    return data.split(ds, 0.1, seed=0)


def _run(splits, workdir, num_steps, preco=PRECO, **kw):
    train_ds, test_ds = splits
    kw = {"checkpoint_every": 2, "eval_every": 4, "log_every": 2, "log": lambda s: None, **kw}
    kw.setdefault("seeds", [5])
    return train(preco, train_ds, test_ds, str(workdir), num_steps=num_steps, **kw)


def _metrics(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _assert_same_params(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


class _Crash(Exception):
    pass


def _crash_after(step: int):
    """A ``log`` that kills the run when it reports step ``step`` (after the checkpoint of
    the step before, before its own)."""

    def log(line):
        if line.startswith(f"step {step}/"):
            raise _Crash(f"simulated crash at step {step}")

    return log


@pytest.fixture(scope="module")
def uninterrupted(splits, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("uninterrupted")
    logs = []
    result = _run(splits, workdir, 8, log=logs.append)
    return workdir, result, logs


def test_progress_lines_of_a_fresh_run(uninterrupted):
    _, _, logs = uninterrupted
    assert logs[0].startswith("new run in ") and not any("resuming" in s for s in logs)
    assert "training 1 seed (5) on 4 devices (cpu), 2 steps per call" in logs
    compile_at = next(i for i, s in enumerate(logs) if s.startswith("compiling the train program"))
    first_step = next(i for i, s in enumerate(logs) if s.startswith("step "))
    assert compile_at < first_step
    assert logs[first_step].startswith("step 2/8 | train nll ")
    last = [s for s in logs if s.startswith("step 8/8 | train")][0]
    assert "steps/s" in last and "| ETA 0s" in last


def test_training_loss_falls_and_beats_the_marginal_baseline(splits, tmp_path):
    train_ds, test_ds = splits
    result = _run(splits, tmp_path, 60, log_every=10, eval_every=60, checkpoint_every=60)
    records = _metrics(tmp_path)
    losses = [r["loss"] for r in records if r["split"] == "train"]
    assert len(losses) == 6
    assert losses[-1] < losses[0] - 0.3, losses
    test = [r for r in records if r["split"] == "test"][-1]
    base = model_eval.baseline_nll(model_eval.fit_baselines(train_ds, 4, CFG.min_stddev), test_ds)
    assert test["nll_per_horizon"][0] < base["marginal"][0] - 0.2
    # The report writes the figure and its numbers next to each other.
    out = tmp_path / "eval"
    r = model_eval.report(PRECO, result.seed_params(0), train_ds, test_ds, str(out))
    assert os.path.getsize(out / "eval.png") > 1000
    with open(out / "eval.json") as f:
        saved = json.load(f)
    assert saved == json.loads(json.dumps(r))
    np.testing.assert_allclose(saved["model_nll_per_horizon"], test["nll_per_horizon"], rtol=1e-5)
    # Filtered one-step scores are the overshoot's horizon-1 pairs, split by sensor kind.
    groups = saved["one_step_by_group"]
    np.testing.assert_allclose(groups["all"]["model"], test["nll_per_horizon"][0], rtol=1e-4)
    np.testing.assert_allclose(groups["all"]["persistence"], base["persistence"][0], rtol=1e-6)
    parts = [v for k, v in groups.items() if k != "all"]
    assert sum(v["dims"] for v in parts) == train_ds.observations.shape[-1]
    weighted = sum(v["dims"] * v["model"] for v in parts) / groups["all"]["dims"]
    np.testing.assert_allclose(weighted, groups["all"]["model"], rtol=1e-6)
    assert len(saved["persistence_nll_per_horizon"]) == CFG.num_overshoot_steps
    # train_preco's report.md / report.html: the horizon table and the figure inline.
    md, html = training_report.write(str(tmp_path), CFG, {5: r}, {5: str(out)})
    text = open(md).read()
    assert f"| 5 | 1 | {r['model_nll_per_horizon'][0]:.3f} |" in text and "](eval/eval.png)" in text
    assert "data:image/png;base64," in open(html).read()
    with pytest.raises(ValueError, match="no seed's evaluation"):
        training_report.write(str(tmp_path), CFG, {}, {})


def test_resume_reproduces_uninterrupted_params_bitwise(splits, uninterrupted, tmp_path):
    ref_dir, ref, _ = uninterrupted
    with pytest.raises(_Crash):
        _run(splits, tmp_path, 8, log=_crash_after(6))  # dies after checkpoint 4
    ckpts = tmp_path / "checkpoints"
    assert sorted(int(p) for p in os.listdir(ckpts)) == [2, 4]
    resumed = _run(splits, tmp_path, 8)  # the same command again
    assert resumed.step == 8
    _assert_same_params(resumed.params, ref.params)
    # The metrics file describes one run: same steps, same losses, no duplicates.
    strip = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(tmp_path)]
    want = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(ref_dir)]
    assert strip == want
    # Only the newest 3 checkpoints are kept.
    assert sorted(int(p) for p in os.listdir(ckpts)) == [4, 6, 8]


def test_a_run_killed_while_it_evaluates_keeps_its_checkpoint_and_evaluates_on_resume(
    splits, uninterrupted, tmp_path
):
    ref_dir, ref, _ = uninterrupted

    def die_evaluating(line):
        if line.startswith("evaluating on"):
            raise _Crash("killed during the evaluation of step 4")

    with pytest.raises(_Crash):
        _run(splits, tmp_path, 8, log=die_evaluating)
    assert sorted(int(p) for p in os.listdir(tmp_path / "checkpoints")) == [2, 4]
    logs = []
    resumed = _run(splits, tmp_path, 8, log=logs.append)
    assert any(s.endswith("(step 4/8)") for s in logs if s.startswith("resuming from"))
    assert [s for s in logs if s.startswith("step 4/8 | test")], logs
    _assert_same_params(resumed.params, ref.params)
    strip = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(tmp_path)]
    want = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(ref_dir)]
    assert strip == want


def test_resume_under_another_scan_unroll_is_the_same_run(splits, uninterrupted, tmp_path):
    """scan_unroll is speed only: a run resumes under another value, and a model field
    changed the same way is still refused."""
    _, ref, _ = uninterrupted
    _run(splits, tmp_path, 4)
    unrolled = make_preco(dataclasses.replace(CFG, scan_unroll=4))
    resumed = _run(splits, tmp_path, 8, preco=unrolled)
    assert resumed.step == 8
    for x, y in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(ref.params), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    wider = make_preco(dataclasses.replace(CFG, preco_hidden_size=CFG.preco_hidden_size + 1))
    with pytest.raises(TrainingError, match="preco_hidden_size"):
        _run(splits, tmp_path, 10, preco=wider)


def test_deadline_stops_after_a_checkpoint_and_a_rerun_resumes_bitwise(
    splits, uninterrupted, tmp_path
):
    _, ref, _ = uninterrupted
    logs = []
    with pytest.raises(budget.BudgetExceeded):
        _run(splits, tmp_path, 8, deadline=budget.Deadline(at=0.0), log=logs.append)
    assert sorted(int(p) for p in os.listdir(tmp_path / "checkpoints")) == [2]
    assert logs[-1].startswith("time budget reached at step 2/8")
    # An expired deadline does not stop a run that has just finished its last step.
    logs = []
    resumed = _run(splits, tmp_path, 8, log=logs.append)
    assert any(s.startswith("resuming from") and s.endswith("(step 2/8)") for s in logs)
    _assert_same_params(resumed.params, ref.params)
    again = _run(splits, tmp_path, 8, deadline=budget.Deadline(at=0.0))
    assert again.step == 8 and again.test_metrics[0]["step"] == 8
    _assert_same_params(again.params, ref.params)


def test_data_order_is_a_seeded_permutation_per_epoch():
    rng = jax.random.PRNGKey(0)
    seen, epoch, pos = [], 0, 0
    for _ in range(6):
        idx, epoch, pos = next_batch(rng, epoch, pos, 10, 10, batch_size=3)
        seen.append((int(epoch), tuple(np.asarray(idx).tolist())))
        # Padding the episode axis (a seed beside longer datasets) changes nothing.
        padded = next_batch(rng, seen[-1][0], int(pos) - 3, 10, 17, batch_size=3)[0]
        assert tuple(np.asarray(padded).tolist()) == seen[-1][1]
    # 3 batches per epoch (one episode dropped), disjoint within an epoch, reshuffled after.
    assert [e for e, _ in seen] == [0, 0, 0, 1, 1, 1]
    first = [i for e, b in seen if e == 0 for i in b]
    assert len(set(first)) == 9
    assert [b for e, b in seen if e == 1] != [b for e, b in seen if e == 0]
    again = next_batch(rng, 1, 3, 10, 10, batch_size=3)[0]
    assert tuple(np.asarray(again).tolist()) == seen[4][1]


def test_nan_stops_at_once_and_keeps_the_last_good_checkpoint(splits, tmp_path):
    def poison(step, xs, us):  # traced: the NaN enters inside a call of 2 steps
        return jnp.where(step == 5, jnp.nan, xs), us

    with pytest.raises(NonFiniteError) as err:
        _run(splits, tmp_path, 8, batch_transform=poison)
    msg = str(err.value)
    assert "\n" not in msg and "at step 6 (seed 5)" in msg
    assert str(tmp_path / "checkpoints" / "4") in msg
    assert msg.startswith("non-finite loss nan")
    assert sorted(int(p) for p in os.listdir(tmp_path / "checkpoints")) == [2, 4]
    # The kept checkpoint is intact: rerunning resumes from it and finishes.
    logs = []
    result = _run(splits, tmp_path, 6, log=logs.append)
    assert any("resuming from" in s and s.endswith("(step 4/6)") for s in logs)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(result.params))


def test_non_finite_gradient_is_named_as_such(splits, tmp_path, monkeypatch):
    """A finite loss with a non-finite gradient norm says "gradient", not "loss"."""
    real = program.step_fn

    def with_inf_gradient(preco):
        step = real(preco)

        def patched(state, xs, us):
            state, out = step(state, xs, us)
            return state, {**out, "grad_norm": jnp.float32(jnp.inf)}

        return patched

    monkeypatch.setattr(program, "step_fn", with_inf_gradient)
    program.make_chunk.cache_clear()  # build the chunk around the patched step
    try:
        with pytest.raises(
            NonFiniteError,
            match=r"^non-finite gradient \(norm inf; the loss .* is finite\) at step 1 \(seed 5\)",
        ):
            _run(splits, tmp_path, 2)
    finally:
        program.make_chunk.cache_clear()


def test_non_finite_test_evaluation_is_an_error(splits, tmp_path):
    """Test values that overflow float32 once normalised make every test NLL inf/NaN: the
    run stops naming the step instead of logging n/a and finishing."""
    train_ds, test_ds = splits
    huge = dataclasses.replace(test_ds, observations=test_ds.observations * np.float32(3e37))
    assert np.all(np.isfinite(huge.observations))

    def run():
        train(
            PRECO,
            train_ds,
            huge,
            str(tmp_path),
            num_steps=4,
            seeds=[5],
            checkpoint_every=2,
            eval_every=2,
            log_every=2,
            log=lambda s: None,
        )

    with pytest.raises(
        NonFiniteError, match=r"non-finite test NLL .* at step 2 \(seed 5\): the test data"
    ):
        run()
    # Step 2's params are finite and saved; a rerun evaluates them again and stops again.
    with pytest.raises(NonFiniteError, match=r"at step 2 .*Last good checkpoint: .*checkpoints/2"):
        run()


def _same_bits(a, b) -> bool:
    return all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_seeds_trained_as_one_program_are_independent_runs(splits, uninterrupted, tmp_path):
    """Seed 5 alone, and beside seeds 4 and 6 that have data of other lengths, is the same
    run: bitwise with seeds mapped one after another, and with vmapped seeds bitwise beside
    any others (alone XLA compiles the unbatched program: last-bit rounding only)."""
    _, alone, _ = uninterrupted  # vmap, seeds=[5]
    train_ds, test_ds = splits
    others = [
        dataclasses.replace(
            train_ds,
            **{k: getattr(train_ds, k)[:n] for k in ("observations", "actions", "contact")},
            labels={k: v[:n] for k, v in train_ds.labels.items()},
        )
        for n in (9, 20)
    ]
    trains, tests = [others[0], train_ds, others[1]], [test_ds] * 3
    kw = {"num_steps": 8, "log_every": 4}
    alone_mapped = _run(splits, tmp_path / "map1", seeds=[5], seed_batching="map", **kw)
    beside = train(
        PRECO,
        trains,
        tests,
        str(tmp_path / "map3"),
        seeds=[4, 5, 6],
        seed_batching="map",
        checkpoint_every=2,
        eval_every=4,
        log=lambda s: None,
        **kw,
    )
    assert beside.seeds == (4, 5, 6) and [r["seed"] for r in beside.test_metrics] == [4, 5, 6]
    assert _same_bits(beside.seed_params(1), alone_mapped.seed_params(0))
    assert not _same_bits(beside.seed_params(0), beside.seed_params(1))
    vm3 = train(
        PRECO,
        trains,
        tests,
        str(tmp_path / "vm3"),
        seeds=[4, 5, 6],
        checkpoint_every=2,
        eval_every=4,
        log=lambda s: None,
        **kw,
    )
    vm2 = train(
        PRECO,
        trains[1:],
        tests[1:],
        str(tmp_path / "vm2"),
        seeds=[5, 6],
        checkpoint_every=2,
        eval_every=4,
        log=lambda s: None,
        **kw,
    )
    assert _same_bits(vm3.seed_params(1), vm2.seed_params(0))
    assert _same_bits(vm3.seed_params(2), vm2.seed_params(1))
    for x, y in zip(
        jax.tree.leaves(vm3.seed_params(1)), jax.tree.leaves(alone.seed_params(0)), strict=True
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # The workdir names each seed's data; another seed list is another run.
    with pytest.raises(TrainingError, match="holds a different run .*seeds"):
        train(PRECO, trains[1:], tests[1:], str(tmp_path / "vm3"), seeds=[5, 6], num_steps=8)
    params, step = train_lib.load_params(PRECO, str(tmp_path / "vm3"), seed=6)
    assert step == 8 and _same_bits(params, vm3.seed_params(2))
    with pytest.raises(TrainingError, match=r"trains seeds \[4, 5, 6\]; name one"):
        train_lib.load_params(PRECO, str(tmp_path / "vm3"))


def test_one_step_per_call_equals_several(splits, uninterrupted, tmp_path):
    """The steps of one call are the steps of one call each: same params, same metrics."""
    ref_dir, ref, _ = uninterrupted
    stepwise = _run(splits, tmp_path, 8, steps_per_call=1)
    assert _same_bits(stepwise.params, ref.params)
    strip = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(tmp_path)]
    want = [{k: v for k, v in r.items() if k != "steps_per_sec"} for r in _metrics(ref_dir)]
    assert strip == want
    with pytest.raises(TrainingError, match="steps_per_call=3 must divide"):
        _run(splits, tmp_path / "bad", 8, steps_per_call=3)


def test_trained_workdir_loads_its_config_and_newest_params(uninterrupted, tmp_path):
    ref_dir, ref, _ = uninterrupted
    assert train_lib.read_run_config(str(ref_dir)) == CFG
    params, step = train_lib.load_params(PRECO, str(ref_dir))
    assert step == 8
    _assert_same_params(params, ref.seed_params(0))
    with pytest.raises(FileNotFoundError, match="run.json"):
        train_lib.read_run_config(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="checkpoints"):
        train_lib.load_params(PRECO, str(tmp_path))


def test_a_finished_run_loads_its_params_from_final_alone(splits, uninterrupted, tmp_path):
    ref_dir, ref, _ = uninterrupted
    work = tmp_path / "run"
    shutil.copytree(ref_dir, work)
    shutil.rmtree(work / "checkpoints")  # as a finished run's workdir carried without them
    params, step = train_lib.load_params(PRECO, str(work))
    assert step == 8
    _assert_same_params(params, ref.seed_params(0))
    metrics = open(work / "metrics.jsonl").read()
    with pytest.raises(TrainingError, match="final/ params but no checkpoints/"):
        _run(splits, work, 8)  # must not start again from step 0 over its metrics
    assert open(work / "metrics.jsonl").read() == metrics
    # An export older than the newest checkpoint (a run trained on after it) is passed over.
    older = tmp_path / "older"
    shutil.copytree(ref_dir, older)
    shutil.rmtree(older / "final")
    shutil.move(older / "checkpoints" / "8", tmp_path / "8")
    train_lib.export_final(PRECO, str(older))
    assert train_lib.load_params(PRECO, str(older))[1] == 6
    shutil.move(tmp_path / "8", older / "checkpoints" / "8")
    params, step = train_lib.load_params(PRECO, str(older))
    assert step == 8
    _assert_same_params(params, ref.seed_params(0))
    # An unreadable final/ falls back to the checkpoints, and is an error without them.
    both = tmp_path / "both"
    shutil.copytree(ref_dir, both)
    _corrupt(both / "final" / "8")
    params, step = train_lib.load_params(PRECO, str(both))
    assert step == 8 and os.path.isdir(both / "final_corrupt" / "8")
    _assert_same_params(params, ref.seed_params(0))
    train_lib.export_final(PRECO, str(both))  # written again from the checkpoints
    shutil.rmtree(both / "checkpoints")
    _assert_same_params(train_lib.load_params(PRECO, str(both))[0], ref.seed_params(0))
    _corrupt(work / "final" / "8")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        train_lib.load_params(PRECO, str(work))


def _corrupt(step_dir):
    files = [
        f
        for f in glob.glob(os.path.join(step_dir, "state", "**", "*"), recursive=True)
        if os.path.isfile(f)
    ]
    assert files
    for f in files:
        with open(f, "r+b") as fh:
            fh.truncate(max(0, os.path.getsize(f) // 2))


def test_corrupt_checkpoint_falls_back_with_a_message(splits, uninterrupted, tmp_path, capsys):
    import shutil

    ref_dir, ref, _ = uninterrupted
    work = tmp_path / "run"
    shutil.copytree(ref_dir, work)
    _corrupt(work / "checkpoints" / "8")
    logs = []
    result = _run(splits, work, 8, log=logs.append)
    err = capsys.readouterr().err
    assert "checkpoints/8 is corrupt" in err and "falling back to" in err
    assert any(s.endswith("(step 6/8)") for s in logs)
    assert os.path.isdir(str(work / "checkpoints") + "_corrupt/8")
    _assert_same_params(result.params, ref.params)  # recomputed steps 7-8 identically
    # With every checkpoint corrupt, a clear error names them.
    for step in os.listdir(work / "checkpoints"):
        _corrupt(work / "checkpoints" / step)
    with pytest.raises(CheckpointError, match="no readable checkpoint") as e:
        _run(splits, work, 10)
    assert str(work / "checkpoints" / "8") in str(e.value)


def test_bad_inputs_give_clear_errors(splits, tmp_path):
    train_ds, test_ds = splits
    wide = make_preco(get_preset("tiny", observation_size=7))
    with pytest.raises(TrainingError, match="5 sensor values per step.*observation_size=7"):
        train(wide, train_ds, test_ds, str(tmp_path / "a"), num_steps=1)
    big_batch = make_preco(get_preset("tiny", batch_size=100))
    with pytest.raises(TrainingError, match="fewer than batch_size"):
        train(big_batch, train_ds, test_ds, str(tmp_path / "b"), 1)
    _run(splits, tmp_path / "c", 2)
    other_lr = make_preco(get_preset("tiny", adam_learning_rate=0.1))
    with pytest.raises(TrainingError, match="holds a different run"):
        train(other_lr, train_ds, test_ds, str(tmp_path / "c"), 2)


@pytest.mark.parametrize(
    "args, status, message",
    [
        (["--data=/nonexistent/x.npz"], 2, "--data=/nonexistent/x.npz: no such file"),
        (["--synthetic", "--config.hidden=3"], 2, "PreCoConfig has no field 'hidden'"),
        (["--synthetic", "--config=passive"], 1, "observation_size=132"),
        (["--synthetic", "--preset=passive"], 2, "--preset is now --config=NAME"),
    ],
)
def test_binary_reports_bad_input_in_one_line(tmp_path, args, status, message):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.train_preco", f"--workdir={tmp_path}/w", *args],
        cwd=root,
        capture_output=True,
        text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        timeout=120,
    )
    assert proc.returncode == status, proc.stderr
    lines = [s for s in proc.stderr.splitlines() if s.strip()]
    assert lines[-1].startswith("error: ") and message in lines[-1], proc.stderr


def test_persistence_baseline_on_a_random_walk():
    rng = np.random.default_rng(0)
    obs = np.cumsum(rng.normal(0, 0.5, (200, 30, 2)), axis=1).astype(np.float32)
    ds = data.Dataset(
        observations=obs,
        actions=np.zeros((200, 30, 1), np.float32),
        contact=np.zeros((200, 30), bool),
        labels={"shape_class": np.zeros(200, np.int32)},
        sensor_names=("a", "b"),
    )
    b = model_eval.fit_baselines(ds, 4, 1e-3)
    np.testing.assert_allclose(b.persistence_std[:, 0], 0.5 * np.sqrt([1, 2, 3, 4]), rtol=0.03)
    nll = model_eval.baseline_nll(b, ds)
    want = 0.5 * np.log(2 * np.pi * np.e * 0.25 * np.arange(1, 5))  # Gaussian entropy
    np.testing.assert_allclose(nll["persistence"], want, atol=0.02)
    assert np.all(nll["marginal"] > nll["persistence"])
