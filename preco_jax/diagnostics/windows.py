"""The two headline windows of the passive experiment, read from the per-step phase labels.

Phases index ``preco_jax.collection.policies.PHASES`` = (open, closing, closed, opening), as
``collection.collect.grasp_phases`` labels them: the grasp policy commands open -> closing
-> closed -> opening in each cycle, and a commanded-open step whose digit joints are not yet
settled at the episode's open pose (within 0.01 rad, slower than 0.05 rad/s) is labelled
``opening`` too. So ``opening`` is every step where the hand is told to open (or to stay
open) but the fingers are still on their way back, and ``open`` is the hand at rest.

The first grasp of an episode starts at its first ``closing`` or ``closed`` step, g. Both
windows lie after it (t >= g); before it no probe can know the shape, and an ``opening``
step before g is the hand settling from its initial pose, not a release:

  release   phase == opening and t >= g: commanded open after a grasp, fingers still
            moving (the steps from the end of ``closed`` to the first ``open`` step of that
            cycle, or to the next ``closing`` when the hand never settles). The joint
            positions still carry some of the grasped shape here, which a memoryless reader
            of x_t can exploit (the paper's "residual information ... in the position of
            joints"). Early release steps may still touch the object.
  rest      phase == open and t >= g: the hand back at its open pose, no touch; only a
            memory of the grasp can read the shape (the paper's Fig. 4 claim).
  closed    phase == closed: the hand grips the object. The sensors show the shape here,
            so a PreCo state that does not hold it here cannot be expected to remember it
            at rest: the verdict's gate (``verdict.grip_gate``).

The three windows are disjoint; an episode without a grasp has neither. The ``open`` steps
before g (``before_grasp_mask``) are the verdict's control: no probe can know the shape
there, so whatever ordering the probes show is their class priors.
"""

from __future__ import annotations

import numpy as np

from preco_jax.data import NUM_PHASES

# Indices into collection.policies.PHASES, copied so this module stays free of JAX
# (tests/test_evaluation.py checks that they agree).
OPEN, CLOSING, CLOSED, OPENING = range(NUM_PHASES)
WINDOWS = ("release", "rest", "closed")
WINDOW_DESCRIPTIONS = {
    "release": "release: `opening` steps after the first grasp (hand commanded open, fingers "
    "still moving back to the open pose)",
    "rest": "rest: `open` steps after the first grasp (hand settled at its open pose, no touch)",
    "closed": "closed: `closed` steps (the hand grips the object; the sensors show the shape)",
}


def first_grasp(phase: np.ndarray) -> np.ndarray:
    """``[N]`` the first ``closing`` or ``closed`` step of each episode (T when none)."""
    p = np.asarray(phase)
    grasp = (p == CLOSING) | (p == CLOSED)
    return np.where(grasp.any(1), np.argmax(grasp, 1), p.shape[1])


def window_masks(phase: np.ndarray) -> dict[str, np.ndarray]:
    """The release, rest and closed steps of each episode (module docstring).

    Args:
      phase: ``[N, T]`` phase index into ``PHASES``.
    Returns:
      ``{"release": bool [N, T], "rest": bool [N, T], "closed": bool [N, T]}``, disjoint.
    """
    p, after = _after_first_grasp(phase, "window_masks")
    return {"release": (p == OPENING) & after, "rest": (p == OPEN) & after, "closed": p == CLOSED}


# Step groups for standardising a probe's features on the steps it is judged on
# (``probes.group_statistics``): 0 is every step outside the windows, 1 + i is ``WINDOWS[i]``.
GROUPS = ("other", *WINDOWS)


def step_groups(phase: np.ndarray) -> np.ndarray:
    """``[N, T]`` int32: the group (index into ``GROUPS``) of every step of ``phase [N, T]``."""
    groups = np.zeros(np.shape(phase), np.int32)
    for i, m in enumerate(window_masks(phase).values()):
        groups[m] = i + 1
    return groups


def before_grasp_mask(phase: np.ndarray) -> np.ndarray:
    """``[N, T]`` bool: the ``open`` steps of each episode before its first grasp."""
    p, after = _after_first_grasp(phase, "before_grasp_mask")
    return (p == OPEN) & ~after


def _after_first_grasp(phase: np.ndarray, caller: str) -> tuple[np.ndarray, np.ndarray]:
    """``phase`` as ``[N, T]`` and the bool ``[N, T]`` of steps at or after the first grasp."""
    p = np.asarray(phase)
    if p.ndim != 2:
        raise ValueError(f"{caller}: phase must be [N, T], got {p.shape}")
    return p, np.arange(p.shape[1])[None] >= first_grasp(p)[:, None]
