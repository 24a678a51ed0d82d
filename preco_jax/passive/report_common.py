"""What the passive report's sections share: their inputs and how numbers are printed."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


def fmt(v, p: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{p}f}"


def ci_cell(v, key: str) -> str:
    return "n/a" if v is None else f"{v[key]:.3f} [{v['lo']:.3f}, {v['hi']:.3f}]"


def spread(values) -> dict | None:
    """Mean, sd, min and max over seeds of the finite ``values``; None when there are none."""
    v = np.array([np.nan if x is None else x for x in values], float)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    return {
        "mean": float(v.mean()),
        "sd": float(v.std()),
        "min": float(v.min()),
        "max": float(v.max()),
        "num_seeds": int(v.size),
    }


def spread_cell(v, p: int = 3) -> str:
    if v is None:
        return "n/a"
    return f"{v['mean']:.{p}f} +- {v['sd']:.{p}f} [{v['min']:.{p}f}, {v['max']:.{p}f}]"


class Inputs(NamedTuple):
    """What every section of the report is built from."""

    workdir: str
    size_name: str
    size: Any  # the run's PassiveSize
    seeds: list[int]
    sums: dict  # [seed] eval/summary.json, with open_phase and verdicts recomputed
    records: dict  # [seed][stage] stage records
    joint: dict | None  # [stage] records of the stages run for all seeds as one program
    run: dict  # provenance.run_info()
    deviations: dict | None = None  # {path: value} replaced in the size (sizes.resolve)
