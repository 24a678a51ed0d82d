"""``experiments/bench_train.py`` end to end on CPU: one row per variant and seed count."""

import json
import math
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args: str) -> subprocess.CompletedProcess:
    # conftest.py's XLA_FLAGS (backend optimisation level 0) are inherited.
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join(filter(None, (ROOT, os.environ.get("PYTHONPATH")))),
    }
    return subprocess.run(
        [sys.executable, "-m", "experiments.bench_train", *args],
        cwd=ROOT,
        env=env,
        text=True,
        capture_output=True,
        timeout=300,
    )


def test_rows_for_every_variant_and_seed_count():
    # The subprocess inherits conftest's 4 CPU devices; B=4 runs on the benchmark's one.
    p = _run(
        "--preset=tiny",
        "--T=12",
        "--batches=4",
        "--num_seeds=1,2",
        "--variants=vectorised,chunked",
        "--timed_steps=2",
        "--steps_per_call=3",
        "--repeats=1",
        "--warmup=0",
        "--check=false",
        "--num_episodes=8",
    )
    assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads(p.stdout)
    rows = {(r["variant"], r["seeds"]): r for r in result["rows"]}
    assert sorted(rows) == [("chunked", 1), ("chunked", 2), ("vectorised", 1)]
    for r in rows.values():
        assert r["batch"] == 4 and r["T"] == 12 and r["scan_unroll"] == 1
        assert math.isfinite(r["steps_per_s"]) and r["steps_per_s"] > 0
        assert math.isclose(r["seed_steps_per_s"], r["seeds"] * r["steps_per_s"])
        assert math.isclose(r["ms_per_step"], 1e3 / r["steps_per_s"])
        assert math.isfinite(r["final_loss"]) and r["compile_s"] > 0
        assert r["peak_mib"] is None  # CPU keeps no memory statistics
    assert rows[("chunked", 2)]["steps_per_call"] == 3
    assert {(s["variant"], s["seeds"]) for s in result["seed_ratios"]} == {
        ("chunked", 1),
        ("chunked", 2),
    }
    assert "| chunked | 12 | 4 | 2 | 1 |" in p.stderr  # the table's row


def test_too_few_episodes_for_a_batch_is_a_usage_error():
    # ``--batch`` is an alias of ``--batches`` (older commands keep working).
    p = _run("--preset=tiny", "--batch=16", "--num_episodes=8", "--variants=chunked")
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith("error: --num_episodes=8")
