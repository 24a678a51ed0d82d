"""Linear probes in numpy: how much of a class label a linear reader finds in some features.

A multinomial logistic regression (softmax regression) fitted by full-batch gradient
descent on features standardised with the mean and standard deviation of the steps it is
fitted on, so that offsets far below a sensor's usual range still count. Small and exact
enough to answer "is there a linear trace of the label here at all?"; the learned probes
of ``diagnostics.probes`` answer how much a trained reader gets.

``open_phase_leak`` applies it to the passive experiment's premise: while the hand is
fully open no touch sensor fires, so a memoryless reader of x_t should be near chance
(ln 3 = 1.10 nats, accuracy 1/3 for three balanced shapes) at open steps after a grasp.

``masked_probe`` fits and scores a probe on masked steps of frozen features ``[N, T, F]``
only (e.g. the rest window of ``diagnostics.windows``), standardised with the statistics
of the masked training steps, beside the same probe standardised over all steps; and
``passive_linear_probe`` applies it to the passive run's PreCo states h^c_t and raw
sensors x_t.

The gradient descent itself is one compiled JAX program (``_descent``: float32, matmuls at
the highest precision, every l2 of a grid as one batch), so that it runs on the
accelerator when there is one and on every CPU core otherwise: in float64 numpy on one
thread a run's linear probes cost more than its PreCo training. Standardisation and
scoring stay float64 numpy. Rows and columns are padded to a few bucket sizes (zero rows
and zero columns leave the fit unchanged) so that the many feature sets of a run share
compiled programs. JAX is imported when a fit first runs.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from preco_jax.data import NUM_SHAPE_CLASSES, Dataset, DatasetError
from preco_jax.diagnostics import sensitivity
from preco_jax.diagnostics.windows import WINDOWS, window_masks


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
    mean: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> LinearProbe:
    """Softmax regression of ``y`` [M] (ints in 0..num_classes-1) on ``x`` [M, D].

    ``steps`` full-batch gradient steps on the mean cross-entropy plus ``l2/2 |W|^2`` (the
    bias is not decayed), from zero weights; deterministic. Features are standardised with
    ``x``'s own mean and std, or with ``mean`` and ``scale`` [D] when given (e.g. the
    statistics of a larger set than the one fitted). A constant feature (scale 0) stays at
    zero after standardisation instead of dividing by zero.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y)
    if x.ndim != 2 or y.shape != x.shape[:1]:
        raise ValueError(f"fit_logistic: x must be [M, D] and y [M], got {x.shape} and {y.shape}")
    if len(y) == 0:
        raise ValueError("fit_logistic: no examples to fit")
    if not np.issubdtype(y.dtype, np.integer) or y.min() < 0 or y.max() >= num_classes:
        raise ValueError(f"fit_logistic: y must hold integers in 0..{num_classes - 1}")
    if (mean is None) != (scale is None):
        raise ValueError("fit_logistic: pass both mean and scale, or neither")
    if mean is None:
        mean, scale = x.mean(0), x.std(0) + 1e-6
    else:
        mean, scale = np.asarray(mean, np.float64), np.asarray(scale, np.float64) + 1e-6
        if mean.shape != x.shape[1:] or scale.shape != x.shape[1:]:
            raise ValueError(
                f"fit_logistic: mean {mean.shape} and scale {scale.shape} must be "
                f"[D] = {x.shape[1:]}"
            )
    z = (x - mean) / scale
    w, b = _fit_standardised(z, y, num_classes, steps, (float(l2),), learning_rate)
    return LinearProbe(mean, scale, w[0], b[0])


