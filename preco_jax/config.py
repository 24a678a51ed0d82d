"""PreCo model and training configuration, with the presets of the paper's Appendix D.

The model fields carry the exact names of the paper's hyperparameter table (Table 2,
"Hyperparameters for various dynamics models"). MLP sizes follow the Fig. 11 caption: an
MLP of depth ``d`` and hidden size ``k`` has ``d`` hidden layers of size ``k`` followed by
its output layer, so depth 0 is a single linear transform (followed by an activation for
the embeddings). ``observation_size`` and ``action_size`` fix the input and output shapes.

Presets: ``passive`` and ``active`` (the simulated MPL hand: 132 sensors, 13 actuators),
``shadow`` (the real Shadow hand: 24 joint angles + 20 efforts + 5 fingertip pressures = 49
sensors, 20 position targets; the paper does not state the sensor vector's size, this is
our reading of its Section 6.2), and ``tiny`` (tests and the synthetic dataset: 5 sensors,
2 actions, small layers).

Overrides. A binary changes single fields with ``--config.FIELD=VALUE`` (repeatable), in
the one override language of every configuration (``preco_jax/overrides.py``). The configs
stay frozen dataclasses: hashable, so a config is static under ``jax.jit`` and two equal
configs are one compiled program.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from preco_jax.overrides import ConfigError

_ACTIVATIONS = ("relu", "elu", "tanh", "gelu", "swish")


# Fields that change how fast a run goes, never what it computes: resuming a run under other
# values of these is allowed (train.py leaves them out of the run's identity).
EXECUTION_FIELDS = ("scan_unroll",)


@dataclasses.dataclass(frozen=True)
class PreCoConfig:
    """Static, hashable configuration of the PreCo model and its training.

    Model fields (paper table names), then shapes, then training fields.
    """

    # Paper Table 2.
    control_embed_depth: int = 1
    control_embed_hidden_size: int = 128
    control_embed_size: int = 128
    sensor_embed_depth: int = 1
    sensor_embed_hidden_size: int = 128
    sensor_embed_size: int = 128
    preco_hidden_size: int = 128
    mean_depth: int = 1
    mean_hidden_size: int = 128
    stddev_depth: int = 1
    stddev_hidden_size: int = 128
    likelihood_mixture_depth: int = 1
    likelihood_mixture_hidden_size: int = 128
    likelihood_num_components: int = 2
    adam_learning_rate: float = 0.00025
    num_overshoot_steps: int = 30
    # Shapes and model details the paper leaves open.
    observation_size: int = 132
    action_size: int = 13
    min_stddev: float = 1e-3  # floor on mixture stddevs, in normalised (unit-variance) units
    activation: str = "relu"
    # Training.
    batch_size: int = 16
    grad_clip_norm: float | None = 10.0  # global-norm clip; None disables
    remat: bool = True  # jax.checkpoint each overshoot step (bounds memory by T*K*S)
    # Time steps per iteration of the PreCo scans (filter, rollout, overshoot). Speed only:
    # the math is the same, so it is not part of a run's identity (EXECUTION_FIELDS). On a
    # GPU each scan iteration pays a fixed launch and loop cost that unrolling amortises.
    scan_unroll: int = 1
    eval_batch_size: int = 64
    # Overshooting starts drawn per episode for the loss; None = every start (the paper's
    # loss). A deviation for small CPU budgets: the loss stays an unbiased estimate of the
    # paper's (model/overshoot.py), but it changes what a step computes, so it is part of a
    # run's identity.
    overshoot_starts: int | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_depth") and (not isinstance(v, int) or v < 0):
                raise ConfigError(f"{f.name} must be an int >= 0, got {v!r}")
            if f.name.endswith("_size") and (not isinstance(v, int) or v < 1):
                raise ConfigError(f"{f.name} must be an int >= 1, got {v!r}")
        if self.likelihood_num_components < 1:
            raise ConfigError("likelihood_num_components must be >= 1")
        if not isinstance(self.scan_unroll, int) or self.scan_unroll < 1:
            raise ConfigError(f"scan_unroll must be an int >= 1, got {self.scan_unroll!r}")
        if self.num_overshoot_steps < 1:
            raise ConfigError("num_overshoot_steps must be >= 1")
        m = self.overshoot_starts
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ConfigError(f"overshoot_starts must be None or an int >= 1, got {m!r}")
        if not self.adam_learning_rate > 0:
            raise ConfigError(f"adam_learning_rate must be > 0, got {self.adam_learning_rate}")
        if not self.min_stddev > 0:
            raise ConfigError(f"min_stddev must be > 0, got {self.min_stddev}")
        if self.activation not in _ACTIVATIONS:
            raise ConfigError(f"activation must be one of {_ACTIVATIONS}, got {self.activation!r}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ConfigError(f"grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}")

    @property
    def state_size(self) -> int:
        """S: size of the flat hidden state (LSTM cell and output concatenated)."""
        return 2 * self.preco_hidden_size

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PreCoConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config field(s): {', '.join(unknown)}")
        return cls(**d)


_PAPER = {
    "passive": dict(
        control_embed_depth=1,
        control_embed_hidden_size=128,
        control_embed_size=128,
        sensor_embed_depth=1,
        sensor_embed_hidden_size=128,
        sensor_embed_size=128,
        preco_hidden_size=128,
        mean_depth=1,
        mean_hidden_size=128,
        stddev_depth=1,
        stddev_hidden_size=128,
        likelihood_mixture_depth=1,
        likelihood_mixture_hidden_size=128,
        likelihood_num_components=2,
        adam_learning_rate=0.00025,
        num_overshoot_steps=30,
        observation_size=132,
        action_size=13,
    ),
    "active": dict(
        control_embed_depth=1,
        control_embed_hidden_size=128,
        control_embed_size=128,
        sensor_embed_depth=1,
        sensor_embed_hidden_size=128,
        sensor_embed_size=128,
        preco_hidden_size=128,
        mean_depth=1,
        mean_hidden_size=128,
        stddev_depth=1,
        stddev_hidden_size=128,
        likelihood_mixture_depth=1,
        likelihood_mixture_hidden_size=128,
        likelihood_num_components=2,
        adam_learning_rate=0.000436490726736,
        num_overshoot_steps=30,
        observation_size=132,
        action_size=13,
    ),
    "shadow": dict(
        control_embed_depth=0,
        control_embed_hidden_size=48,
        control_embed_size=48,
        sensor_embed_depth=2,
        sensor_embed_hidden_size=31,
        sensor_embed_size=31,
        preco_hidden_size=34,
        mean_depth=2,
        mean_hidden_size=52,
        stddev_depth=2,
        stddev_hidden_size=122,
        likelihood_mixture_depth=2,
        likelihood_mixture_hidden_size=60,
        likelihood_num_components=2,
        adam_learning_rate=0.00195542112406,
        num_overshoot_steps=20,
        observation_size=49,
        action_size=20,
    ),
    "tiny": dict(
        control_embed_depth=1,
        control_embed_hidden_size=16,
        control_embed_size=8,
        sensor_embed_depth=1,
        sensor_embed_hidden_size=16,
        sensor_embed_size=8,
        preco_hidden_size=16,
        mean_depth=1,
        mean_hidden_size=16,
        stddev_depth=0,
        stddev_hidden_size=16,
        likelihood_mixture_depth=1,
        likelihood_mixture_hidden_size=16,
        likelihood_num_components=2,
        adam_learning_rate=0.003,
        num_overshoot_steps=4,
        observation_size=5,
        action_size=2,
        batch_size=8,
        eval_batch_size=16,
    ),
}

PRESETS = tuple(_PAPER)


def expand_preset_changes(name: str, preco: Any) -> Any:
    """A model as older workdirs recorded it, only its changes to preset ``name``, as the
    full config dict this version records; anything else (a full config already, or
    changes the preset refuses) is returned as it is."""
    if not isinstance(preco, dict) or "preco_hidden_size" in preco:
        return preco
    try:
        return dataclasses.asdict(get_preset(name, **preco))
    except (ValueError, TypeError):
        return preco


def get_preset(name: str, **overrides: Any) -> PreCoConfig:
    """The named preset (``passive``, ``active``, ``shadow``, ``tiny``) with ``overrides``."""
    if name not in _PAPER:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PreCoConfig.from_dict({**_PAPER[name], **overrides})
