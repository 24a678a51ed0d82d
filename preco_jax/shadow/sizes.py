"""Sizes of the turntable orientation experiment: data, model, training, probes, bootstrap.

The model (``preco``) is the paper's ``shadow`` preset (Table 2), changed where a size says
so; the data are the rig's collection of that name (``collection/shadow_data.py``). A run
changes any field with an override (``--config.PATH=VALUE``, ``preco_jax/overrides.py``).

  smoke   the tests' pipeline check: tiny data (6 train, 3 test episodes), a PreCo of
          depth-0 width-8 layers, 2 training steps
  small   200 train, 47 test episodes, the preset as published, 1500 steps
  paper   the paper's setting: 1093 train, 47 test episodes, the preset as published,
          the turntable slipping under a firm grasp as the paper's did
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from preco_jax import overrides
from preco_jax.config import ConfigError, PreCoConfig, expand_preset_changes, get_preset

POLAR_STEP = 40  # the paper's Fig. 10 polar plots: step 40, the first grasp released


@dataclasses.dataclass(frozen=True)
class ShadowSize:
    data: str  # shadow_data.SIZES name
    preco: PreCoConfig  # the paper's ``shadow`` preset, changed where the size says
    preco_steps: int
    preco_chunk: int  # steps between checkpoints / evaluations (and budget checks)
    probe_hidden: int
    probe_steps: int
    probe_chunk: int
    probe_batch: int
    probe_lr: float
    num_boot: int  # bootstrap resamples of the test episodes (>= 20)
    # The turntable may slip under a firm grasp (10-20 degrees, unrecorded: the paper's
    # "extra unrecorded source of error"); ``envs/shadow_turntable.py``.
    slip: bool = False
    # The probes' training length is chosen on validation episodes (whole episodes of the
    # training split, ``probe_val_fraction`` of them), scored every ``probe_eval_every``
    # steps by the mean squared error of (sin, cos) over all steps: the budget rule of the
    # passive probes (``diagnostics/probe_training.py``), so a longer budget cannot overfit.
    probe_val_fraction: float = 0.2
    probe_eval_every: int = 100

    def preco_config(self) -> PreCoConfig:
        return self.preco

    def probe_config(self):
        from preco_jax.diagnostics.probes import ProbeConfig  # jax and flax: on first use

        return ProbeConfig(
            hidden_size=self.probe_hidden, batch_size=self.probe_batch, learning_rate=self.probe_lr
        )


# Smoke only: the preset's layers at depth 0 and width 8, to compile in seconds.
_SMOKE_LAYERS = {
    **{f"{k}_depth": 0 for k in ("sensor_embed", "mean", "stddev", "likelihood_mixture")},
    **{
        f"{k}_size": 8
        for k in (
            "control_embed_hidden",
            "control_embed",
            "sensor_embed_hidden",
            "sensor_embed",
            "preco_hidden",
            "mean_hidden",
            "stddev_hidden",
            "likelihood_mixture_hidden",
        )
    },
}

SIZES: dict[str, ShadowSize] = {
    "smoke": ShadowSize(
        data="tiny",
        preco=get_preset(
            "shadow",
            **_SMOKE_LAYERS,
            num_overshoot_steps=2,
            batch_size=4,
            remat=False,
            eval_batch_size=3,
        ),
        preco_steps=2,
        preco_chunk=2,
        probe_hidden=8,
        probe_steps=2,
        probe_chunk=2,
        probe_batch=2,
        probe_lr=1e-3,
        num_boot=40,
        probe_eval_every=1,
    ),
    "small": ShadowSize(
        data="small",
        preco=get_preset("shadow", batch_size=16, remat=False, eval_batch_size=47),
        preco_steps=1500,
        preco_chunk=500,
        probe_hidden=64,
        probe_steps=1500,
        probe_chunk=500,
        probe_batch=16,
        probe_lr=1e-3,
        num_boot=500,
    ),
    "paper": ShadowSize(
        data="paper",
        preco=get_preset("shadow", batch_size=16, eval_batch_size=47),
        preco_steps=20000,
        preco_chunk=1000,
        probe_hidden=128,
        probe_steps=5000,
        probe_chunk=1000,
        probe_batch=32,
        probe_lr=1e-3,
        num_boot=1000,
        slip=True,
        probe_eval_every=250,
    ),
}


# Fields an override may not change, and why.
FIXED = {
    "preco.observation_size": "the rig's sensors fix it",
    "preco.action_size": "the rig's actuators fix it",
}


def get_size(name: str) -> ShadowSize:
    if name not in SIZES:
        raise ConfigError(f"unknown shadow size {name!r}; choose one of {', '.join(SIZES)}")
    return SIZES[name]


def resolve(name: str, deviations: Mapping[str, Any] | None = None) -> ShadowSize:
    """The size ``name`` with the leaves of ``deviations`` (``{path: value}``) replaced;
    ConfigError naming the field."""
    size = overrides.replace(get_size(name), deviations or {}, FIXED)
    overrides.check_counts(size)
    if size.num_boot < 20:
        raise ConfigError(f"num_boot: must be >= 20, got {size.num_boot}")
    return size


def upgrade_identity(old: dict) -> dict:
    """An ``experiment.json`` written before sizes nested their model: its ``preco`` held
    only the size's changes to the ``shadow`` preset."""
    if "preco" not in old:
        return old
    return {**old, "preco": expand_preset_changes("shadow", old["preco"])}
