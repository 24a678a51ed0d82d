"""Sizes of the passive experiment: how much data, model and training each run gets.

A size fixes everything but the seed: the dataset (episodes, length, test split), the PreCo
model (``preco``: the paper's ``passive`` preset of Table 2, changed where a size says so),
its training, the probes' training and the bootstrap. A run changes any field of a size,
its model's included, with an override (``preco_jax/overrides.py``; the binary's
``--config.PATH=VALUE``): ``preco.num_overshoot_steps=45``, ``preco_steps=6000``. The
report names every changed field as a deviation from the size. The model preset names (``passive``, ``active``,
``shadow``, ``tiny``) are the paper's table; these names are run sizes:

  smoke   seconds: the tests' pipeline check (12 episodes of 30 steps)
  quick   minutes on a 2-core CPU: every stage and every section of the report (README's
          first command) on 60 episodes, a 32-unit PreCo, K = 4; its numbers say nothing
  small   minutes on a 2-core CPU: 200 episodes, a 32-unit PreCo, K = 4
  medium  under an hour on a 2-core CPU: 900 episodes, the paper's layers at 64 units, K = 10
  paper   the paper's setting (Table 2, passive): 6000 episodes, 128 units, K = 30; a GPU run
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from preco_jax import overrides
from preco_jax.config import ConfigError, PreCoConfig, get_preset


@dataclasses.dataclass(frozen=True)
class PassiveSize:
    """One row of the size table; see the module docstring."""

    num_episodes: int
    episode_length: int
    test_fraction: float
    preco: PreCoConfig  # the paper's ``passive`` model preset, changed where the size says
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
    # Steps between the PreCo's test evaluations, a multiple of ``preco_chunk``; 0: at every
    # checkpoint. At ``paper`` one evaluation scores all 200 starts of each test episode,
    # about 200 training steps' work per lane.
    preco_eval_every: int = 0

    def preco_config(self, scan_unroll: int = 1) -> PreCoConfig:
        """The PreCo model and training config; ``scan_unroll`` changes speed only."""
        return dataclasses.replace(self.preco, scan_unroll=scan_unroll)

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

_SMALL = PassiveSize(
    num_episodes=200,
    episode_length=200,
    test_fraction=0.25,
    preco=get_preset(
        "passive",
        **_SMALL_WIDTHS,
        num_overshoot_steps=4,
        batch_size=8,
        remat=False,
        adam_learning_rate=3e-3,
        eval_batch_size=50,
    ),
    preco_steps=450,
    preco_chunk=150,
    probe_hidden=32,
    probe_steps=600,
    probe_chunk=300,
    probe_batch=16,
    probe_lr=3e-3,
    num_boot=500,
    collect_chunk=200,
)

SIZES: dict[str, PassiveSize] = {
    "smoke": PassiveSize(
        num_episodes=12,
        episode_length=30,
        test_fraction=0.25,
        preco=get_preset(
            "passive",
            **_SMALL_WIDTHS,
            num_overshoot_steps=3,
            batch_size=4,
            remat=False,
            adam_learning_rate=3e-3,
            eval_batch_size=8,
        ),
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
    "quick": dataclasses.replace(
        _SMALL,
        num_episodes=60,
        preco=dataclasses.replace(_SMALL.preco, eval_batch_size=15),
        preco_steps=100,
        preco_chunk=100,
        probe_hidden=16,
        probe_steps=100,
        probe_chunk=100,
        num_boot=200,
        collect_chunk=60,
        calibration_horizon=20,
        calibration_stride=20,
        probe_eval_every=50,
        linear_steps=50,
    ),
    "small": _SMALL,
    # Not a paper setting: the paper's layer layout at 64 units, K = 10, sized for a CPU.
    "medium": PassiveSize(
        num_episodes=900,
        episode_length=200,
        test_fraction=1 / 6,
        preco=get_preset(
            "passive",
            **{k: 64 for k in _WIDTHS},
            num_overshoot_steps=10,
            batch_size=16,
            remat=False,
            adam_learning_rate=1e-3,
            eval_batch_size=50,
        ),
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
        preco=get_preset("passive", batch_size=16),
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


# Fields an override may not change, and why.
FIXED = {
    "preco.observation_size": "the hand's sensors fix it",
    "preco.action_size": "the hand's actuators fix it",
    "preco.scan_unroll": "speed only: set it with --scan_unroll",
}


def check(size: PassiveSize) -> PassiveSize:
    """``size`` if its values make a run, else ConfigError (a ValueError) naming the field."""
    # eval_episodes 0: the test split; preco_eval_every 0: at every checkpoint.
    overrides.check_counts(size, zero_allowed=("eval_episodes", "preco_eval_every"))
    if size.preco_eval_every % size.preco_chunk:
        raise ConfigError(
            f"preco_eval_every: must be a multiple of preco_chunk={size.preco_chunk} "
            f"(or 0), got {size.preco_eval_every}"
        )
    if not 0 < size.test_fraction < 1:
        raise ConfigError(f"test_fraction: must lie in (0, 1), got {size.test_fraction}")
    if not size.probe_lr > 0:
        raise ConfigError(f"probe_lr: must be > 0, got {size.probe_lr}")
    try:
        size.probe_settings()
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return size


def resolve(name: str, deviations: Mapping[str, Any]) -> PassiveSize:
    """The size ``name`` with the leaves of ``deviations`` (``{path: value}``, e.g.
    ``{"preco.num_overshoot_steps": 30}``) replaced, checked; ConfigError naming the field."""
    return check(overrides.replace(get_size(name), deviations, FIXED))


def upgrade_deviations(old: Mapping[str, Any]) -> dict[str, Any]:
    """Deviations as workdirs wrote them before sizes nested their model: a PreCo field
    without its ``preco.`` prefix (``overshoot_starts``) gets it."""
    own = {f.name for f in dataclasses.fields(PassiveSize)}
    return {(k if k in own or "." in k else f"preco.{k}"): v for k, v in old.items()}


def describe_deviations(size_name: str, deviations: Mapping[str, Any]) -> list[str]:
    """One phrase per deviation: ``"preco.num_overshoot_steps = 30 (size `medium`: 10)"``."""
    return overrides.describe(get_size(size_name), deviations, f"size `{size_name}`")
