"""JSON helpers: strict JSON out of numpy and NaN, atomic replacement; time budgets."""

import json
import math
import os

import numpy as np
import pytest

from preco_jax import budget, io


def test_write_json_is_strict_json_with_nan_as_null(tmp_path):
    path = tmp_path / "sub" / "x.json"
    io.write_json(
        path,
        {
            "a": np.float32(1.5),
            "b": np.array([1.0, np.nan, np.inf]),
            "c": (np.int64(3), math.nan),
            4: np.bool_(True),
        },
    )
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": 1.5, "b": [1.0, None, None], "c": [3, None], "4": True}
    assert io.read_json(path)["a"] == 1.5


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "x.json"
    io.write_json(path, {"v": 1})
    with pytest.raises(TypeError):
        io.write_json(path, {"v": object()})
    assert io.read_json(path) == {"v": 1}
    assert os.listdir(tmp_path) == ["x.json"]  # no temporary file left behind


def test_read_json_names_a_broken_file(tmp_path):
    path = tmp_path / "x.json"
    path.write_text('{"v": 1')
    with pytest.raises(ValueError, match="x.json: not valid JSON"):
        io.read_json(path)


def test_deadline():
    assert not budget.Deadline.after(0).expired()
    assert not budget.Deadline.after(None).expired()
    assert budget.Deadline.after(3600).at is not None
    with pytest.raises(budget.BudgetExceeded):
        budget.Deadline(at=0.0).check()
    with pytest.raises(ValueError, match=">= 0"):
        budget.Deadline.after(-1)


def test_format_duration():
    assert [budget.format_duration(s) for s in (0.4, 59, 75, 3599, 5400)] == [
        "0s",
        "59s",
        "1m15s",
        "59m59s",
        "1h30m",
    ]
