"""Offscreen rendering: frames show the scene and move; GIF and contact sheet are written;
contact-sheet captions (timestep, phase, shape) are drawn on their tiles."""

import os

import jax
import numpy as np
import pytest
from PIL import Image

import envs
from envs import render
from envs.target import SHAPE_NAMES
from preco_jax.collection import collect, policies

ok, reason = render.gl_available()
needs_gl = pytest.mark.skipif(not ok, reason=reason)


@needs_gl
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
    steps = render.frame_timesteps(t, 10)
    np.testing.assert_array_equal(steps, [0, 10, 20])
    gif, sheet, labelled = (str(tmp_path / n) for n in ("e.gif", "e.png", "e_labelled.png"))
    render.write_gif(gif, frames, fps=5)
    render.write_contact_sheet(sheet, frames, columns=2)
    shape = SHAPE_NAMES[int(target.shape_class)]
    phases = [policies.PHASES[0]] * t
    render.write_contact_sheet(
        labelled, frames, columns=2, labels=render.frame_labels(steps, phases, shape)
    )
    with Image.open(gif) as im:
        assert im.n_frames == 3
    with Image.open(sheet) as im:
        assert im.size == (2 * 96, 2 * 72)
        plain = np.asarray(im.convert("RGB"))
    with Image.open(labelled) as im:
        assert im.size == (2 * 96, 2 * 72)
        assert np.any(np.asarray(im.convert("RGB")) != plain)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def _tiles(path, h, w):
    with Image.open(path) as im:
        a = np.asarray(im.convert("RGB")).astype(int)
    return [a[r * h : (r + 1) * h, c * w : (c + 1) * w] for r in range(2) for c in range(2)]


def test_contact_sheet_draws_each_label_in_its_own_tile(tmp_path):
    h, w = 72, 96
    frames = np.full((3, h, w, 3), 128, np.uint8)  # three grey frames, one empty tile
    plain, labelled = str(tmp_path / "plain.png"), str(tmp_path / "labelled.png")
    render.write_contact_sheet(plain, frames, columns=2)
    labels = render.frame_labels([0, 3, 8], ["open", "closing"] * 4 + ["open"], "cylinder")
    assert labels == ["t=0 open\ncylinder", "t=3 closing\ncylinder", "t=8 open\ncylinder"]
    render.write_contact_sheet(labelled, frames, columns=2, labels=labels)
    a, b = _tiles(plain, h, w), _tiles(labelled, h, w)
    for i in range(3):  # each frame's caption: white text on a dark box, top left only
        d = np.any(a[i] != b[i], -1)
        assert d[: h // 2, : w // 2].sum() > 50 and not d[h // 2 :].any()
        assert b[i].max() > 200 and b[i].min() == 0  # anti-aliased white text, black box
    np.testing.assert_array_equal(a[3], b[3])  # the empty tile stays blank
    # A different caption draws different pixels.
    render.write_contact_sheet(labelled, frames, columns=2, labels=["t=1", "t=2", "t=3"])
    assert np.any(_tiles(labelled, h, w)[0] != b[0])


def test_contact_sheet_and_labels_refuse_bad_input(tmp_path):
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="1 labels for 2 frames"):
        render.write_contact_sheet(str(tmp_path / "s.png"), frames, labels=["t=0"])
    with pytest.raises(ValueError, match=r"frames must be \[F > 0, H, W, 3\]"):
        render.write_contact_sheet(str(tmp_path / "s.png"), frames[..., 0])
    with pytest.raises(ValueError, match="timestep 5 outside the 3 phases"):
        render.frame_labels([0, 5], ["open"] * 3)
    with pytest.raises(ValueError, match="every must be at least 1"):
        render.frame_timesteps(10, 0)
    assert render.frame_labels([3]) == ["t=3"]
    np.testing.assert_array_equal(render.frame_timesteps(7, 3), [0, 3, 6])
