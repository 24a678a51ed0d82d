"""How faint a shape code a probe can see: a positive control planted into the run's own features.

A probe at chance says "no memory" only as far as it could have seen one. To state how far,
a code of known strength is planted into the very features and steps the probe is judged
on, the probe is fitted again, and the smallest strength it detects is its sensitivity.

Planted code. One random unit direction ``u`` (seeded) of the whitened feature space,
mapped back by ``C^(1/2)`` (``C`` the features' covariance at the judged steps of the
fitting episodes): an episode of class c gets, at every judged step, the offset
``strength * a_c * C^(1/2) u``, with ``a_c`` spaced evenly in [-1, 1] over the C classes
(-1, 0, 1 for three). So ``strength`` is the Mahalanobis distance between neighbouring
classes, in standard deviations of the features' own variation along the code, and the
code lies where the features vary. Scaled per feature along a random direction instead, a
code over correlated features (a hand's sensors move together) would mostly fall where no
episode varies and be read at any strength: a sensitivity stated that way is optimistic.
The rest of the features (and whatever they already hold) is left as it is.

Detection, as the verdict reads a probe: at each strength the planted probe is scored on
the planted test steps, one mean CE per test episode; the strength is detected when that
CE lies below chance (the entropy of the test episodes' class frequencies) in at least
``1 - alpha`` of bootstrap resamples of the test episodes. The effect is chance minus the
planted probe's CE, in nats; the minimum detectable effect (MDE) is the effect at the
smallest detected strength: "no code larger than MDE nats" is what this probe at chance
can claim. The unplanted probe is scored the same way (``base_*``): if it is already below
chance, the features hold a code of their own and the MDE is not the statement to make.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

# Strengths tried, in standard deviations of the features along the code: from far below a
# residual trace to an obvious code.
STRENGTHS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


def class_codes(num_classes: int) -> np.ndarray:
    """``[C]`` the code value ``a_c`` of each class, evenly spaced in [-1, 1]."""
    if num_classes < 2:
        raise ValueError(f"class_codes: need at least 2 classes, got {num_classes}")
    return np.linspace(-1.0, 1.0, num_classes)


def whitened_axes(cov: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``[count, F]``: ``C^(1/2) q_i`` for ``count`` orthonormal random directions ``q_i``
    (fixed by ``seed``) of the span of ``cov [F, F]`` (``C``). A unit code along one is one
    standard deviation of the features' variation in the whitened space, and has no part
    where they do not vary."""
    cov = np.asarray(cov, np.float64)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1] or not np.isfinite(cov).all():
        raise ValueError(f"whitened_axes: covariance {cov.shape} must be a finite [F, F]")
    evals, evecs = np.linalg.eigh((cov + cov.T) / 2)
    span = evals > 1e-12 * max(evals.max(), 1e-300)
    if span.sum() < count:
        raise ValueError(f"whitened_axes: the features vary in fewer than {count} directions")
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(int(span.sum()), count)))
    return ((evecs[:, span] * np.sqrt(evals[span])) @ q).T


def covariance(rows: np.ndarray) -> np.ndarray:
    """``[F, F]`` covariance (float64) of ``rows [M, F]`` (M >= 2)."""
    rows = np.asarray(rows, np.float64)
    if rows.ndim != 2 or len(rows) < 2:
        raise ValueError(f"covariance: rows {rows.shape} must be [M >= 2, F]")
    return np.atleast_2d(np.cov(rows, rowvar=False))


def code_axis(cov: np.ndarray, seed: int) -> np.ndarray:
    """``[F]`` the planted code's axis ``C^(1/2) u`` (module docstring) of features with
    covariance ``cov [F, F]``."""
    return whitened_axes(cov, 1, seed)[0]


def plant(
    rows: np.ndarray,
    labels: np.ndarray,
    strength: float,
    axis: np.ndarray,
    num_classes: int,
) -> np.ndarray:
    """``rows [M, F]`` with the code of each row's class ``labels [M]`` added: ``strength *
    a_c * axis`` (``axis [F]``: ``code_axis``)."""
    rows = np.asarray(rows, np.float64)
    if rows.ndim != 2 or labels.shape != rows.shape[:1] or axis.shape != rows.shape[1:]:
        raise ValueError(
            f"plant: rows {rows.shape}, labels {labels.shape} and axis "
            f"{axis.shape} must be [M, F], [M] and [F]"
        )
    return rows + offsets(strength, axis, num_classes)[np.asarray(labels)]


