"""The binaries' bad-input contract, and clean machine output.

Every binary of ``experiments/``, given an invalid flag, and every one that reads an input
file or a workdir, given a missing one, a text file and a plain ``.npy`` where a dataset
(``.npz``) or a JSON file belongs, exits non-zero with exactly one line on stderr, starting
``error:``, and no traceback. Each case runs as ``python -m`` would, forked from one warm process
(``cli_runner.py``), so a module fixture runs them all at once, a few at a time, and the
parametrised tests read the results.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from envs.mpl_hand import sensor_names
from preco_jax import data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BINARIES = (
    "collect",
    "grasp_quality",
    "open_phase_leak",
    "train_preco",
    "plan",
    "passive",
    "compare_backends",
    "bench_env",
    "bench_train",
    "bench_planner",
    "bench_scaling",
    "collect_shadow",
    "import_logs",
    "shadow",
    "active",
    "bench_active",
    "compare_strategies",
    "diagnose",
)
BAD_FILES = ("missing", "text", "npy")
# The binaries that run an experiment, each configured by --config=NAME and
# --config.PATH=VALUE; with a field each case sets (nested where the config nests) and
# the value it had.
CONFIG_BINARIES = {
    "passive": ("smoke", "preco.num_overshoot_steps", "2", "3"),
    "active": ("smoke", "preco.preco_hidden_size", "8", "16"),
    "compare_strategies": ("smoke", "eval_planner.horizon", "2", "3"),
    "plan": ("short", "planner.horizon", "5", "20"),
    "shadow": ("smoke", "preco.num_overshoot_steps", "3", "2"),
    "train_preco": ("tiny", "num_overshoot_steps", "2", "4"),
    "diagnose": ("smoke", "probe_steps", "6", "4"),
    "collect_shadow": ("tiny", "num_train", "4", "6"),
    "collect": ("cornoise", "num_cycles", "2", "3"),
}
_TIMEOUT_S = 240


FILE_BINARIES = (
    "collect",
    "grasp_quality",
    "open_phase_leak",
    "train_preco",
    "plan",
    "passive",
    "active",
    "diagnose",
)
# What the error line must name: the bad file, or the workdir holding it.
_NAMED = {
    "collect": "merged.proc0of2.npz",
    "grasp_quality": "bad.npz",
    "open_phase_leak": "bad.npz",
    "train_preco": "bad.npz",
    "plan": "plan_workdir",
    "passive": "workdir",
    "active": "workdir",
    "diagnose": "bad.npz",
}


def _write_bad_files(tmp) -> None:
    """``tmp/<kind>/bad.npz`` (a dataset path) and ``bad.json`` (a JSON path) of each kind."""
    for kind in BAD_FILES:
        (tmp / kind).mkdir()
    (tmp / "text" / "bad.npz").write_text("not a dataset\n")
    (tmp / "text" / "bad.json").write_text("not JSON\n")
    with open(tmp / "npy" / "bad.npz", "wb") as f:  # np.save on a file object keeps the name
        np.save(f, np.zeros((2, 3), np.float32))
    (tmp / "npy" / "bad.json").write_bytes((tmp / "npy" / "bad.npz").read_bytes())


def _copy(src, dst) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if src.exists():
        dst.write_bytes(src.read_bytes())


def _bad_file_args(binary: str, kind: str, tmp) -> list[str]:
    """Flags that hand ``binary`` an input of ``kind``: missing, a text file, a plain .npy."""
    d = tmp / kind
    bad, bad_json = d / "bad.npz", d / "bad.json"
    if binary in ("grasp_quality", "open_phase_leak"):
        return [f"--data={bad}"]
    if binary == "diagnose":  # the dataset is read before the PreCo
        return [f"--data={bad}", f"--preco={d}", f"--workdir={d / 'diag'}"]
    if binary == "train_preco":
        return [f"--data={bad}", f"--workdir={d / 'train'}"]
    if binary == "collect":  # a merge's inputs are the process files
        for i in range(2):
            _copy(bad, d / f"merged.proc{i}of2.npz")
        return [f"--out={d / 'merged.npz'}", "--merge_processes=2"]
    if binary == "plan":  # a train_preco workdir: missing, or its run.json not JSON
        if kind != "missing":
            _copy(bad_json, d / "plan_workdir" / "run.json")
        return [f"--workdir={d / 'plan_workdir'}", f"--out_dir={d / 'plan_out'}"]
    if binary == "passive":  # its one input is its workdir, created if missing
        if kind == "missing":  # ... unless a regular file is in the way
            (d / "a_file").write_text("")
            return [f"--workdir={d / 'a_file' / 'workdir'}"]
        _copy(bad_json, d / "passive_workdir" / "experiment.json")
        return [f"--workdir={d / 'passive_workdir'}"]
    if binary == "active":  # a run's run.json, read before anything is collected
        if kind == "missing":
            (d / "b_file").write_text("")
            return [f"--workdir={d / 'b_file' / 'workdir'}", "--config=smoke"]
        _copy(bad_json, d / "active_workdir" / "indnoise" / "seed_0" / "run.json")
        return [f"--workdir={d / 'active_workdir'}", "--config=smoke"]
    raise KeyError(binary)


def _grasp_dataset(path) -> None:
    """A small valid grasp-format dataset (noise sensors, a phase label)."""
    rng = np.random.default_rng(0)
    n, t, names = 9, 30, sensor_names()
    phase = np.where(np.arange(t) % 10 < 5, 0, 2)[None].repeat(n, 0).astype(np.int32)
    obs = rng.normal(size=(n, t, len(names))).astype(np.float32)
    ds = data.Dataset(
        observations=obs,
        actions=np.zeros((n, t, 13), np.float32),
        contact=np.zeros((n, t), bool),
        labels={"shape_class": (np.arange(n) % 3).astype(np.int32), "phase": phase},
        sensor_names=names,
        meta={"format_version": 1},
    )
    data.save(path, ds)


def _cases(tmp) -> dict[str, list[str]]:
    _write_bad_files(tmp)
    cases = {f"{b}-bad_flag": [b, "--no_such_flag=1"] for b in BINARIES}
    for b in FILE_BINARIES:
        for kind in BAD_FILES:
            cases[f"{b}-{kind}"] = [b, *_bad_file_args(b, kind, tmp)]
    good = tmp / "good" / "grasp.npz"
    _grasp_dataset(good)
    cases["passive-help"] = ["passive", "--help"]
    for b, (name, path, value, _) in CONFIG_BINARIES.items():
        cases[f"{b}-config_help"] = [b, "--help"]
        cases[f"{b}-config"] = [b, f"--config={name}", f"--config.{path}={value}", "--print_config"]
    cases["passive-old_flag"] = ["passive", "--size=smoke", "--workdir=x"]
    cases["train_preco-config_no_value"] = ["train_preco", "--config.batch_size"]
    cases["train_preco-seeds"] = [
        "train_preco",
        f"--workdir={tmp / 'seeds'}",
        "--synthetic",
        "--seeds=1,1",
    ]
    cases["passive-seeds"] = ["passive", f"--workdir={tmp / 'pseeds'}", "--seeds=0,x"]
    cases["active-seeds"] = ["active", f"--workdir={tmp / 'aseeds'}", "--seeds=0,x"]
    cases["active-strategy"] = ["active", f"--workdir={tmp / 'astrat'}", "--strategy=axent,greedy"]
    cases["grasp_quality-json"] = ["grasp_quality", f"--data={good}"]
    cases["open_phase_leak-json"] = ["open_phase_leak", f"--data={good}", "--num_steps=20"]
    return cases


def _run_all(cases: dict[str, list[str]]) -> dict[str, subprocess.CompletedProcess]:
    """Every case as ``python -m experiments.<binary> ARGS``, forked from one warm process
    (``cli_runner.py``: the start-up of Python, JAX and absl is paid once)."""
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join(filter(None, (ROOT, os.environ.get("PYTHONPATH")))),
    }
    runner = os.path.join(ROOT, "tests", "cli_runner.py")
    request = json.dumps({"cases": cases, "timeout_s": _TIMEOUT_S})
    p = subprocess.run(
        [sys.executable, runner], input=request, cwd=ROOT, env=env, text=True, capture_output=True
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return {
        name: subprocess.CompletedProcess(
            [sys.executable, "-m", f"experiments.{cases[name][0]}", *cases[name][1:]], *r
        )
        for name, r in json.loads(p.stdout).items()
    }


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return _run_all(_cases(tmp_path_factory.mktemp("cli")))


BAD_INPUT_CASES = [f"{b}-bad_flag" for b in BINARIES] + [
    f"{b}-{kind}" for b in FILE_BINARIES for kind in BAD_FILES
]


@pytest.mark.parametrize("case", BAD_INPUT_CASES)
def test_bad_input_gives_one_error_line_and_a_failure_status(results, case):
    r = results[case]
    lines = r.stderr.strip().splitlines()
    assert r.returncode not in (0, None, -9), (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-2000:]
    binary, kind = case.rsplit("-", 1)
    if kind == "bad_flag":
        assert r.returncode == 2 and "no_such_flag" in lines[0], (r.returncode, lines)
    else:
        assert _NAMED[binary] in lines[0], lines[0]
        assert "allow_pickle" not in lines[0], lines[0]  # no advice to run untrusted code


@pytest.mark.parametrize("case", ["train_preco-seeds", "passive-seeds", "active-seeds"])
def test_a_bad_seed_list_is_a_usage_error(results, case):
    r = results[case]
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr[-2000:])
    assert lines[0].startswith("error: --seeds must be"), lines[0]


def test_an_unknown_strategy_is_a_usage_error(results):
    r = results["active-strategy"]
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr[-2000:])
    assert "greedy" in lines[0] and "axent" in lines[0], lines[0]


def test_grasp_quality_prints_clean_json_keyed_by_shape_name(results):
    r = results["grasp_quality-json"]
    assert r.returncode == 0, r.stderr[-2000:]
    q = json.loads(r.stdout)  # nothing but the JSON on stdout (no MJX notice)
    assert q["episodes"] == 9 and len(q["cycles"]) == 3
    assert set(q["cycles"][0]["by_shape"]) == {"box", "cylinder", "ellipsoid"}


def test_open_phase_leak_prints_clean_json(results):
    r = results["open_phase_leak-json"]
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["chance_ce"] == pytest.approx(np.log(3))
    assert out["groups"]["touch"]["dims"] == 19 and "test CE" in r.stderr  # the table


def test_help_exits_zero_and_lists_the_flags(results):
    r = results["passive-help"]
    assert r.returncode == 0, r.stderr
    assert "--config" in r.stdout and "--workdir" in r.stdout
    for shared in (
        "output directory (created; resumed if present)",
        "comma-separated seeds",
        "stop after the chunk that crosses",
    ):  # the flags cli.py defines for it
        assert shared in r.stdout, shared


@pytest.mark.parametrize("binary", list(CONFIG_BINARIES))
def test_every_experiment_binary_lists_the_one_config_flag(results, binary):
    r = results[f"{binary}-config_help"]
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "--config: <" in text and "change any field with --config.PATH=VALUE" in text
    assert "--[no]print_config: print every field of the resolved config" in text


@pytest.mark.parametrize("binary", list(CONFIG_BINARIES))
def test_a_config_field_is_set_through_the_flag(results, binary):
    name, path, value, was = CONFIG_BINARIES[binary]
    r = results[f"{binary}-config"]
    assert r.returncode == 0, r.stderr[-2000:]
    lines = dict(line.split(" = ", 1) for line in r.stdout.splitlines())
    assert lines[path] == f"{value}  # changed ({name}: {was})", r.stdout
    assert sum("# changed" in v for v in lines.values()) == 1  # nothing else moved


def test_an_old_flag_names_its_replacement(results):
    r = results["passive-old_flag"]
    assert (
        r.returncode == 2 and r.stderr.strip() == "error: --size is now --config=NAME (see --help)"
    )
    r = results["train_preco-config_no_value"]
    assert r.returncode == 2
    assert (
        r.stderr.strip() == "error: --config.batch_size: expected --config.PATH=VALUE (see --help)"
    )


def test_every_binary_is_covered():
    here = os.path.join(ROOT, "experiments")
    main = re.compile(r'^if __name__ == "__main__":', re.M)
    mains = {
        n[:-3]
        for n in os.listdir(here)
        if n.endswith(".py") and main.search(open(os.path.join(here, n)).read())
    }
    assert mains == set(BINARIES), (
        "list new binaries in BINARIES (FILE_BINARIES if they read files)"
    )


def test_seeds_flag_parsing():
    from experiments import cli

    assert cli.parse_seeds("0, 1,2") == [0, 1, 2]
    for bad in ("0,x", "", "1,1", "-1"):
        with pytest.raises(ValueError, match="--seeds must be"):
            cli.parse_seeds(bad)


def test_every_binary_gives_a_shared_flag_one_meaning():
    """``--workdir``, ``--seeds``, ``--time_budget_s`` come from ``cli``'s definitions, and
    the ambiguous names (``steps``, ``episodes``, ``output``) are defined nowhere: control
    steps per episode are ``--episode_length``, episodes ``--num_episodes``, optimisation
    steps ``--num_steps``, an output file ``--out``."""
    import ast

    shared, banned, found = (
        {"workdir", "seeds", "time_budget_s"},
        {"steps", "episodes", "output"},
        [],
    )
    folder = os.path.join(ROOT, "experiments")
    for f in sorted(os.listdir(folder)):
        if not f.endswith(".py") or f == "cli.py":
            continue
        for node in ast.walk(ast.parse(open(os.path.join(folder, f)).read())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr.startswith("DEFINE_")
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                found.append((f, node.args[0].value))
    assert len(found) > 100  # the walk sees the binaries' flags
    bad = [(f, n) for f, n in found if n in shared | banned]
    assert not bad, f"define these through experiments.cli or rename them: {bad}"
