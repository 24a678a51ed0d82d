"""Robot logs of the turntable rig (paper Section 7.2) -> our dataset format.

A log holds F frames, one per control step, of many episodes. The schema is the rig's
observation layout (``envs/shadow_turntable.py``), so that logs of the real hand and the
simulated rig's datasets are interchangeable.

Per frame, in this order (the order of ``Dataset.observations``; 69 values):

  group      values  columns (CSV)                 units
  actions    20      actions_<actuator>            rad: the joint positions commanded for the
                                                   control step that ended at this frame (a
                                                   coupled J0 actuator: J1 + J2)
  angles     24      angles_<joint>                rad: measured joint positions
  efforts    20      efforts_<actuator>            N m (the real hand: tendon tension
                                                   differences, in its own units)
  pressures  5       pressures_<digit>             N (the real hand: raw pad readings),
                                                   thumb first: TH FF MF RF LF

with actuators, joints and digits in the order of ``envs/shadow_hand_model.py``
(``ACTUATORS``, ``JOINTS``, ``DIGITS``); the model standardises every value, so only the
units' consistency within a log matters. Besides the sensors, every frame carries

  episode      int     the episode id: the frames of an episode share it
  frame        int     the frame's index in its episode, 0..T-1, no gaps or repeats
  orientation  int     the turntable's orientation index 0..254 (angle 2 pi k / 255) and/or
  angle        float   its angle in radians, [0, 2 pi); either one, or both if they agree
                       (within half an index). Fixed within an episode.
  contact      0/1     optional: the hand touches the object (default: any pressure > 0)
  slip_limit   float   optional, rad: how far the table may slip (default 0)

Every episode has the same number of frames T (the rig's: 81). Formats:

  CSV  a header row naming the columns (any order), then one row per frame; rows of an
       episode in any order (sorted by ``frame``). Columns outside the schema are ignored
       (listed in ``meta["ignored_columns"]``), except ones that start with a group's
       prefix (``angles_...``): those mean the group has the wrong size and are refused.
  NPZ  arrays over the F frames: ``actions [F, 20]``, ``angles [F, 24]``, ``efforts
       [F, 20]``, ``pressures [F, 5]``, ``episode [F]``, ``orientation [F]`` and/or
       ``angle [F]``; optional ``frame [F]`` (default: file order within an episode),
       ``contact [F]``, ``slip_limit [F]``.

The dataset (``preco_jax/data.py``) has the episodes in increasing id, observations
``[N, T, 69]`` as above, and the actions u_t in the rig's normalised units: u_t (applied
after x_t) is the command of the next frame, ``2 (a_{t+1} - lo) / (hi - lo) - 1`` over the
actuator's control range [lo, hi], and the last frame holds the command before it (a log
does not know what would have come next; the rig's grasp holds its pose there too).
Commands outside the control ranges by more than ``RANGE_TOL`` are refused (degrees, or
another hand's calibration). Labels: ``orientation``, ``angle``, ``slip_limit``,
``episode_index`` (the ids) and ``shape_class`` 0 (one object).

Every problem raises ``data.DatasetError`` naming it in one line: a missing column or
array, a group of the wrong size, a value that is not a finite number, episodes of unequal
length or frame indices with gaps, a label that changes inside an episode.
"""

from __future__ import annotations

import csv
import dataclasses
import os
from collections.abc import Mapping

import numpy as np

from envs import shadow_hand_model as hm
from envs import shadow_turntable as st
from preco_jax import data as data_lib