def episode_means(values: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Mean of ``values [M]`` per episode id of ``episodes [M]``, in sorted id order."""
    ids, inverse = np.unique(episodes, return_inverse=True)
    return np.bincount(inverse, values) / np.bincount(inverse)


def chance_ce(episode_classes: np.ndarray, num_classes: int) -> float:
    """Entropy (nats) of the class frequencies of ``episode_classes [N]``: the CE of the
    best reader that knows nothing but those frequencies."""
    p = np.bincount(np.asarray(episode_classes), minlength=num_classes) / len(episode_classes)
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


class Sensitivity(NamedTuple):
    """One probe's positive control (module docstring): per strength the planted probe's
    mean episode CE, its 95% bootstrap band, the fraction of resamples below chance and
    whether that is detected; the same for the unplanted probe; the MDE in nats."""

    strengths: tuple[float, ...]
    chance: float
    ce: list[float]
    ce_lo: list[float]
    ce_hi: list[float]
    p_detect: list[float]
    detected: list[bool]
    base_ce: float
    base_p_detect: float
    mde: float | None  # nats below chance at the smallest detected strength; None: none
    mde_strength: float | None

    @property
    def effect(self) -> list[float]:
        """Chance minus the planted probe's CE at each strength (nats)."""
        return [self.chance - c for c in self.ce]

    def to_json(self) -> dict:
        return {**self._asdict(), "strengths": list(self.strengths)}


# fit(rows [M, F], labels [M]) -> a function (rows [M', F], labels [M']) -> per-row CE.
Fitter = Callable[[np.ndarray, np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]]


def measure(
    fit: Fitter,
    train: tuple[np.ndarray, np.ndarray],
    test: tuple[np.ndarray, np.ndarray, np.ndarray],
    num_classes: int,
    strengths: Sequence[float] = STRENGTHS,
    num_boot: int = 500,
    alpha: float = 0.05,
    seed: int = 0,
) -> Sensitivity:
    """The positive control of the probe ``fit`` makes (module docstring).

    Args:
      fit: ``fit(rows, labels) -> row_ce``, where ``row_ce(rows, labels)`` is the fitted
        probe's CE (nats) of each row; called once unplanted and once per strength.
      train: ``(rows [M, F], labels [M])`` the judged training steps.
      test: ``(rows [M', F], labels [M'], episodes [M'])`` the judged test steps and the
        episode of each (the bootstrap's unit; an episode has one class).
      strengths: increasing, in standard deviations of the features along the code.
    """
    x_tr, y_tr = np.asarray(train[0], np.float64), np.asarray(train[1])
    x_te, y_te, ep = np.asarray(test[0], np.float64), np.asarray(test[1]), np.asarray(test[2])
    if len(x_tr) == 0 or len(x_te) == 0:
        raise ValueError("sensitivity: no training or test steps to plant a code into")
    if list(strengths) != sorted(strengths) or min(strengths) <= 0:
        raise ValueError(f"sensitivity: strengths must be positive and increasing, got {strengths}")
    axis = code_axis(covariance(x_tr), seed)
    _, first_row = np.unique(ep, return_index=True)
    base = episode_means(fit(x_tr, y_tr)(x_te, y_te), ep)
    planted = []
    for s in strengths:
        row_ce = fit(plant(x_tr, y_tr, s, axis, num_classes), y_tr)
        planted.append(episode_means(row_ce(plant(x_te, y_te, s, axis, num_classes), y_te), ep))
    return assemble(
        strengths, chance_ce(y_te[first_row], num_classes), base, planted, num_boot, alpha, seed
    )


def assemble(
    strengths: Sequence[float],
    chance: float,
    base: np.ndarray,
    planted: Sequence[np.ndarray],
    num_boot: int = 500,
    alpha: float = 0.05,
    seed: int = 0,
) -> Sensitivity:
    """A ``Sensitivity`` from per-test-episode mean CEs: ``base [N]`` of the unplanted probe
    and ``planted[i] [N]`` at ``strengths[i]`` (the same episodes, in the same order)."""
    n = len(base)
    idx = np.random.default_rng(seed + 1).integers(0, n, (num_boot, n))

    def score(per_episode):
        boots = np.asarray(per_episode, np.float64)[idx].mean(1)
        lo, hi = np.quantile(boots, [0.025, 0.975])
        return float(np.mean(per_episode)), float(lo), float(hi), float((boots < chance).mean())

    base_ce, _, _, base_p = score(base)
    out = {"ce": [], "ce_lo": [], "ce_hi": [], "p_detect": [], "detected": []}
    for per_episode in planted:
        ce, lo, hi, p = score(per_episode)
        for k, v in zip(
            ("ce", "ce_lo", "ce_hi", "p_detect", "detected"),
            (ce, lo, hi, p, bool(p >= 1 - alpha)),
            strict=True,
        ):
            out[k].append(v)
    first = next((i for i, d in enumerate(out["detected"]) if d), None)
    return Sensitivity(
        tuple(float(s) for s in strengths),
        chance,
        **out,
        base_ce=base_ce,
        base_p_detect=base_p,
        mde=None if first is None else chance - out["ce"][first],
        mde_strength=None if first is None else float(strengths[first]),
    )


def offsets(strength: float, axis: np.ndarray, num_classes: int) -> np.ndarray:
    """``[C, F]`` the code's offset of each class: ``strength * a_c * axis``."""
    return strength * class_codes(num_classes)[:, None] * np.asarray(axis, np.float64)[None]


def describe(s: Sensitivity | dict, alpha: float = 0.05) -> str:
    """``"MDE 0.031 nats (code strength 0.2 sd)"``, ``"no planted code detected up to 2
    sd"``, or, when the unplanted probe already beats chance, that (an MDE then says
    nothing: the features hold a code of their own)."""
    d = s.to_json() if isinstance(s, Sensitivity) else s
    if d["base_p_detect"] >= 1 - alpha:
        return f"already below chance without a planted code (CE {d['base_ce']:.3f})"
    if d["mde"] is None:
        return f"no planted code detected up to {max(d['strengths']):g} sd"
    return f"MDE {d['mde']:.3f} nats (code strength {d['mde_strength']:g} sd)"
