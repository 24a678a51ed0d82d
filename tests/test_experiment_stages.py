"""The stage runner every experiment shares: records, resumed wall time, a heartbeat."""

import json
import os
import subprocess
import sys
import time

import pytest

from preco_jax.experiment.stages import Stages

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_SLOW_STAGE = """
import sys, time
from preco_jax.experiment.stages import Stages
Stages(sys.argv[1], print, clock_every_s=0.1).run("slow", lambda: time.sleep(60))
"""


def test_a_stage_killed_mid_chunk_counts_its_time_when_resumed(tmp_path):
    # SIGKILL runs no handler: only the running clock's file can carry the killed call's time.
    env = {**os.environ, "PYTHONPATH": ROOT, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        [sys.executable, "-c", _SLOW_STAGE, str(tmp_path)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    partial = tmp_path / "stages" / "slow.partial.json"
    try:
        t0 = time.time()
        while not (partial.exists() and json.load(open(partial))["wall_s"] >= 1.0):
            assert time.time() - t0 < 60 and p.poll() is None
            time.sleep(0.05)
    finally:
        p.kill()
        out = p.communicate()[0]
    assert "[slow] running, " in out  # the stage says it is alive while it runs
    killed_s = json.load(open(partial))["wall_s"]
    rec = Stages(str(tmp_path), lambda s: None).run("slow", lambda: {"x": 1})
    assert rec["resumed"] and rec["x"] == 1
    assert killed_s >= 1.0 and rec["wall_s"] >= killed_s
    assert not partial.exists()


def test_a_failing_stage_keeps_its_time_for_the_rerun(tmp_path):
    st = Stages(str(tmp_path), lambda s: None)

    def fail():
        time.sleep(0.2)
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        st.run("s", fail)
    assert json.load(open(tmp_path / "stages" / "s.partial.json"))["wall_s"] >= 0.2
    rec = st.run("s", dict)
    assert rec["resumed"] and rec["wall_s"] >= 0.2


def test_a_deadline_stops_after_a_stage_that_ran_never_after_a_skipped_one(tmp_path):
    from preco_jax import budget

    stages = Stages(str(tmp_path), lambda m: None, deadline=budget.Deadline(0.0))
    with pytest.raises(budget.BudgetExceeded):
        stages.run("a", lambda: {"x": 1})
    assert stages.done("a") and stages.record("a")["x"] == 1  # recorded before stopping
    assert stages.run("a", lambda: {"x": 2})["x"] == 1  # skipped: no stop
