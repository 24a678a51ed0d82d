"""Environments: ``envs.make(name, **config_overrides)``."""

from envs.mpl_hand import MplHand, MplHandConfig, State, make_mpl_hand
from envs.target import Target

_REGISTRY = {"mpl_hand": make_mpl_hand}


def make(name: str, **config_overrides):
    """The environment ``name`` with its default config updated by ``config_overrides``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown environment {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**config_overrides)


__all__ = ["MplHand", "MplHandConfig", "State", "Target", "make"]
