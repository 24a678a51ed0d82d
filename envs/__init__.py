"""Environments: ``envs.make(name, **config_overrides)``."""

from envs.mpl_hand import MplHand, MplHandConfig, State, make_mpl_hand
from envs.shadow_turntable import (
    ShadowTurntable,
    ShadowTurntableConfig,
    Turntable,
    make_shadow_turntable,
)
from envs.target import Target

_REGISTRY = {"mpl_hand": make_mpl_hand, "shadow_turntable": make_shadow_turntable}


def make(name: str, **config_overrides):
    """The environment ``name`` with its default config updated by ``config_overrides``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**config_overrides)


__all__ = [
    "MplHand",
    "MplHandConfig",
    "ShadowTurntable",
    "ShadowTurntableConfig",
    "State",
    "Target",
    "Turntable",
    "make",
]
