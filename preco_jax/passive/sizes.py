"""Sizes of the passive experiment: how much data, model and training each run gets.

A size fixes everything but the seed: the dataset (episodes, length, test split), the PreCo
model (the paper's ``passive`` preset of Table 2 with ``preco`` overrides), its training,
the probes' training and the bootstrap. The model preset names (``passive``, ``active``,
``shadow``, ``tiny``) are the paper's table; these names are run sizes:

  smoke   seconds: the tests' pipeline check (12 episodes of 30 steps)
  small   minutes on a 2-core CPU: 200 episodes, a 32-unit PreCo, K = 4
  medium  under an hour on a 2-core CPU: 900 episodes, the paper's layers at 64 units, K = 10
  paper   the paper's setting (Table 2, passive): 6000 episodes, 128 units, K = 30; a GPU run
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterable
from typing import Any

from preco_jax.config import ConfigError, PreCoConfig, get_preset, parse_overrides


@dataclasses.dataclass(frozen=True)
class PassiveSize:
    """One row of the size table; see the module docstring."""

    num_episodes: int
    episode_length: int
    test_fraction: float
    preco: dict[str, Any]  # overrides of the paper's ``passive`` model preset
    preco_steps: int
    preco_chunk: int  # steps between checkpoints / evaluations (and budget checks)
    probe_hidden: int
    probe_steps: int
    probe_chunk: int
    probe_batch: int
    probe_lr: float
    num_boot: int  # bootstrap resamples of the test episodes
    collect_chunk: int  # episodes per resumable collection chunk
    # Open-loop calibration (``training/calibration.py``): horizons 1..H (clipped to the
    # episode), from every ``calibration_stride``-th start.
    calibration_horizon: int = 100
    calibration_stride: int = 10
    # The PreCo state the diagnostic and the linear probe read (``probes.PROBED_STATES``):
    # the paper's corrected state h^c_t; the others are ablations.
    probe_state: str = "corrected"
    # Grasp-release cycles per episode of the scripted grasp: 3 (a ~42-step no-contact gap
    # between grasps at 200 steps); fewer cycles lengthen the gap, more shorten it.
    grasp_cycles: int = 3
    # The probes' budget rule (``diagnostics/suite.py``): validation every
    # ``probe_eval_every`` steps on ``probe_val_fraction`` of the training episodes, the
    # checkpoint of best validation CE per window; inputs standardised per window.
    probe_eval_every: int = 100
    probe_val_fraction: float = 0.2
    probe_standardise: str = "window"
    # Full-batch descent steps of each linear probe fit (``linear.py``).
    linear_steps: int = 500
    # Episodes the probes are evaluated on: 0 for the test split; else a separate set of
    # that many episodes per seed, collected after the training episodes (the paper's
    # Fig. 4 evaluates on 5000), so the PreCo's training and test split stay the size's.
    eval_episodes: int = 0

    def preco_config(self, scan_unroll: int = 1) -> PreCoConfig:
        """The PreCo model and training config; ``scan_unroll`` changes speed only."""
        return get_preset("passive", **self.preco, scan_unroll=scan_unroll)

    def probe_config(self, scan_unroll: int = 1):
        """The ``probes.ProbeConfig`` shared by the diagnostic and its baselines."""
        from preco_jax.diagnostics.probes import ProbeConfig  # jax and flax: on first use

        return ProbeConfig(
            hidden_size=self.probe_hidden,
            batch_size=self.probe_batch,
            learning_rate=self.probe_lr,
            scan_unroll=scan_unroll,
            state=self.probe_state,
        )

    def probe_settings(self, scan_unroll: int = 1):
        """The ``suite.ProbeSettings`` every probe of the run trains under."""
        from preco_jax.diagnostics.suite import ProbeSettings

        return ProbeSettings(
            self.probe_config(scan_unroll),
            self.probe_steps,
            self.probe_chunk,
            min(self.probe_eval_every, self.probe_steps),
            self.probe_val_fraction,
            self.probe_standardise,
            self.num_boot,
            self.linear_steps,
        )


_SMALL_WIDTHS = dict(
    control_embed_hidden_size=32,
    control_embed_size=16,
    sensor_embed_hidden_size=64,
    sensor_embed_size=32,
    preco_hidden_size=32,
    mean_hidden_size=64,
    likelihood_mixture_hidden_size=32,
    stddev_depth=0,
    stddev_hidden_size=16,
)
_WIDTHS = (
    "control_embed_hidden_size",
    "control_embed_size",
    "sensor_embed_hidden_size",
    "sensor_embed_size",
    "preco_hidden_size",
    "mean_hidden_size",
    "stddev_hidden_size",
    "likelihood_mixture_hidden_size",
)

SIZES: dict[str, PassiveSize] = {
    "smoke": PassiveSize(
        num_episodes=12,
        episode_length=30,
        test_fraction=0.25,
        preco={
            **_SMALL_WIDTHS,
            "num_overshoot_steps": 3,
            "batch_size": 4,
            "remat": False,
            "adam_learning_rate": 3e-3,
            "eval_batch_size": 8,
        },
        preco_steps=3,
        preco_chunk=2,
        probe_hidden=16,
        probe_steps=4,
        probe_chunk=2,
        probe_batch=4,
        probe_lr=1e-3,
        num_boot=50,
        collect_chunk=12,
        calibration_horizon=10,
        probe_eval_every=2,
        linear_steps=50,
    ),
    "small": PassiveSize(
        num_episodes=200,
        episode_length=200,
        test_fraction=0.25,
        preco={
            **_SMALL_WIDTHS,
            "num_overshoot_steps": 4,
            "batch_size": 8,
            "remat": False,
            "adam_learning_rate": 3e-3,
            "eval_batch_size": 50,
        },
        preco_steps=450,
        preco_chunk=150,
        probe_hidden=32,
        probe_steps=600,
        probe_chunk=300,
        probe_batch=16,
        probe_lr=3e-3,
        num_boot=500,
        collect_chunk=200,
    ),
    # Not a paper setting: the paper's layer layout at 64 units, K = 10, sized for a CPU.
    "medium": PassiveSize(
        num_episodes=900,
        episode_length=200,
        test_fraction=1 / 6,
        preco={
            **{k: 64 for k in _WIDTHS},
            "num_overshoot_steps": 10,
            "batch_size": 16,
            "remat": False,
            "adam_learning_rate": 1e-3,
            "eval_batch_size": 50,
        },
        preco_steps=3000,
        preco_chunk=500,
        probe_hidden=64,
        probe_steps=2000,
        probe_chunk=500,
        probe_batch=32,
        probe_lr=1e-3,
        num_boot=500,
        collect_chunk=300,
        probe_eval_every=250,
    ),
    # Paper Table 2, passive: 132 sensors, 13 actions, 128 units, K = 30, lr 2.5e-4.
    "paper": PassiveSize(
        num_episodes=6000,
        episode_length=200,
        test_fraction=1 / 6,
        preco={"batch_size": 16},
        preco_steps=20000,
        preco_chunk=1000,
        probe_hidden=128,
        probe_steps=5000,
        probe_chunk=1000,
        probe_batch=32,
        probe_lr=1e-3,
        num_boot=1000,
        collect_chunk=500,
        probe_eval_every=250,
        eval_episodes=5000,
    ),
}


def get_size(name: str) -> PassiveSize:
    if name not in SIZES:
        raise ConfigError(f"unknown passive size {name!r}; choose one of {', '.join(SIZES)}")
    return SIZES[name]


# PreCo fields a deviation may not change: the environment's shapes, and speed-only
# settings that have their own flag.
_FIXED_PRECO = ("observation_size", "action_size", "scan_unroll")


def parse_deviations(items: Iterable[str]) -> dict[str, Any]:
    """``["num_overshoot_steps=30", "preco_steps=6000"]`` -> ``{field: typed value}``.

    A field is one of ``PassiveSize``'s (data, training lengths, probes) or of the PreCo
    model's (``PreCoConfig``: widths, K, learning rate, ...). ConfigError (one line) for an
    unknown or fixed field, a repeated one, or a value that does not convert."""
    size_fields = [f.name for f in dataclasses.fields(PassiveSize) if f.name != "preco"]
    preco_fields = [f.name for f in dataclasses.fields(PreCoConfig) if f.name not in _FIXED_PRECO]
    out: dict[str, Any] = {}
    for item in items:
        name = item.partition("=")[0].strip()
        if name in size_fields:
            value = parse_overrides([item], PassiveSize)
        elif name in preco_fields:
            value = parse_overrides([item], PreCoConfig)
        elif name in _FIXED_PRECO or name == "preco":
            raise ConfigError(f"deviation {name}: this field cannot be changed by a deviation")
        else:
            close = difflib.get_close_matches(name, size_fields + preco_fields, n=3)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ConfigError(f"deviation {item!r}: not a passive size or PreCo field{hint}")
        if name in out:
            raise ConfigError(f"deviation {name} given twice")
        out.update(value)
    return out


def with_deviations(size: PassiveSize, deviations: dict[str, Any]) -> PassiveSize:
    """``size`` with the fields of ``deviations`` (``parse_deviations``'s output) replaced.
    ConfigError (a ValueError) for a value the size or the PreCo config rejects, ValueError
    for a ``probe_state`` the probes do not know."""
    own = {f.name for f in dataclasses.fields(PassiveSize)}
    preco = {k: v for k, v in deviations.items() if k not in own}
    out = dataclasses.replace(
        size, **{k: v for k, v in deviations.items() if k in own}, preco={**size.preco, **preco}
    )
    for f in dataclasses.fields(PassiveSize):
        v = getattr(out, f.name)
        if (
            isinstance(v, int)
            and not isinstance(v, bool)
            and v < (0 if f.name == "eval_episodes" else 1)
        ):
            raise ConfigError(f"deviation {f.name}: must be >= 1, got {v}")
    if not 0 < out.test_fraction < 1:
        raise ConfigError(f"deviation test_fraction: must lie in (0, 1), got {out.test_fraction}")
    if not out.probe_lr > 0:
        raise ConfigError(f"deviation probe_lr: must be > 0, got {out.probe_lr}")
    out.preco_config()  # the model config's own checks
    try:
        out.probe_settings()
    except ValueError as e:
        raise ConfigError(f"deviation: {e}") from None
    return out


def describe_deviations(size_name: str, deviations: dict[str, Any]) -> list[str]:
    """One phrase per deviation: ``"num_overshoot_steps = 30 (size `medium`: 10)"``."""
    size = get_size(size_name)
    config = dataclasses.asdict(size.preco_config())
    base = {**config, **dataclasses.asdict(size)}
    return [f"{k} = {v} (size `{size_name}`: {base[k]})" for k, v in sorted(deviations.items())]
