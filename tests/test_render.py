"""Offscreen rendering: frames show the scene and move; GIF and contact sheet are written."""

import os

import jax
import numpy as np
import pytest
from PIL import Image

import envs
from envs import render
from preco_jax.collection import collect, policies

ok, reason = render.gl_available()
pytestmark = pytest.mark.skipif(not ok, reason=reason)


def test_render_episode(tmp_path):
    env = envs.make("mpl_hand")
    t = 30
    policy = policies.make_policy("grasp", env, t)
    targets, acts = collect.draw_episodes(env, policy, 0, 0, 1, t)
    target = jax.tree.map(lambda x: x[0], targets)
    frames = render.episode_frames(env, target, np.asarray(acts[0]), every=10, width=96, height=72)
    assert frames.shape == (3, 72, 96, 3) and frames.dtype == np.uint8
    assert frames.std() > 5  # not a blank image
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 0.5  # the hand moved
    gif, sheet = str(tmp_path / "e.gif"), str(tmp_path / "e.png")
    render.write_gif(gif, frames, fps=5)
    render.write_contact_sheet(sheet, frames, columns=2)
    with Image.open(gif) as im:
        assert im.n_frames == 3
    with Image.open(sheet) as im:
        assert im.size == (2 * 96, 2 * 72)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
