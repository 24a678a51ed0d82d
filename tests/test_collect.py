"""Collection: deterministic per episode, chunk-size independent, resumable after a kill or
a budget stop, damaged chunks re-collected, one-line errors, and the binary.

All on the C MuJoCo backend with 4 episodes of 20 steps; chunks of 2 (and one of 4) keep
the compiled episode draws to two shapes."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest

import envs
from preco_jax import budget, data
from preco_jax.collection import collect

N, T, CHUNK, SEED = 4, 20, 2, 3
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def env():
    return envs.make("mpl_hand")


def _run(env, out, chunk=CHUNK, seed=SEED, log=None, **kw):
    return collect.collect(
        env,
        "grasp",
        N,
        T,
        "mujoco",
        seed,
        str(out),
        chunk_size=chunk,
        log=log or (lambda s: None),
        **kw,
    )


@pytest.fixture(scope="module")
def ref(env, tmp_path_factory):
    """(dataset, log lines, path) of a fresh run in one go."""
    lines = []
    out = tmp_path_factory.mktemp("ref") / "ref.npz"
    return _run(env, out, log=lines.append), lines, out


def _assert_same(a, b, meta=True):
    for k in ("observations", "actions", "contact"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.labels.keys() == b.labels.keys()
    for k in a.labels:
        np.testing.assert_array_equal(a.labels[k], b.labels[k])
    assert a.sensor_names == b.sensor_names
    if meta:  # a loaded dataset's meta also has the file's format_version

        def common(m):
            return {k: v for k, v in m.items() if k != "format_version"}

        assert common(a.meta) == common(b.meta)


def _stopped_after_first_chunk(env, out):
    """A run stopped by its budget after chunk 1 of 2: what a kill at that point leaves too."""
    with pytest.raises(budget.BudgetExceeded):
        _run(env, out, deadline=budget.Deadline(at=0.0))
    parts = str(out) + ".parts"
    assert sorted(os.listdir(parts)) == ["chunk_00000.npz", "spec.json"]
    assert not os.path.exists(out)
    return parts


def test_fresh_run_writes_the_dataset_and_logs_progress(env, ref):
    ds, lines, out = ref
    assert not os.path.exists(str(out) + ".parts")
    loaded = data.load(out)
    _assert_same(loaded, ds)
    assert loaded.meta["policy"] == "grasp" and loaded.meta["seed"] == SEED
    assert loaded.meta["backend"] == "mujoco" and loaded.meta["chunk_size"] == CHUNK
    assert loaded.observations.shape == (N, T, 132) and loaded.labels["phase"].shape == (N, T)
    assert loaded.labels["episode_index"].tolist() == list(range(N))
    assert loaded.sensor_names == env.sensor_names
    # Progress: chunk i/n, episodes done/total, a rate and an ETA; nothing about resuming.
    progress = [
        s for s in lines if re.search(r"chunk \d/2: \d/4 episodes, [\d.]+ episodes/s, ETA", s)
    ]
    assert [s.split(":")[0] for s in progress] == ["[collect] chunk 1/2", "[collect] chunk 2/2"]
    assert "2/4 episodes" in progress[0] and progress[1].endswith("ETA 0s")
    assert not [s for s in lines if re.search("resum|already|damaged", s)]


def test_chunking_does_not_change_data(env, ref, tmp_path):
    one_chunk = _run(env, tmp_path / "b.npz", chunk=4)
    _assert_same(one_chunk, ref[0], meta=False)


def test_chunks_of_other_sizes_retrace_cleanly(env):
    # The first draw of a (policy, length) traces make_policy, which caches its Policy: a
    # second size must retrace without the first trace's constants (a leaked tracer).
    t = 17  # a length no other test draws, so the first draw below is the first trace
    head, tail = (
        collect.collect_chunk(env, "grasp", "mujoco", SEED, s, n, t) for s, n in ((0, 2), (2, 1))
    )
    whole = collect.collect_chunk(env, "grasp", "mujoco", SEED, 0, 3, t)
    _assert_same(data.concatenate([head, tail]), whole)


def test_grasp_cycles_set_how_many_grasps_an_episode_holds(env, ref, tmp_path):
    def closed_runs(ds):  # grasps per episode: runs of the commanded 'closed' phase
        closed = np.asarray(ds.labels["phase"]) == 2
        return (np.diff(closed.astype(int), axis=1) == 1).sum(1) + closed[:, 0]

    t = 90
    for cycles in (2, 3, 4):
        ds = collect.collect(
            env,
            "grasp",
            2,
            t,
            "mujoco",
            SEED,
            str(tmp_path / f"c{cycles}.npz"),
            chunk_size=2,
            log=lambda s: None,
            num_cycles=cycles,
        )
        assert closed_runs(ds).tolist() == [cycles, cycles]
        assert data.load(tmp_path / f"c{cycles}.npz").meta.get("grasp_cycles", 3) == cycles
    assert "grasp_cycles" not in data.load(ref[2]).meta  # the default leaves older meta as it was
    with pytest.raises(ValueError, match="num_cycles must be >= 1"):
        collect.collect(env, "grasp", 2, t, "mujoco", SEED, str(tmp_path / "c0.npz"), num_cycles=0)


def test_budget_stop_then_rerun_gives_the_same_dataset(env, ref, tmp_path):
    out = tmp_path / "run.npz"
    parts = _stopped_after_first_chunk(env, out)
    # A kill during a chunk's write leaves its temporary file: never taken for a chunk.
    with open(os.path.join(parts, ".tmp-abc.npz"), "wb") as f:
        f.write(b"PK\x03\x04 half written")
    lines = []
    again = _run(env, out, log=lines.append)
    assert any("resuming: 1/2 chunks (2/4 episodes)" in s for s in lines), lines
    assert [s.split(":")[0] for s in lines if "episodes/s" in s] == ["[collect] chunk 2/2"]
    assert not [s for s in lines if "damaged" in s]
    _assert_same(again, ref[0])
    _assert_same(data.load(out), ref[0])
    assert not os.path.exists(parts)


def _other_episodes(env, raw):
    """A well-formed chunk of the wrong episodes (2..3 where 0..1 belong)."""
    return collect.collect_chunk(env, "grasp", "mujoco", SEED, 2, 2, T)


DAMAGE = {
    "truncated": lambda env, raw: raw[: len(raw) // 2],
    "not a zip": lambda env, raw: b"\0" * 64,
    "zip header only": lambda env, raw: b"PK\x03\x04 truncated",
    "other episodes": _other_episodes,
}


@pytest.mark.parametrize("damage", DAMAGE, ids=list(DAMAGE))
def test_damaged_chunk_is_moved_aside_and_collected_again(env, ref, tmp_path, damage):
    out = tmp_path / "y.npz"
    parts = _stopped_after_first_chunk(env, out)
    chunk = os.path.join(parts, "chunk_00000.npz")
    bad = DAMAGE[damage](env, open(chunk, "rb").read())
    if isinstance(bad, data.Dataset):
        data.save(chunk, bad)
    else:
        with open(chunk, "wb") as f:
            f.write(bad)
    damaged_bytes = open(chunk, "rb").read()
    lines = []
    again = _run(env, out, log=lines.append)
    reports = [s for s in lines if "damaged" in s and "chunk 1/2" in s]
    assert len(reports) == 1 and "chunk_00000.npz.damaged" in reports[0], lines
    assert not [s for s in lines if "resuming" in s]
    _assert_same(again, ref[0])
    # The damaged file is kept aside, not deleted; the rest of the folder is cleaned up.
    assert os.listdir(parts) == ["chunk_00000.npz.damaged"]
    assert open(os.path.join(parts, "chunk_00000.npz.damaged"), "rb").read() == damaged_bytes


def test_chunks_of_another_collection_are_refused(env, tmp_path):
    out = tmp_path / "x.npz"
    parts = _stopped_after_first_chunk(env, out)
    before = open(os.path.join(parts, "chunk_00000.npz"), "rb").read()
    with pytest.raises(ValueError, match="chunks of another collection .*differs in seed") as e:
        _run(env, out, seed=SEED + 1)
    assert "\n" not in str(e.value) and str(out) in str(e.value)
    with pytest.raises(ValueError, match="chunks of another collection .*grasp_cycles"):
        _run(env, out, num_cycles=2)
    assert open(os.path.join(parts, "chunk_00000.npz"), "rb").read() == before


def test_unwritable_out_is_one_line(env, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(OSError, match=r"collect: cannot create or write .*a_file/x.npz.parts") as e:
        _run(env, blocker / "x.npz")
    assert "\n" not in str(e.value)
    with pytest.raises(OSError, match="is a folder"):
        _run(env, tmp_path)


def _binary(*args):
    return subprocess.run(
        [sys.executable, "-m", "experiments.collect", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--config=dance", "--out=z.npz"], "config"),
        (["--config.policy=dance", "--out=z.npz"], "policy must be one of"),
        (["--config.episode_length=1", "--out=z.npz"], "episode_length must be >= 2"),
        (["--policy=grasp", "--out=z.npz"], "--policy is now --config=NAME"),
        ([], "--out"),
        (["--out=z.npz", "--time_budget_s=-1"], "time_budget_s"),
    ],
)
def test_collect_binary_rejects_bad_flags_in_one_line(args, message):
    r = _binary(*args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr


def test_collect_binary_exits_75_at_its_budget(tmp_path):
    out = tmp_path / "z.npz"
    r = _binary(
        f"--out={out}",
        "--config.num_episodes=2",
        "--config.episode_length=5",
        "--config.chunk_size=1",
        "--time_budget_s=1e-6",
    )
    assert r.returncode == 75, r.stderr
    assert "rerun" in r.stdout and "chunk 1/2" in r.stdout
    assert sorted(os.listdir(str(out) + ".parts")) == ["chunk_00000.npz", "spec.json"]