GROUPS = st.GROUPS  # (name, size) in observation order
GROUP_COLUMNS = {
    "actions": tuple(f"actions_{a}" for a in hm.ACTUATORS),
    "angles": tuple(f"angles_{j}" for j in hm.JOINTS),
    "efforts": tuple(f"efforts_{a}" for a in hm.ACTUATORS),
    "pressures": tuple(f"pressures_{d}" for d in hm.DIGITS),
}
SENSOR_COLUMNS = tuple(c for g, _ in GROUPS for c in GROUP_COLUMNS[g])  # == st.sensor_names()
LABEL_COLUMNS = ("orientation", "angle")
OPTIONAL_COLUMNS = ("contact", "slip_limit")
INDEX_COLUMNS = ("episode", "frame")
CSV_COLUMNS = (*INDEX_COLUMNS, *SENSOR_COLUMNS, *LABEL_COLUMNS, *OPTIONAL_COLUMNS)
CTRL_RANGE = np.asarray(hm.ACTUATOR_RANGES, np.float32)  # [20, 2], as the env's ctrl_range
RANGE_TOL = 1e-3  # rad
_STEP = 2 * np.pi / st.NUM_ORIENTATIONS
Error = data_lib.DatasetError


def read_log(path: str | os.PathLike, fmt: str = "auto") -> data_lib.Dataset:
    """Reads a CSV or NPZ log (``fmt``: ``csv``, ``npz`` or ``auto``, by the extension) and
    returns the validated dataset; raises ``DatasetError`` naming the problem."""
    path = os.fspath(path)
    if fmt == "auto":
        fmt = os.path.splitext(path)[1].lower().lstrip(".")
        if fmt not in ("csv", "npz"):
            raise Error(
                f"{path}: cannot tell the log format from the extension; name it .csv "
                "or .npz, or pass the format"
            )
    if fmt not in ("csv", "npz"):
        raise Error(f"unknown log format {fmt!r}; expected csv or npz")
    if not os.path.isfile(path):
        raise Error(f"{path}: no such log file")
    frames, ignored = (_read_csv if fmt == "csv" else _read_npz)(path)
    ds = frames_to_dataset(frames, path)
    meta = {
        **ds.meta,
        "source": os.path.abspath(path),
        "log_format": fmt,
        "ignored_columns": ignored,
    }
    return data_lib.validate(dataclasses.replace(ds, meta=meta), where=path)


def import_log(src: str | os.PathLike, out: str | os.PathLike, fmt: str = "auto"):
    """``read_log(src, fmt)`` written to ``out`` (``data.save``); returns the dataset."""
    ds = read_log(src, fmt)
    data_lib.save(out, ds)
    return ds


def frames_to_dataset(frames: Mapping[str, np.ndarray], where: str = "log") -> data_lib.Dataset:
    """The dataset of per-frame arrays: ``episode [F]``, ``frame [F]``, the four groups
    ``[F, n]``, ``orientation`` and/or ``angle [F]``, optional ``contact``, ``slip_limit``.

    ``where`` starts every error message (a file name)."""
    for g, n in GROUPS:
        if g not in frames:
            raise Error(f"{where}: missing the '{g}' group ({n} values per frame)")
        if frames[g].ndim != 2 or frames[g].shape[1] != n:
            raise Error(f"{where}: group '{g}' has shape {frames[g].shape}, expected [F, {n}]")
    if "episode" not in frames:
        raise Error(f"{where}: missing the episode ids ('episode')")
    if not any(k in frames for k in LABEL_COLUMNS):
        raise Error(f"{where}: missing the label: an 'orientation' or 'angle' column")
    for k in (*INDEX_COLUMNS, *LABEL_COLUMNS, *OPTIONAL_COLUMNS):
        if k in frames and frames[k].ndim != 1:
            raise Error(
                f"{where}: '{k}' must hold one value per frame ([F]), got shape {frames[k].shape}"
            )
    num_frames = frames["episode"].shape[0]
    for k, v in frames.items():
        if v.shape[:1] != (num_frames,):
            raise Error(
                f"{where}: '{k}' has {v.shape[0] if v.ndim else 0} frames, "
                f"'episode' has {num_frames}"
            )
        _check_finite(v, k, frames, where)
    if num_frames == 0:
        raise Error(f"{where}: no frames")
    episode = _as_int(frames["episode"], "episode", where)
    frame = _as_int(frames["frame"], "frame", where) if "frame" in frames else None
    order, ids, length = _episode_order(episode, frame, where)
    n = len(ids)

    def per_frame(v):
        return v[order].reshape(n, length, *v.shape[1:])

    obs = np.concatenate([per_frame(frames[g]) for g, _ in GROUPS], -1).astype(np.float32)
    labels = {k: per_frame(frames[k]) for k in (*LABEL_COLUMNS, "slip_limit") if k in frames}
    for k, v in labels.items():  # fixed within an episode
        changed = np.any(v != v[:, :1], axis=1)
        if changed.any():
            i = int(np.argmax(changed))
            t = int(np.argmax(v[i] != v[i, 0]))
            raise Error(
                f"{where}: label '{k}' changes inside episode {ids[i]} ({v[i, 0]:g} at "
                f"frame 0, {v[i, t]:g} at frame {t})"
            )
    labels = {k: v[:, 0] for k, v in labels.items()}
    orientation, angle = _orientation(labels, ids, where)
    if "contact" in frames:
        c = per_frame(frames["contact"])
        if not np.all((c == 0) | (c == 1)):
            raise Error(f"{where}: 'contact' must be 0 or 1")
        contact = c.astype(bool)
    else:
        contact = np.any(obs[..., -GROUPS[-1][1] :] > 0, axis=-1)
    return data_lib.validate(
        data_lib.Dataset(
            observations=obs,
            actions=_actions(obs[..., : GROUPS[0][1]], ids, where),
            contact=contact,
            labels={
                "shape_class": np.zeros(n, np.int32),
                "orientation": orientation,
                "angle": angle,
                "slip_limit": labels.get("slip_limit", np.zeros(n)).astype(np.float32),
                "episode_index": ids,
            },
            sensor_names=SENSOR_COLUMNS,
            meta={"env": "shadow_turntable", "episode_length": length, "num_episodes": n},
        ),
        where=where,
    )


