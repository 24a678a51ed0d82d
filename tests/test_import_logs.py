"""Robot logs -> datasets (preco_jax/collection/logs.py, experiments/import_logs.py): the
rig's own episodes survive CSV and NPZ in the log schema, and every broken log gets a
one-line error naming its problem. C MuJoCo only; one subprocess."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest

import envs
from envs import shadow_turntable as st
from preco_jax import data as data_lib
from preco_jax.collection import collect, logs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """Three scripted grasps of the rig (81 frames each), as collected for training."""
    out = tmp_path_factory.mktemp("sim") / "episodes.npz"
    return collect.collect(
        envs.make("shadow_turntable"),
        "grasp",
        3,
        81,
        "mujoco",
        0,
        str(out),
        chunk_size=3,
        log=lambda m: None,
    )


def _assert_same(got: data_lib.Dataset, want: data_lib.Dataset) -> None:
    np.testing.assert_array_equal(got.observations, want.observations)
    np.testing.assert_array_equal(got.contact, want.contact)
    # the commands come back through the control ranges: float32 rounding only
    np.testing.assert_allclose(got.actions, want.actions, rtol=0, atol=1e-6)
    assert got.sensor_names == want.sensor_names
    assert set(got.labels) == set(want.labels)
    for k, v in want.labels.items():
        np.testing.assert_array_equal(got.labels[k], v, err_msg=k)
        assert got.labels[k].dtype == v.dtype, k


def _rows(path):
    with open(path, newline="") as f:
        header, *rows = list(csv.reader(f))
    return header, rows


def _write_rows(path, header, rows):
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])


def test_schema_is_the_rigs_layout():
    assert logs.SENSOR_COLUMNS == st.sensor_names()
    assert [len(logs.GROUP_COLUMNS[g]) for g, _ in logs.GROUPS] == [20, 24, 20, 5]
    rig = envs.make("shadow_turntable")
    np.testing.assert_array_equal(logs.CTRL_RANGE, rig.ctrl_range)


def test_csv_round_trip(sim, tmp_path):
    path = tmp_path / "log.csv"
    logs.write_csv(path, sim)
    header, rows = _rows(path)
    assert header[:2] == ["episode", "frame"] and len(rows) == 3 * 81
    np.testing.assert_array_equal(np.float32(rows[0][2:71]), sim.observations[0, 0])
    _assert_same(logs.read_log(path), sim)
    # rows in any order, ids not from 0, extra columns ignored, no orientation column
    i = header.index("orientation")
    header2 = [h for j, h in enumerate(header) if j != i] + ["timestamp"]
    rows2 = [[c for j, c in enumerate(r) if j != i] + ["1.5"] for r in rows]
    rows2 = [rows2[k] for k in np.random.default_rng(0).permutation(len(rows2))]
    for r in rows2:
        r[0] = str(int(r[0]) + 10)
    _write_rows(path, header2, rows2)
    got = logs.read_log(path)
    assert got.meta["ignored_columns"] == ["timestamp"]
    np.testing.assert_array_equal(got.labels["orientation"], sim.labels["orientation"])
    np.testing.assert_array_equal(got.labels["episode_index"], sim.labels["episode_index"] + 10)
    np.testing.assert_array_equal(got.observations, sim.observations)


def test_npz_round_trip_and_import(sim, tmp_path):
    logs.write_npz(tmp_path / "log.npz", sim)
    logs.import_log(tmp_path / "log.npz", tmp_path / "ds.npz")
    _assert_same(data_lib.load(tmp_path / "ds.npz"), sim)
    # no frame indices: file order; no contact column: any pad pressure
    with np.load(tmp_path / "log.npz") as z:
        arrays = {k: z[k] for k in z.files if k not in ("frame", "contact")}
    np.savez(tmp_path / "bare.npz", **arrays)
    got = logs.read_log(tmp_path / "bare.npz")
    np.testing.assert_array_equal(got.observations, sim.observations)
    np.testing.assert_array_equal(got.contact, np.any(sim.observations[..., -5:] > 0, -1))


def _csv_case(path, header, rows, case):
    """Breaks a copy of the log as ``case`` says."""
    header, rows = list(header), [list(r) for r in rows]
    col = {h: j for j, h in enumerate(header)}
    if case == "missing_column":
        j = col["angles_FFJ3"]
        header.pop(j)
        rows = [r[:j] + r[j + 1 :] for r in rows]
    elif case == "missing_label":
        keep = [j for j, h in enumerate(header) if h not in ("orientation", "angle")]
        header, rows = [header[j] for j in keep], [[r[j] for j in keep] for r in rows]
    elif case == "ragged":
        rows = rows[:-1]
    elif case == "gap":  # episode 0 lacks frame 5, has 81 instead
        rows[5][col["frame"]] = "81"
    elif case == "nan":
        rows[100][col["efforts_FFJ3"]] = "nan"
    elif case == "inf":
        rows[7][col["pressures_TH"]] = "-inf"
    elif case == "not_a_number":
        rows[3][col["angles_WRJ1"]] = "0.1.2"
    elif case == "empty_cell":
        rows[3][col["angles_WRJ1"]] = ""
    elif case == "group_size":
        header.append("angles_XXJ9")
        rows = [r + ["0"] for r in rows]
    elif case == "label_changes":
        rows[81 + 40][col["orientation"]] = str((int(rows[81][col["orientation"]]) + 1) % 255)
    elif case == "labels_disagree":
        for r in rows[:81]:
            r[col["angle"]] = "0.5" if r[col["orientation"]] != "20" else "1.5"
    elif case == "degrees":
        rows[2][col["actions_FFJ3"]] = "45"
    else:
        raise KeyError(case)
    _write_rows(path, header, rows)


CSV_ERRORS = {
    "missing_column": "missing column 'angles_FFJ3'",
    "missing_label": "missing the label: an 'orientation' or 'angle' column",
    "ragged": "ragged episodes: episode 2 has 80 frames, episode 0 81",
    "gap": "episode 0's frame indices are not 0..80",
    "nan": "non-finite value nan in 'efforts_FFJ3' at data row 101 (episode 1, frame 19)",
    "inf": "non-finite value -inf in 'pressures_TH' at data row 8 (episode 0, frame 7)",
    "not_a_number": "line 5, column 'angles_WRJ1': '0.1.2' is not a number",
    "empty_cell": "line 5, column 'angles_WRJ1': '' is not a number",
    "group_size": "group 'angles' has 25 columns, expected 24: unknown column 'angles_XXJ9'",
    "label_changes": "label 'orientation' changes inside episode 1",
    "labels_disagree": "episode 0: orientation",
    "degrees": "episode 0, frame 2: command actions_FFJ3 = 45 rad outside its range",
}


@pytest.mark.parametrize("case", sorted(CSV_ERRORS))
def test_csv_errors(sim, tmp_path, case):
    logs.write_csv(tmp_path / "log.csv", sim)
    header, rows = _rows(tmp_path / "log.csv")
    _csv_case(tmp_path / "bad.csv", header, rows, case)
    with pytest.raises(data_lib.DatasetError) as e:
        logs.read_log(tmp_path / "bad.csv")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(tmp_path / "bad.csv")), msg
    assert CSV_ERRORS[case] in msg, msg


def test_npz_errors(sim, tmp_path):
    logs.write_npz(tmp_path / "log.npz", sim)
    with np.load(tmp_path / "log.npz") as z:
        good = {k: z[k] for k in z.files}

    def raises(arrays, text):
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(data_lib.DatasetError, match=text) as e:
            logs.read_log(tmp_path / "bad.npz")
        assert "\n" not in str(e.value)

    raises(
        {**good, "angles": good["angles"][:, :23]},
        r"group 'angles' has shape \(243, 23\), expected \[F, 24\]",
    )
    raises({k: v for k, v in good.items() if k != "efforts"}, "missing array 'efforts'")
    raises({k: v for k, v in good.items() if k != "episode"}, "missing array 'episode'")
    bad = good["pressures"].copy()
    bad[90, 2] = np.nan
    raises(
        {**good, "pressures": bad},
        r"non-finite value nan in 'pressures_MF' at data row 91 \(episode 1, frame 9\)",
    )
    angle = good["angle"].copy()
    angle[170] += 0.1
    raises({**good, "angle": angle}, "label 'angle' changes inside episode 2")
    raises({**good, "episode": good["episode"][:-1]}, "has 243 frames, 'episode' has 242")
    frame = good["frame"].copy()
    frame[81:162] = np.arange(1, 82)
    raises({**good, "frame": frame}, r"episode 1's frame indices are not 0..80: frame 1 where 0")
    raises(
        {**good, "angle": np.stack([good["angle"]] * 2, 1)},
        r"'angle' must hold one value per frame \(\[F\]\), got shape \(243, 2\)",
    )
    raises(
        {**good, "slip_limit": np.array(["a", None] * 121 + ["b"], object)},
        "member 'slip_limit.npy' is an object array",
    )


@pytest.mark.parametrize(
    "ext, message", [("csv", "not a text CSV log"), ("npz", "not an .npz log")]
)
def test_a_log_of_random_bytes_is_refused_in_one_line(tmp_path, ext, message):
    path = tmp_path / f"noise.{ext}"
    path.write_bytes(np.random.default_rng(0).integers(128, 256, 300, np.uint8).tobytes())
    with pytest.raises(data_lib.DatasetError, match=message) as e:
        logs.read_log(path)
    assert "\n" not in str(e.value) and "allow_pickle" not in str(e.value)


def test_binary_error_line(sim, tmp_path):
    """One subprocess: a broken log gives exit status 1 and exactly one ``error:`` line."""
    logs.write_csv(tmp_path / "log.csv", sim)
    header, rows = _rows(tmp_path / "log.csv")
    _csv_case(tmp_path / "bad.csv", header, rows, "ragged")
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": ROOT}
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.import_logs",
            f"--input={tmp_path / 'bad.csv'}",
            f"--out={tmp_path / 'out.npz'}",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "ragged episodes" in lines[0]
    assert not (tmp_path / "out.npz").exists()
