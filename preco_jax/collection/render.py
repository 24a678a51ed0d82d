"""A collected episode as a GIF and a captioned contact sheet, re-simulated from its seed."""

from __future__ import annotations

import os

import jax
import numpy as np

from envs.mpl_hand import MplHand
from envs.mpl_hand_model import SHAPE_NAMES
from preco_jax.collection import policies
from preco_jax.collection.collect import draw_episodes, episode_keys, grasp_phases

_EVERY = 2  # simulated steps per GIF frame
_SHEET_TILES = 24


def render_episode(
    env: MplHand,
    policy_name: str,
    seed: int,
    episode_index: int,
    episode_length: int,
    path: str,
    num_cycles: int = 3,
) -> str:
    """Renders collected episode ``episode_index`` to ``path`` (.gif) plus a ``_sheet.png``
    contact sheet whose tiles carry their timestep, grasp phase and the target's shape;
    returns the sheet's path. Needs OpenGL (``MUJOCO_GL=egl`` headless); raises
    RuntimeError naming what is missing."""
    from envs import render
    from envs.mujoco_backend import MujocoBackend

    ok, reason = render.gl_available()
    if not ok:
        raise RuntimeError(reason)
    policy = policies.make_policy(policy_name, env, episode_length, num_cycles)
    targets, actions = draw_episodes(env, policy, seed, episode_index, 1, episode_length)
    target = jax.tree.map(lambda x: x[0], targets)
    frames = render.episode_frames(env, target, np.asarray(actions[0]), every=_EVERY)
    render.write_gif(path, frames, fps=1 / (_EVERY * env.dt))
    phases = None
    if policy_name == "grasp":  # the measured phase, as the dataset labels it
        obs, _ = MujocoBackend(env).rollout(targets, np.asarray(actions))
        keys = episode_keys(seed, episode_index, 1)[1]
        phases = [
            policies.PHASES[k] for k in grasp_phases(env, keys, episode_length, obs, num_cycles)[0]
        ]
    steps = render.frame_timesteps(episode_length, _EVERY)
    labels = render.frame_labels(steps, phases, SHAPE_NAMES[int(target.shape_class)])
    pick = slice(None, None, max(1, len(frames) // _SHEET_TILES))
    sheet = os.path.splitext(path)[0] + "_sheet.png"
    render.write_contact_sheet(
        sheet, frames[pick][:_SHEET_TILES], labels=labels[pick][:_SHEET_TILES]
    )
    return sheet
