"""Grasp quality of a grasp dataset: does the scripted grasp really touch the target?

For each grasp cycle and shape (keyed by name: box, cylinder, ellipsoid): the fraction of episodes in which at least
``min_digits`` of the five digits (thumb and four fingers, any of their three touch
sensors) fire while the hand is closed; and touch while the hand is fully open (phase
``open``), which should be none.
"""

from __future__ import annotations

import numpy as np

from envs.mpl_hand import digit_touch_indices
from envs.mpl_hand_model import DIGITS, SHAPE_NAMES
from preco_jax.data import Dataset, DatasetError


def grasp_quality(ds: Dataset, min_digits: int = 4, num_cycles: int = 3) -> dict:
    """Figures as a JSON-able dict; needs the ``phase`` label of grasp collection."""
    if "phase" not in ds.labels:
        raise DatasetError(
            "dataset has no 'phase' label: collect it with experiments.collect --config=grasp"
        )
    names = list(ds.sensor_names)
    obs, phase, cls = ds.observations, ds.labels["phase"], ds.labels["shape_class"]
    length = ds.episode_length // num_cycles
    out = {"episodes": ds.num_episodes, "min_digits": min_digits, "cycles": []}
    for c in range(num_cycles):
        sl = slice(c * length, (c + 1) * length)
        closed = phase[:, sl] == 2
        digits = np.stack(
            [
                (obs[:, sl][..., idx].max(-1) * closed).max(1) > 0
                for idx in digit_touch_indices().values()
            ],
            -1,
        )
        ok = digits.sum(-1) >= min_digits
        out["cycles"].append(
            {
                "cycle": c,
                "fraction_ok": float(ok.mean()),
                "by_shape": {
                    SHAPE_NAMES[int(k)]: float(ok[cls == k].mean()) for k in np.unique(cls)
                },
                "per_digit": dict(zip(DIGITS, map(float, digits.mean(0)), strict=True)),
            }
        )
    touch = obs[..., [i for i, n in enumerate(names) if n.startswith("touch_")]]
    open_ = phase == 0
    out["open_steps"] = int(open_.sum())
    out["open_steps_with_touch"] = int((touch.max(-1)[open_] > 0).sum())
    out["fraction_ok_all_cycles"] = float(np.mean([cy["fraction_ok"] for cy in out["cycles"]]))
    return out