def _check_finite(v: np.ndarray, name: str, frames, where: str) -> None:
    if v.dtype.kind not in "biuf":
        raise Error(f"{where}: '{name}' must hold numbers, got {v.dtype}")
    bad = ~np.isfinite(v) if v.dtype.kind == "f" else None
    if bad is not None and bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        col = name
        if v.ndim == 2:
            names = GROUP_COLUMNS.get(name) or [f"{name}[{j}]" for j in range(v.shape[1])]
            col = names[idx[1]]
        raise Error(
            f"{where}: non-finite value {v[idx]} in '{col}' at {_frame_name(frames, idx[0])}"
        )


def _frame_name(frames, f: int) -> str:
    """``data row r (episode e, frame t)``; a CSV's data row r is its line r + 1."""
    ep = _id(frames["episode"][f])
    at = f", frame {_id(frames['frame'][f])}" if "frame" in frames else ""
    return f"data row {f + 1} (episode {ep}{at})"


def _id(v) -> str:
    """An id or index as read (a CSV's are floats): ``3``, not ``3.0``."""
    v = float(v)
    return str(int(v)) if np.isfinite(v) and v == int(v) else repr(v)


def _as_int(v: np.ndarray, name: str, where: str) -> np.ndarray:
    if v.dtype.kind == "f":
        if not np.all(v == np.round(v)):
            raise Error(f"{where}: '{name}' must be integers, got {v[v != np.round(v)][0]!r}")
    return v.astype(np.int64)