def _held_ce_per_l2(
    x: np.ndarray,
    y: np.ndarray,
    x_held: np.ndarray,
    y_held: np.ndarray,
    num_classes: int,
    steps: int,
    l2s: tuple[float, ...],
    learning_rate: float = 0.5,
    mean: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> np.ndarray:
    """``fit_logistic`` of ``x`` [M, D], ``y`` at every l2 of ``l2s`` [L] at once, each scored on
    ``x_held``, ``y_held``: the summed held-out CE ``[L]`` (``evaluate``'s CE times the held
    rows). The same fits as L calls, as one batch of ``_descent`` (they share their rows
    and standardisation)."""
    x = np.asarray(x, np.float64)
    if mean is None:
        mean, scale = x.mean(0), x.std(0) + 1e-6
    else:
        mean, scale = np.asarray(mean, np.float64), np.asarray(scale, np.float64) + 1e-6
    z, z_held = (x - mean) / scale, (np.asarray(x_held, np.float64) - mean) / scale
    w, b = _fit_standardised(z, y, num_classes, steps, l2s, learning_rate)  # [L, D, C], [L, C]
    logits = np.einsum("md,ldc->lmc", z_held, w) + b[:, None]
    p = _softmax(logits)[:, np.arange(len(y_held)), np.asarray(y_held)]  # [L, M_held]
    return -np.log(p + 1e-12).sum(1)


def _bucket(n: int, small: int, step: int) -> int:
    """``n`` rounded up: to a power of two (at least ``small``) below ``step``, else to a
    multiple of ``step``; so that few shapes compile."""
    if n <= step:
        return max(small, 1 << max(n - 1, 0).bit_length())
    return -(-n // step) * step


def _fit_standardised(z, y, num_classes, steps, l2s, learning_rate):
    """``_descent`` on standardised rows ``z`` [M, D], classes ``y`` [M], at every l2 of
    ``l2s`` [L]: float64 ``(weights [L, D, C], bias [L, C])``."""
    m, d = z.shape
    rows, cols = _bucket(m, 64, 4096), _bucket(d, 8, 32)
    zp = np.zeros((rows, cols), np.float32)
    zp[:m, :d] = z
    onehot = np.zeros((rows, num_classes), np.float32)
    onehot[np.arange(m), np.asarray(y)] = 1.0
    valid = np.zeros(rows, np.float32)
    valid[:m] = 1.0
    w, b = _descent(int(steps))(
        zp, onehot, valid, np.float32(m), np.asarray(l2s, np.float32), np.float32(learning_rate)
    )
    return np.asarray(w, np.float64)[:, :d], np.asarray(b, np.float64)


@functools.cache
def _descent(steps: int):
    """The compiled fit: ``steps`` full-batch gradient steps on the mean cross-entropy plus
    ``l2/2 |W|^2`` from zero weights, the decay taken implicitly (proximal) so that any l2
    is stable. Padded rows (``valid`` 0) carry no gradient; zero columns keep zero weights.
    ``(z [M, D], onehot [M, C], valid [M], count, l2 [L], lr) -> (w [L, D, C], b [L, C])``."""
    import jax
    import jax.numpy as jnp

    dot = functools.partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)

    def fit(z, onehot, valid, count, l2s, lr):
        def one(l2):
            def step(wb, _):
                w, b = wb
                g = (jax.nn.softmax(dot(z, w) + b) - onehot) * valid[:, None]
                w = (w - lr * dot(z.T, g) / count) / (1.0 + lr * l2)
                return (w, b - lr * g.sum(0) / count), None

            init = (jnp.zeros((z.shape[1], onehot.shape[1])), jnp.zeros(onehot.shape[1]))
            return jax.lax.scan(step, init, None, length=steps)[0]

        return jax.vmap(one)(l2s)

    return jax.jit(fit)


def predict_proba(probe: LinearProbe, x: np.ndarray) -> np.ndarray:
    """Class probabilities [M, C] of ``x`` [M, D]."""
    z = (np.asarray(x, np.float64) - probe.mean) / probe.scale
    return _softmax(z @ probe.weights + probe.bias)


def evaluate(probe: LinearProbe, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(mean cross-entropy in nats, accuracy) of ``probe`` on ``x`` [M, D], ``y`` [M]."""
    p = predict_proba(probe, x)
    ce = -np.log(p[np.arange(len(y)), y] + 1e-12).mean()
    return float(ce), float((p.argmax(-1) == y).mean())


def linear_fitter(num_classes: int, l2: float, steps: int = 500):
    """``sensitivity.measure``'s fitter for ``fit_logistic`` at a fixed ``l2``,
    standardised on the rows it fits (as the linear probe of the report is)."""

    def fit(rows, labels):
        probe = fit_logistic(rows, np.asarray(labels, np.int64), num_classes, steps, l2)

        def row_ce(x, y):
            p = predict_proba(probe, x)
            return -np.log(p[np.arange(len(y)), np.asarray(y)] + 1e-12)

        return row_ce

    return fit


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
        raise DatasetError(
            "dataset has no 'phase' label: collect it with experiments.collect --config=grasp"
        )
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


# ---------------------------------------------------------------------------- masked steps


class MaskedSteps(NamedTuple):
    """The steps of one split that a probe fits or scores, and that split's all-step spread.

    rows [M, F] the features at the masked steps; labels [M] their episode's class;
    all_mean, all_std [F]: the features' mean and std over every step of the split;
    episodes [M]: the episode (index into the split) each row comes from.
    """

    rows: np.ndarray
    labels: np.ndarray
    all_mean: np.ndarray
    all_std: np.ndarray
    episodes: np.ndarray


def masked_steps(features, classes: np.ndarray, mask: np.ndarray, batch: int = 256) -> MaskedSteps:
    """Gathers the masked steps of ``features``, a batch of episodes at a time.

    Args:
      features: ``[N, T, F]`` array, or a function ``(start, stop) -> [stop - start, T, F]``
        of episode ranges (so that features computed on the fly, e.g. PreCo states, never
        sit in memory for all N episodes at once).
      classes: ``[N]`` class of each episode; mask: ``[N, T]`` bool, the steps to keep.
    """
    mask, classes = np.asarray(mask, bool), np.asarray(classes)
    n = mask.shape[0]
    if mask.ndim != 2 or classes.shape != (n,):
        raise ValueError(
            f"masked_steps: mask {mask.shape} and classes {classes.shape} must be [N, T] and [N]"
        )
    get = features if callable(features) else (lambda a, b: features[a:b])
    rows, labels, episodes, total, total_sq, count = [], [], [], 0.0, 0.0, 0
    for a in range(0, n, batch):
        b = min(a + batch, n)
        f = np.asarray(get(a, b), np.float64)
        if f.ndim != 3 or f.shape[:2] != mask[a:b].shape:
            raise ValueError(
                f"masked_steps: features of episodes {a}..{b - 1} are {f.shape}, "
                f"mask {mask[a:b].shape}"
            )
        rows.append(f[mask[a:b]])
        labels.append(np.broadcast_to(classes[a:b, None], mask[a:b].shape)[mask[a:b]])
        episodes.append(np.broadcast_to(np.arange(a, b)[:, None], mask[a:b].shape)[mask[a:b]])
        flat = f.reshape(-1, f.shape[-1])
        total, total_sq, count = total + flat.sum(0), total_sq + (flat**2).sum(0), count + len(flat)
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean**2, 0.0))
    return MaskedSteps(
        np.concatenate(rows), np.concatenate(labels), mean, std, np.concatenate(episodes)
    )


# Candidate l2 strengths; ``choose_l2`` picks one by cross-validation over episodes. A
# fixed small l2 lets the probe fit episode identity in the rest steps of few episodes and
# score far above chance on new ones (overconfident), which says nothing about memory.
# Up to 1000: at rest the sensors vary by ~1e-3 of their all-step spread, and standardised
# on the rest steps alone their noise needs that much decay before it stops being fitted.
L2_GRID = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)
_CV_ROWS = 10_000  # rows the choice of l2 is made on (21 fits per feature set)


def choose_l2(
    x: np.ndarray,
    y: np.ndarray,
    episodes: np.ndarray,
    num_classes: int,
    grid=L2_GRID,
    steps: int = 500,
    folds: int = 3,
    seed: int = 0,
    mean=None,
    scale=None,
) -> tuple[float, dict[str, float]]:
    """The l2 of ``grid`` with the lowest cross-validated CE, folds made of whole episodes
    (steps of one episode are near copies: a row-wise split would reward memorising them).

    Args:
      x [M, F], y [M], episodes [M]: training rows, their classes and episode ids.
      mean, scale: fixed standardisation (``fit_logistic``), or None for each fold's own.
    Returns:
      ``(l2, {str(l2): mean held-out CE})``; with one candidate or fewer than ``folds``
      episodes, that (first) candidate and an empty dict.
    """
    grid = tuple(float(v) for v in grid)
    fold = _episode_folds(episodes, folds, seed)
    if len(grid) == 1 or fold is None:
        return grid[0], {}
    return _cross_validate(x, y, fold, folds, num_classes, grid, steps, mean, scale)


def _episode_folds(episodes: np.ndarray, folds: int, seed: int) -> np.ndarray | None:
    """The fold [M] of each row, whole episodes per fold (seeded); None with fewer
    episodes than folds."""
    ids = np.unique(episodes)
    if len(ids) < folds:
        return None
    fold_of = dict(
        zip(np.random.default_rng(seed).permutation(ids), np.arange(len(ids)) % folds, strict=True)
    )
    return np.vectorize(fold_of.get)(episodes)


def _cross_validate(x, y, fold, folds, num_classes, grid, steps, mean=None, scale=None):
    """``choose_l2``'s cross-validation, every l2 of ``grid`` fitted as one batch per fold
    (``_held_ce_per_l2``). Returns ``(l2, {str(l2): mean held-out CE})``."""
    x, y = np.asarray(x, np.float64), np.asarray(y)
    held = sum(
        _held_ce_per_l2(
            x[fold != f],
            y[fold != f],
            x[fold == f],
            y[fold == f],
            num_classes,
            steps,
            grid,
            mean=mean,
            scale=scale,
        )
        for f in range(folds)
    )
    cv = {str(l2): float(h / len(x)) for l2, h in zip(grid, held, strict=True)}
    return min(grid, key=lambda v: cv[str(v)]), cv


def masked_probe_from_steps(
    train: MaskedSteps,
    test: MaskedSteps,
    num_classes: int,
    steps: int = 500,
    l2: float | tuple[float, ...] = 1e-3,
    max_rows: int = 50_000,
    seed: int = 0,
    sensitivity_rows: int | None = None,
) -> dict:
    """``masked_probe`` from gathered steps (``masked_steps``) of the two splits; a tuple
    ``l2`` is chosen from by ``choose_l2`` on the training steps, for each standardisation.

    ``sensitivity_rows``: also the probe's positive control (``sensitivity.measure``, the
    chosen l2, standardised on the masked steps), fitted on at most that many training
    rows, as ``sensitivity``; None: not measured."""
    if len(train.rows) == 0 or len(test.rows) == 0:
        raise ValueError(
            f"masked probe: {len(train.rows)} training and {len(test.rows)} test "
            "steps in the mask; need both"
        )
    x, y, ep = train.rows, np.asarray(train.labels, np.int64), train.episodes
    if len(x) > max_rows:  # full-batch descent costs M x F per step: fit a fixed subsample
        keep = np.sort(np.random.default_rng(seed).choice(len(x), max_rows, replace=False))
        x, y, ep = x[keep], y[keep], ep[keep]
    y_test = np.asarray(test.labels, np.int64)
    grid = l2 if isinstance(l2, tuple) else (l2,)
    _, first_row = np.unique(test.episodes, return_index=True)
    out = {
        "dims": int(x.shape[1]),
        "train_steps": int(len(train.rows)),
        "fit_steps": int(len(x)),
        "test_steps": int(len(test.rows)),
        "chance": {
            "ce": float(np.log(num_classes)),
            "accuracy": 1.0 / num_classes,
            "test_split_ce": sensitivity.chance_ce(y_test[first_row], num_classes),
        },
    }
    cv_rows = np.sort(np.random.default_rng(seed + 1).permutation(len(x))[:_CV_ROWS])
    for suffix, stats in (("", {}), ("_all_std", {"mean": train.all_mean, "scale": train.all_std})):
        best, cv = choose_l2(
            x[cv_rows], y[cv_rows], ep[cv_rows], num_classes, grid, steps, seed=seed, **stats
        )
        probe = fit_logistic(x, y, num_classes, steps, best, **stats)
        out[f"ce{suffix}"], out[f"accuracy{suffix}"] = evaluate(probe, test.rows, y_test)
        row_ce = -np.log(
            np.maximum(predict_proba(probe, test.rows)[np.arange(len(y_test)), y_test], 1e-12)
        )
        out[f"median_episode_ce{suffix}"] = float(
            np.median(sensitivity.episode_means(row_ce, test.episodes))
        )
        out[f"l2{suffix}"], out[f"cv_ce{suffix}"] = best, cv
        if suffix == "" and sensitivity_rows:
            sub = np.sort(np.random.default_rng(seed + 2).permutation(len(x))[:sensitivity_rows])
            out["sensitivity"] = sensitivity.measure(
                linear_fitter(num_classes, best, steps),
                (x[sub], y[sub]),
                (test.rows, y_test, test.episodes),
                num_classes,
                seed=seed,
            ).to_json()
    return out


def best_group(
    train: MaskedSteps,
    groups: dict[str, list[int]],
    num_classes: int,
    steps: int = 500,
    grid=L2_GRID,
    seed: int = 0,
) -> tuple[str, dict[str, float]]:
    """The feature group (``{name: column indices}``) whose probe has the lowest
    cross-validated CE on the training steps (each at its own best l2, folds of whole
    episodes): chosen on the training split, so the test split still scores it fairly.
    Returns ``(name, {name: CV CE})``."""
    x, y, ep = train.rows, np.asarray(train.labels, np.int64), train.episodes
    rows = np.sort(np.random.default_rng(seed + 1).permutation(len(x))[:_CV_ROWS])
    fold = _episode_folds(ep[rows], 3, seed)
    grid = tuple(float(v) for v in grid)
    if fold is None or len(grid) == 1:
        cv = {name: float("nan") for name in groups}
    else:
        cv = {}  # a batch per group, on its own columns only
        xr, yr = x[rows], y[rows]
        for name, idx in groups.items():
            best, c = _cross_validate(xr[:, idx], yr, fold, 3, num_classes, grid, steps)
            cv[name] = c[str(best)]
    return min(cv, key=lambda g: (np.isnan(cv[g]), cv[g])), cv


# Leading principal components the PreCo-state reader may keep (chosen by cross-validation).
PCA_DIMS = (2, 4, 8, 16, 32)


def principal_steps(
    train: MaskedSteps, test: MaskedSteps, dims: int
) -> tuple[MaskedSteps, MaskedSteps]:
    """Both splits' rows projected on the first ``dims`` principal components of the
    training rows (standardised on them): a faint code spread over many state units is
    gathered into few features, where 256 raw ones would need a decay that hides it.
    The projections' all-step statistics are the training rows' own (both of
    ``masked_probe_from_steps``'s standardisations are then the window's)."""
    mean, scale = train.rows.mean(0), train.rows.std(0)
    scale = np.where(scale < 1e-12, 1.0, scale)
    _, _, vt = np.linalg.svd((train.rows - mean) / scale, full_matrices=False)
    comps = vt[: min(dims, vt.shape[0])].T  # [F, K]

    def project(s: MaskedSteps) -> np.ndarray:
        return ((s.rows - mean) / scale) @ comps

    p_train, p_test = project(train), project(test)
    m, sd = p_train.mean(0), p_train.std(0)
    return (
        MaskedSteps(p_train, train.labels, m, sd, train.episodes),
        MaskedSteps(p_test, test.labels, m, sd, test.episodes),
    )


def select_columns(steps: MaskedSteps, idx: list[int]) -> MaskedSteps:
    """``steps`` with the feature columns ``idx`` only (a feature group)."""
    return MaskedSteps(
        steps.rows[:, idx], steps.labels, steps.all_mean[idx], steps.all_std[idx], steps.episodes
    )


def masked_probe(
    train_features: np.ndarray,
    train_classes: np.ndarray,
    train_mask: np.ndarray,
    test_features: np.ndarray,
    test_classes: np.ndarray,
    test_mask: np.ndarray,
    num_classes: int,
    steps: int = 500,
    l2: float = 1e-3,
    max_rows: int = 50_000,
) -> dict:
    """A linear probe of the episode class fitted and scored on masked steps only.

    Multinomial logistic regression (``fit_logistic``) on the training split's masked
    steps, its features standardised with the mean and std of those steps only, so that a
    code with little variance there (a memory of the grasp at rest, while the features
    swing widely elsewhere) is not lost to the spread of other steps. For contrast, the
    same probe with the mean and std of all training steps (``*_all_std``). At most
    ``max_rows`` training steps (a fixed random subset) are fitted.

    Args:
      train_features, test_features: ``[N, T, F]`` frozen features of each split.
      train_classes, test_classes: ``[N]`` class of each episode, in 0..num_classes-1.
      train_mask, test_mask: ``[N, T]`` bool, the steps to fit and to score (e.g. the rest
        window of ``windows.window_masks``).
    Returns:
      ``ce`` (nats) and ``accuracy`` on the test split's masked steps; ``ce_all_std``,
      ``accuracy_all_std`` of the all-step-standardised probe; ``chance`` (``ce`` ln C and
      ``accuracy`` 1/C); ``dims`` F; ``train_steps``, ``fit_steps``, ``test_steps``.
    """
    train = masked_steps(train_features, train_classes, train_mask)
    test = masked_steps(test_features, test_classes, test_mask)
    return masked_probe_from_steps(train, test, num_classes, steps, l2, max_rows)


def _window_mask(ds: Dataset, window: str) -> np.ndarray:
    phase = np.asarray(ds.labels["phase"])
    return np.ones(phase.shape, bool) if window == "all" else window_masks(phase)[window]


def passive_linear_probe(
    preco,
    preco_params,
    train_ds: Dataset,
    test_ds: Dataset,
    window: str = "rest",
    steps: int = 500,
    l2: float | tuple[float, ...] = L2_GRID,
    batch_episodes: int = 256,
    max_rows: int = 50_000,
    state: str = "corrected",
    sensitivity_rows: int | None = 20_000,
) -> dict:
    """``masked_probe`` of the shape class at the steps of ``window`` (``windows.WINDOWS``,
    or ``"all"`` steps)
    from the frozen PreCo corrector states h^c_t (``preco.filter``; ``state`` may pick
    another part, ``probes.PROBED_STATES``) and, as the memoryless comparison, from the raw
    sensors x_t.

    Args:
      preco: the ``PreCo`` of the run; preco_params: its trained params.
      train_ds, test_ds: the seed's splits, with ``shape_class`` [N] and ``phase`` [N, T].
      l2: the strength, or candidates to choose from by cross-validation (``choose_l2``).
      batch_episodes: episodes filtered per call (memory, not results).
      sensitivity_rows: training rows of each positive-control fit
        (``diagnostics.sensitivity``: a code planted into the same features and steps);
        None skips it.
    Returns:
      JSON-able, ``{"skipped": why}`` when a split has no step in the window (episodes
      too short to reach rest after a grasp, as at the smoke size); else ``window``; ``num_classes``; ``chance``; ``train_steps``, ``test_steps``;
      ``features[name]`` for ``preco_state``, ``sensors`` (all of them) and
      ``sensor_group`` (the sensor group, ``sensor_groups``, whose reader cross-validates
      best on the training split: a faint code in a few sensors is lost among 132) and
      ``preco_state_pca`` (the leading principal components of the states at the window,
      as many, ``PCA_DIMS``, as cross-validate best: ``principal_steps``):
      ``masked_probe``'s ``dims``, ``ce``, ``accuracy``, ``ce_all_std``,
      ``accuracy_all_std``, ``median_episode_ce`` (the median over test episodes of each
      episode's mean CE, as the learned probes' headline), the chosen ``l2``, ``l2_all_std``
      and ``sensitivity``
      (``Sensitivity.to_json``); ``sensor_group`` and ``preco_state_pca`` also name their
      ``group`` (``pc<k>``: k components) and every candidate's ``group_cv_ce``.
    """
    import jax.numpy as jnp

    from preco_jax.diagnostics.probes import batched_filter, select_state

    if window not in (*WINDOWS, "all"):
        raise ValueError(
            f"passive_linear_probe: window {window!r} is not one of {WINDOWS} or 'all'"
        )
    for ds in (train_ds, test_ds):
        if "phase" not in ds.labels:
            raise DatasetError(
                "dataset has no 'phase' label: collect it with experiments.collect --config=grasp"
            )
    have = [int(_window_mask(ds, window).sum()) for ds in (train_ds, test_ds)]
    if min(have) == 0:
        return {"skipped": f"{have[0]} training and {have[1]} test steps in the {window} window"}
    num_classes = NUM_SHAPE_CLASSES
    filt = batched_filter(preco)

    def states(ds):
        def get(a, b):
            h_c, h_p = filt(
                preco_params, jnp.asarray(ds.observations[a:b]), jnp.asarray(ds.actions[a:b])
            )
            return np.asarray(select_state(h_c, h_p, state))

        return get

    keys = (
        "dims",
        "ce",
        "accuracy",
        "ce_all_std",
        "accuracy_all_std",
        "l2",
        "l2_all_std",
        "sensitivity",
        "median_episode_ce",
    )

    def group_reader(split, groups):
        """The reader of the column group chosen on the training split, and the choice."""
        group, cv = best_group(
            split[0], groups, num_classes, steps, l2 if isinstance(l2, tuple) else (l2,)
        )
        r = masked_probe_from_steps(
            *(select_columns(sp, groups[group]) for sp in split),
            num_classes,
            steps,
            l2,
            max_rows,
            sensitivity_rows=sensitivity_rows,
        )
        return {**{k: r[k] for k in keys if k in r}, "group": group, "group_cv_ce": cv}

    out = {
        "window": window,
        "num_classes": num_classes,
        "chance": {"ce": float(np.log(num_classes)), "accuracy": 1.0 / num_classes},
        "features": {},
    }
    feats = {"preco_state": states, "sensors": lambda ds: ds.observations}
    for name, feat in feats.items():
        split = [
            masked_steps(
                feat(ds), ds.labels["shape_class"], _window_mask(ds, window), batch_episodes
            )
            for ds in (train_ds, test_ds)
        ]
        r = masked_probe_from_steps(
            *split, num_classes, steps, l2, max_rows, sensitivity_rows=sensitivity_rows
        )
        out["train_steps"], out["test_steps"] = r["train_steps"], r["test_steps"]
        out["chance"] = r["chance"]
        out["features"][name] = {k: r[k] for k in keys if k in r}
        if name == "preco_state":
            pcs = principal_steps(*split, max(PCA_DIMS))
            dims = {f"pc{k}": list(range(k)) for k in PCA_DIMS if k <= pcs[0].rows.shape[1]}
            out["features"]["preco_state_pca"] = group_reader(pcs, dims)
        if name == "sensors":
            groups = {g: i for g, i in sensor_groups(train_ds.sensor_names).items() if g != "all"}
            out["features"]["sensor_group"] = group_reader(split, groups)
    return out
