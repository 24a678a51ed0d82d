"""JSON files of a run: atomic writes and NaN-safe serialisation.

Every JSON file the project writes (stage records, metrics, summaries, run descriptions)
goes through ``write_json``: the object is made strict JSON first (numpy arrays and scalars
become lists and numbers, NaN and infinities become ``null``, so any JSON reader accepts
the file), written to a temporary file named for the writing process (seeds may run side
by side in one workdir) and moved over the target with ``os.replace``, so a reader sees
the old file or the complete new one, never a partial write.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones and non-finite floats as ``None``."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if hasattr(obj, "__array__"):  # jax arrays
        return to_jsonable(np.asarray(obj))
    return obj


def write_text(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (creating its folder)."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> None:
    """Writes ``to_jsonable(obj)`` to ``path`` atomically (creating its folder)."""
    # Serialised first: an object that cannot be written leaves the old file untouched.
    text = json.dumps(to_jsonable(obj), indent=indent, sort_keys=True, allow_nan=False)
    write_text(path, text + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """The JSON value in ``path``; a file that is not JSON raises ``ValueError`` naming it."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a JSON file (not UTF-8 text)") from None


def append_jsonl(path: str | os.PathLike, record: Mapping[str, Any]) -> None:
    """Appends one strict-JSON line to ``path`` (a JSON-lines log)."""
    with open(path, "a") as f:
        f.write(json.dumps(to_jsonable(record), sort_keys=True, allow_nan=False) + "\n")