def _episode_order(episode, frame, where: str):
    """(frame order [N * T] sorting by episode id then frame, ids [N], T)."""
    ids, counts = np.unique(episode, return_counts=True)
    if len(set(counts.tolist())) > 1:
        short = ids[np.argmin(counts)]
        raise Error(
            f"{where}: ragged episodes: episode {short} has {counts.min()} frames, "
            f"episode {ids[np.argmax(counts)]} {counts.max()}"
        )
    length = int(counts[0])
    if length < 2:
        raise Error(f"{where}: episodes of {length} frame; at least 2 needed")
    if frame is None:  # file order within an episode
        order = np.argsort(episode, kind="stable")
    else:
        order = np.lexsort((frame, episode))
        got = frame[order].reshape(len(ids), length)
        bad = np.any(got != np.arange(length), axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            t = int(np.argmax(got[i] != np.arange(length)))
            raise Error(
                f"{where}: episode {ids[i]}'s frame indices are not 0..{length - 1}: "
                f"frame {got[i, t]} where {t} belongs (a gap or a repeat)"
            )
    return order, ids.astype(np.int64), length


def _orientation(labels, ids, where: str):
    """(orientation int32 [N], angle float32 [N]) from either label, checked to agree."""
    if "angle" in labels:
        angle = labels["angle"].astype(np.float32)
        if np.any((angle < 0) | (angle >= 2 * np.pi)):
            i = int(np.argmax((angle < 0) | (angle >= 2 * np.pi)))
            raise Error(f"{where}: episode {ids[i]}: angle {angle[i]} outside [0, 2 pi) rad")
    if "orientation" in labels:
        k = _as_int(labels["orientation"], "orientation", where)
        if np.any((k < 0) | (k >= st.NUM_ORIENTATIONS)):
            i = int(np.argmax((k < 0) | (k >= st.NUM_ORIENTATIONS)))
            raise Error(
                f"{where}: episode {ids[i]}: orientation {k[i]} outside "
                f"0..{st.NUM_ORIENTATIONS - 1}"
            )
        k = k.astype(np.int32)
        if "angle" not in labels:
            return k, st.orientation_angle(np, k)
        off = np.abs(np.angle(np.exp(1j * (angle.astype(np.float64) - k * _STEP))))
        if np.any(off > _STEP / 2):
            i = int(np.argmax(off))
            raise Error(
                f"{where}: episode {ids[i]}: orientation {k[i]} and angle {angle[i]} disagree"
            )
        return k, angle
    k = np.round(angle.astype(np.float64) / _STEP).astype(np.int32) % st.NUM_ORIENTATIONS
    return k, angle


def _actions(commands: np.ndarray, ids, where: str) -> np.ndarray:
    """u [N, T, 20] from the commanded positions [N, T, 20] (rad): u_t from frame t + 1's
    command, the last frame holding the one before."""
    lo, hi = CTRL_RANGE[:, 0].astype(np.float64), CTRL_RANGE[:, 1].astype(np.float64)
    out = (commands < lo - RANGE_TOL) | (commands > hi + RANGE_TOL)
    if out.any():
        i, t, a = np.argwhere(out)[0]
        raise Error(
            f"{where}: episode {ids[i]}, frame {t}: command actions_{hm.ACTUATORS[a]} = "
            f"{commands[i, t, a]:.4g} rad outside its range [{lo[a]:.4g}, {hi[a]:.4g}]"
        )
    u = np.clip(2.0 * (commands.astype(np.float64) - lo) / (hi - lo) - 1.0, -1.0, 1.0)
    return np.concatenate([u[:, 1:], u[:, -1:]], 1).astype(np.float32)


# ---------------------------------------------------------------------------- readers


def _read_csv(path: str) -> tuple[dict[str, np.ndarray], list[str]]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if not header:
                raise Error(f"{path}: empty CSV (no header row)")
            header = [h.strip() for h in header]
            rows = list(reader)
    except UnicodeDecodeError as e:
        raise Error(f"{path}: not a text CSV log (byte {e.start} is not UTF-8 text)") from None
    except csv.Error as e:
        raise Error(f"{path}: not a readable CSV log ({e})") from None
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise Error(f"{path}: column '{dup[0]}' appears twice")
    _check_group_columns(header, path)
    missing = [c for c in (*INDEX_COLUMNS, *SENSOR_COLUMNS) if c not in header]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise Error(f"{path}: missing column '{missing[0]}'{more}")
    if not any(c in header for c in LABEL_COLUMNS):
        raise Error(f"{path}: missing the label: an 'orientation' or 'angle' column")
    for r, row in enumerate(rows):
        if len(row) != len(header):
            raise Error(f"{path}: line {r + 2} has {len(row)} fields, the header {len(header)}")
    cells = np.asarray(rows, dtype=str).reshape(len(rows), len(header))
    known = set(CSV_COLUMNS)
    col = {h: j for j, h in enumerate(header)}

    def numbers(name):
        j = col[name]
        try:
            return cells[:, j].astype(np.float64)
        except ValueError:
            for r, s in enumerate(cells[:, j]):
                try:
                    float(s)
                except ValueError:
                    raise Error(
                        f"{path}: line {r + 2}, column '{name}': {str(s)!r} is not a number"
                    ) from None
            raise

    frames = {
        k: numbers(k) for k in (*INDEX_COLUMNS, *LABEL_COLUMNS, *OPTIONAL_COLUMNS) if k in col
    }
    for g, _ in GROUPS:
        frames[g] = np.stack([numbers(c) for c in GROUP_COLUMNS[g]], -1)
    return frames, [h for h in header if h not in known]


def _check_group_columns(header, where: str) -> None:
    for g, n in GROUPS:
        extra = [h for h in header if h.startswith(f"{g}_") and h not in GROUP_COLUMNS[g]]
        if extra:
            got = sum(h.startswith(f"{g}_") for h in header)
            raise Error(
                f"{where}: group '{g}' has {got} columns, expected {n}: unknown column '{extra[0]}'"
            )


def _read_npz(path: str) -> tuple[dict[str, np.ndarray], list[str]]:
    arrays = data_lib.read_npz(path, what="log")
    known = {*INDEX_COLUMNS, *LABEL_COLUMNS, *OPTIONAL_COLUMNS, *(g for g, _ in GROUPS)}
    for g, n in GROUPS:
        if g not in arrays:
            raise Error(f"{path}: missing array '{g}' ([F, {n}])")
        a = arrays[g]
        if a.ndim != 2 or a.shape[1] != n:
            raise Error(f"{path}: group '{g}' has shape {a.shape}, expected [F, {n}]")
    if "episode" not in arrays:
        raise Error(f"{path}: missing array 'episode' ([F] episode ids)")
    frames = {k: v for k, v in arrays.items() if k in known}
    return frames, sorted(k for k in arrays if k not in known)


# ---------------------------------------------------------------------------- writers


def dataset_to_frames(ds: data_lib.Dataset) -> dict[str, np.ndarray]:
    """The per-frame arrays of the schema for a rig dataset (episode ids from
    ``episode_index`` if present, else 0..N-1)."""
    if tuple(ds.sensor_names) != SENSOR_COLUMNS:
        raise Error("dataset_to_frames: not the turntable rig's 69 sensors")
    n, t, _ = ds.observations.shape
    ids = np.asarray(ds.labels.get("episode_index", np.arange(n)), np.int64)
    flat = ds.observations.reshape(n * t, -1)
    frames, start = {"episode": np.repeat(ids, t), "frame": np.tile(np.arange(t), n)}, 0
    for g, size in GROUPS:
        frames[g] = flat[:, start : start + size]
        start += size
    for k in ("orientation", "angle", "slip_limit"):
        if k in ds.labels:
            frames[k] = np.repeat(np.asarray(ds.labels[k]), t)
    frames["contact"] = ds.contact.reshape(-1).astype(np.int8)
    return frames


def write_npz(path: str | os.PathLike, ds: data_lib.Dataset) -> None:
    """Writes a rig dataset as an NPZ log of the schema."""
    np.savez(path, **dataset_to_frames(ds))


def write_csv(path: str | os.PathLike, ds: data_lib.Dataset) -> None:
    """Writes a rig dataset as a CSV log of the schema (float32 values exactly: 9 digits)."""
    fr = dataset_to_frames(ds)
    cols = [c for c in CSV_COLUMNS if c in fr or c in SENSOR_COLUMNS]
    values = {"episode": fr["episode"], "frame": fr["frame"]}
    for g, _ in GROUPS:
        values.update(zip(GROUP_COLUMNS[g], fr[g].T, strict=True))
    values.update({k: fr[k] for k in (*LABEL_COLUMNS, *OPTIONAL_COLUMNS) if k in fr})
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(len(fr["episode"])):
            w.writerow([_fmt(values[c][i]) for c in cols])


def _fmt(v) -> str:
    if isinstance(v, (np.floating, float)):
        return f"{float(v):.9g}"
    return str(int(v))
