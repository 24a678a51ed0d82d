"""How faint an orientation code a linear reader sees at one step: the turntable's positive
control (``sensitivity.py``'s idea, for an angle instead of a class).

Features ``x [N, F]`` of the N episodes at one step (e.g. step 40 of Fig. 10, the first
grasp released) and each episode's hidden angle ``theta [N]``. The reader is a ridge
regression of ``(sin theta, cos theta)`` on the features standardised on the fitting
episodes, its l2 chosen on a validation split of whole training episodes (``L2_GRID``);
its angle is ``atan2`` of the prediction, its score the median angular error over test
episodes, in degrees.

Planted code: two orthonormal random directions ``u, v`` (seeded) of the whitened feature
space; an episode at angle theta gets ``strength * C^(1/2) (cos theta u + sin theta v)``,
``C`` the features' covariance over the training episodes at that step. So ``strength`` is
the code's radius in standard deviations of the features' own variation along it, and the
code lies where the features vary: step-40 features are strongly correlated (the open
hand's sensors move together), and a code scaled per feature along a random direction
would mostly fall where no episode varies, readable at any strength (BUILD_NOTES,
"Numbers"). The reader is refitted on the planted training episodes and scored on the planted
test episodes. Chance is the median error of the best constant guess (the training angles'
circular mean) on the test episodes (90 degrees for uniform angles). A strength is detected
when the reader's median error is below the guess's on the same bootstrap resample of the
test episodes in at least ``1 - alpha`` of resamples; the minimum detectable effect (``mde_deg``) is
chance minus the median error at the smallest detected strength: a reader that finds
nothing says "no linear code larger than this". The unplanted reader is scored the same way
(``base_*``): detected there, the features hold a code of their own.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from preco_jax.diagnostics.sensitivity import STRENGTHS, covariance, whitened_axes

L2_GRID = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)


def _errors(theta_hat: np.ndarray, theta: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (theta_hat - theta))))


def _ridge(z: np.ndarray, y: np.ndarray, l2: float) -> np.ndarray:
    """``[F + 1, 2]`` weights (bias last) of ridge regression of ``y`` on ``z``."""
    a = np.concatenate([z, np.ones((len(z), 1))], 1)
    reg = l2 * np.eye(a.shape[1])
    reg[-1, -1] = 0.0  # the bias is not decayed
    return np.linalg.solve(a.T @ a + reg, a.T @ y)


def _predict(w: np.ndarray, z: np.ndarray) -> np.ndarray:
    y = np.concatenate([z, np.ones((len(z), 1))], 1) @ w
    return np.arctan2(y[:, 0], y[:, 1])


def fit_reader(x: np.ndarray, theta: np.ndarray, grid=L2_GRID, val_fraction: float = 0.2):
    """The reader of ``theta [N]`` from ``x [N, F]``: ``(predict(x') -> angles, l2)``,
    the l2 of ``grid`` with the lowest median validation error on the last
    ``val_fraction`` of the episodes, refitted on all of them."""
    x, theta = np.asarray(x, np.float64), np.asarray(theta, np.float64)
    if x.ndim != 2 or theta.shape != x.shape[:1]:
        raise ValueError(f"fit_reader: x {x.shape} and theta {theta.shape} must be [N, F], [N]")
    if len(x) < 5:
        raise ValueError(f"fit_reader: {len(x)} episodes; need at least 5")
    mean, scale = x.mean(0), x.std(0)
    scale = np.where(scale < 1e-12, 1.0, scale)
    z, y = (x - mean) / scale, np.stack([np.sin(theta), np.cos(theta)], 1)
    n_val = max(1, int(round(len(x) * val_fraction)))
    fit, val = slice(0, len(x) - n_val), slice(len(x) - n_val, None)
    val_err = {
        l2: float(np.median(_errors(_predict(_ridge(z[fit], y[fit], l2), z[val]), theta[val])))
        for l2 in grid
    }
    best = min(grid, key=lambda v: val_err[v])
    w = _ridge(z, y, best)
    return (lambda x_new: _predict(w, (np.asarray(x_new, np.float64) - mean) / scale)), best


def plant(x: np.ndarray, theta: np.ndarray, strength: float, a, b) -> np.ndarray:
    """``x [N, F]`` plus ``strength * (cos theta a + sin theta b)`` (``a, b [F]``: the code's
    axes, ``code_axes``)."""
    code = np.cos(theta)[:, None] * a[None] + np.sin(theta)[:, None] * b[None]
    return np.asarray(x, np.float64) + strength * code


def code_axes(x: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``C^(1/2) u, C^(1/2) v`` for two orthonormal random directions ``u, v`` (fixed by
    ``seed``) of the span of ``C``, the covariance of ``x [N, F]``
    (``sensitivity.whitened_axes``)."""
    a, b = whitened_axes(covariance(x), 2, seed)
    return a, b


def measure(
    train: tuple[np.ndarray, np.ndarray],
    test: tuple[np.ndarray, np.ndarray],
    strengths: Sequence[float] = STRENGTHS,
    num_boot: int = 500,
    alpha: float = 0.05,
    seed: int = 0,
) -> dict:
    """The positive control (module docstring) of ``train = (x [N, F], theta [N])`` and
    ``test`` (the same for held-out episodes). JSON-ready: ``chance_deg``; per strength
    ``error_deg`` (median), ``error_lo``, ``error_hi`` (95% bootstrap band), ``p_detect``,
    ``detected``; ``base_*`` of the unplanted reader with its ``l2``; ``mde_deg`` and
    ``mde_strength`` (None when no strength is detected)."""
    (x_tr, th_tr), (x_te, th_te) = train, test
    th_tr, th_te = np.asarray(th_tr, np.float64), np.asarray(th_te, np.float64)
    if list(strengths) != sorted(strengths) or min(strengths) <= 0:
        raise ValueError(f"measure: strengths must be positive and increasing, got {strengths}")
    a, b = code_axes(x_tr, seed)
    guess = np.angle(np.exp(1j * th_tr).mean())
    guess_err = np.rad2deg(_errors(guess, th_te))
    chance = float(np.median(guess_err))
    idx = np.random.default_rng(seed + 1).integers(0, len(th_te), (num_boot, len(th_te)))
    guess_boots = np.median(guess_err[idx], axis=1)  # paired: the same resamples

    def score(x_fit, x_eval):
        predict, l2 = fit_reader(x_fit, th_tr)
        err = np.rad2deg(_errors(predict(x_eval), th_te))
        boots = np.median(err[idx], axis=1)
        lo, hi = np.quantile(boots, [0.025, 0.975])
        p = float((boots < guess_boots).mean())
        return float(np.median(err)), float(lo), float(hi), p, l2

    base = score(x_tr, x_te)
    out = {
        "strengths": list(strengths),
        "chance_deg": chance,
        "num_test": len(th_te),
        "base_error_deg": base[0],
        "base_error_lo": base[1],
        "base_error_hi": base[2],
        "base_p_detect": base[3],
        "base_l2": base[4],
        **{k: [] for k in ("error_deg", "error_lo", "error_hi", "p_detect", "detected")},
    }
    for s in strengths:
        err, lo, hi, p, _ = score(plant(x_tr, th_tr, s, a, b), plant(x_te, th_te, s, a, b))
        keys = ("error_deg", "error_lo", "error_hi", "p_detect")
        for k, val in zip(keys, (err, lo, hi, p), strict=True):
            out[k].append(val)
        out["detected"].append(p >= 1 - alpha)
    first = next((i for i, d in enumerate(out["detected"]) if d), None)
    out["mde_strength"] = None if first is None else float(strengths[first])
    out["mde_deg"] = None if first is None else chance - out["error_deg"][first]
    return out
