"""Does anything the hand senses while fully open still tell the shape it last held?

The passive experiment's headline reads shape at ``open`` steps after a grasp, where no
touch sensor fires; the paper's claim needs a memoryless reader to be near chance there.
This fits a multinomial logistic regression (numpy, features standardised on the open
steps themselves, so tiny offsets count) of the shape class from x_t at open steps after
the first grasp, per sensor group, split by episode, and prints test cross-entropy
(chance ln 3 = 1.10 nats) and accuracy (chance 0.33).

    python -m experiments.collect --num_episodes=120 --out=/tmp/leak/grasp.npz
    python -m experiments.open_phase_leak --data=/tmp/leak/grasp.npz
"""

from __future__ import annotations

import json

import numpy as np
from absl import app, flags

_DATA = flags.DEFINE_string("data", None, "grasp dataset (.npz) with a phase label", required=True)
_TEST = flags.DEFINE_float("test_fraction", 1 / 3, "episodes held out (the last ones)")
_STEPS = flags.DEFINE_integer("steps", 500, "gradient steps", lower_bound=1)
_L2 = flags.DEFINE_float("l2", 1e-3, "weight decay")


def fit_logistic(x, y, x_test, y_test, steps: int, l2: float, lr: float = 0.5):
    """Full-batch gradient descent on softmax regression; returns (test CE, test accuracy)."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    x, x_test = (x - mu) / sd, (x_test - mu) / sd
    k = int(max(y.max(), y_test.max())) + 1
    w, b, onehot = np.zeros((x.shape[1], k)), np.zeros(k), np.eye(k)[y]

    def probs(z):
        z = z - z.max(1, keepdims=True)
        p = np.exp(z)
        return p / p.sum(1, keepdims=True)

    for _ in range(steps):
        g = probs(x @ w + b) - onehot
        w -= lr * (x.T @ g / len(x) + l2 * w)
        b -= lr * g.mean(0)
    p = probs(x_test @ w + b)
    ce = -np.log(p[np.arange(len(y_test)), y_test] + 1e-12).mean()
    return float(ce), float((p.argmax(1) == y_test).mean())


def main(argv):
    del argv
    from preco_jax import data

    ds = data.load(_DATA.value)
    if "phase" not in ds.labels:
        raise SystemExit("--data has no phase label: collect it with --policy=grasp")
    obs, phase, cls = ds.observations, ds.labels["phase"], ds.labels["shape_class"]
    n, t = phase.shape
    n_test = max(1, int(round(n * _TEST.value)))
    if n - n_test < 3:
        raise SystemExit(f"--data has {n} episodes; need at least {n_test + 3}")
    open_ = (phase == 0) & (np.arange(t) >= t // 3)[None]  # after the first grasp cycle
    train = (np.arange(n) < n - n_test)[:, None]
    labels = np.broadcast_to(cls[:, None], phase.shape)
    groups = {}
    for i, name in enumerate(ds.sensor_names):
        groups.setdefault(name.split("_", 1)[0], []).append(i)
    groups["all"] = list(range(obs.shape[-1]))
    a, b = open_ & train, open_ & ~train
    out = {"open_steps_train": int(a.sum()), "open_steps_test": int(b.sum()), "groups": {}}
    print(f"open steps after the first grasp: {a.sum()} train, {b.sum()} test")
    for g, idx in groups.items():
        x = obs[..., idx]
        ce, acc = fit_logistic(x[a], labels[a], x[b], labels[b], _STEPS.value, _L2.value)
        out["groups"][g] = {"dims": len(idx), "test_ce": ce, "test_accuracy": acc}
        print(f"{g:12s} dims {len(idx):3d}  test CE {ce:.3f}  accuracy {acc:.3f}")
    print(json.dumps(out))


if __name__ == "__main__":
    app.run(main)
