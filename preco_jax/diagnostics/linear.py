"""Linear probes in numpy: how much of a class label a linear reader finds in some features.

A multinomial logistic regression (softmax regression) fitted by full-batch gradient
descent on features standardised with the mean and standard deviation of the steps it is
fitted on, so that offsets far below a sensor's usual range still count. Small and exact
enough to answer "is there a linear trace of the label here at all?"; the learned probes
of ``diagnostics.probes`` answer how much a trained reader gets.

``open_phase_leak`` applies it to the passive experiment's premise: while the hand is
fully open no touch sensor fires, so a memoryless reader of x_t should be near chance
(ln 3 = 1.10 nats, accuracy 1/3 for three balanced shapes) at open steps after a grasp.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from preco_jax.data import Dataset, DatasetError


class LinearProbe(NamedTuple):
    """A fitted probe: ``softmax(((x - mean) / scale) @ weights + bias)``.

    mean, scale: [D] the standardisation of the fitting set; weights [D, C]; bias [C].
    """

    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: np.ndarray


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(-1, keepdims=True)
    p = np.exp(z)
    return p / p.sum(-1, keepdims=True)


def fit_logistic(
    x: np.ndarray,
    y: np.ndarray,
    num_classes: int,
    steps: int = 500,
    l2: float = 1e-3,
    learning_rate: float = 0.5,
) -> LinearProbe:
    """Softmax regression of ``y`` [M] (ints in 0..num_classes-1) on ``x`` [M, D].

    ``steps`` full-batch gradient steps on the mean cross-entropy plus ``l2/2 |W|^2`` (the
    bias is not decayed), from zero weights; deterministic. A constant feature (scale 0)
    stays at zero after standardisation instead of dividing by zero.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y)
    if x.ndim != 2 or y.shape != x.shape[:1]:
        raise ValueError(f"fit_logistic: x must be [M, D] and y [M], got {x.shape} and {y.shape}")
    if len(y) == 0:
        raise ValueError("fit_logistic: no examples to fit")
    if not np.issubdtype(y.dtype, np.integer) or y.min() < 0 or y.max() >= num_classes:
        raise ValueError(f"fit_logistic: y must hold integers in 0..{num_classes - 1}")
    mean, scale = x.mean(0), x.std(0) + 1e-6
    z = (x - mean) / scale
    w, b = np.zeros((x.shape[1], num_classes)), np.zeros(num_classes)
    onehot = np.eye(num_classes)[y]
    for _ in range(steps):
        g = _softmax(z @ w + b) - onehot  # d mean CE / d logits, times M
        w -= learning_rate * (z.T @ g / len(z) + l2 * w)
        b -= learning_rate * g.mean(0)
    return LinearProbe(mean, scale, w, b)


def predict_proba(probe: LinearProbe, x: np.ndarray) -> np.ndarray:
    """Class probabilities [M, C] of ``x`` [M, D]."""
    z = (np.asarray(x, np.float64) - probe.mean) / probe.scale
    return _softmax(z @ probe.weights + probe.bias)


def evaluate(probe: LinearProbe, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(mean cross-entropy in nats, accuracy) of ``probe`` on ``x`` [M, D], ``y`` [M]."""
    p = predict_proba(probe, x)
    ce = -np.log(p[np.arange(len(y)), y] + 1e-12).mean()
    return float(ce), float((p.argmax(-1) == y).mean())


def sensor_groups(sensor_names: tuple[str, ...] | list[str]) -> dict[str, list[int]]:
    """Sensor indices by the name's prefix before ``_`` (jointpos, touch, ...), plus ``all``."""
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(sensor_names):
        groups.setdefault(name.split("_", 1)[0], []).append(i)
    groups["all"] = list(range(len(sensor_names)))
    return groups


def open_phase_leak(
    ds: Dataset, test_fraction: float = 1 / 3, steps: int = 500, l2: float = 1e-3
) -> dict:
    """Linear probes of the shape class from x_t at fully open steps after the first grasp.

    Needs the ``phase`` label [N, T] of grasp collection (0 = open) and ``shape_class`` [N].
    "After the first grasp" is t >= T // 3 (the grasp policy runs three cycles). The last
    ``round(N * test_fraction)`` episodes are held out: the split is by episode, so a probe
    cannot score by recognising an episode. One probe per sensor group (``sensor_groups``).

    Returns a JSON-able dict: ``open_steps_train``, ``open_steps_test``, ``num_classes``,
    ``chance_ce`` (ln C) and ``groups``: name -> {dims, test_ce, test_accuracy}.
    """
    if "phase" not in ds.labels:
        raise DatasetError("dataset has no 'phase' label: collect it with --policy=grasp")
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    obs, phase, cls = ds.observations, ds.labels["phase"], ds.labels["shape_class"]
    n, t = phase.shape
    n_test = max(1, int(round(n * test_fraction)))
    if n - n_test < 3:
        raise DatasetError(f"dataset has {n} episodes; need at least {n_test + 3}")
    open_ = (phase == 0) & (np.arange(t) >= t // 3)[None]
    train = (np.arange(n) < n - n_test)[:, None]
    fit_mask, test_mask = open_ & train, open_ & ~train
    if not fit_mask.any() or not test_mask.any():
        raise DatasetError("dataset has no fully open steps after the first grasp in a split")
    labels = np.broadcast_to(cls[:, None], phase.shape)
    num_classes = int(cls.max()) + 1
    out = {
        "open_steps_train": int(fit_mask.sum()),
        "open_steps_test": int(test_mask.sum()),
        "num_classes": num_classes,
        "chance_ce": float(np.log(num_classes)),
        "groups": {},
    }
    for name, idx in sensor_groups(ds.sensor_names).items():
        x = obs[..., idx]
        probe = fit_logistic(x[fit_mask], labels[fit_mask], num_classes, steps, l2)
        ce, acc = evaluate(probe, x[test_mask], labels[test_mask])
        out["groups"][name] = {"dims": len(idx), "test_ce": ce, "test_accuracy": acc}
    return out
