"""Offscreen rendering of hand episodes to GIF and a PNG contact sheet.

An episode is re-simulated on C MuJoCo from its target and actions (the simulation is
deterministic), so datasets need not store physics states. Needs an OpenGL backend:
``MUJOCO_GL=egl`` works headless; ``gl_available()`` says whether one can be created.

Frame ``i`` of ``episode_frames(..., every=k)`` shows timestep ``t = i * k`` (the state whose
sensors are ``observations[t]`` of the dataset); ``frame_timesteps`` lists them, and
``frame_labels`` turns them (with the grasp phase and the target's shape) into the captions
``write_contact_sheet`` draws on its tiles.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout
from PIL import Image, ImageDraw, ImageFont

from envs.mpl_hand import MplHand
from envs.mujoco_backend import MujocoBackend
from envs.target import Target


def gl_available() -> tuple[bool, str]:
    """(ok, reason): whether an offscreen GL context can be made here."""
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        with mujoco.Renderer(m, 16, 16):
            pass
        return True, ""
    except Exception as e:  # noqa: BLE001 - any GL failure means "no GL here"
        return False, f"no offscreen OpenGL (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}"


def frame_timesteps(num_steps: int, every: int = 1) -> np.ndarray:
    """Timesteps [F] of the frames ``episode_frames`` returns for ``num_steps`` actions."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    return np.arange(0, num_steps, every)


def frame_labels(
    timesteps: Sequence[int], phases: Sequence[str] | None = None, shape: str | None = None
) -> list[str]:
    r"""One caption per frame: ``"t=12 closing\nbox"`` (timestep and phase, then shape).

    Args:
      timesteps: ``[F]`` each frame's timestep (``frame_timesteps``).
      phases: ``[T]`` phase name of every timestep of the episode (indexed by timestep), or
        None to leave the phase out.
      shape: the target's shape name, or None.
    """
    out = []
    for t in timesteps:
        t = int(t)
        if phases is not None and not 0 <= t < len(phases):
            raise ValueError(f"frame_labels: timestep {t} outside the {len(phases)} phases given")
        text = f"t={t}" + (f" {phases[t]}" if phases is not None else "")
        out.append(text + (f"\n{shape}" if shape else ""))
    return out


def episode_frames(
    env: MplHand,
    target: Target,
    actions: np.ndarray,
    every: int = 1,
    width: int = 320,
    height: int = 240,
    camera: str = "side",
) -> np.ndarray:
    """RGB frames [F, H, W, 3] of one episode: ``target`` unbatched, ``actions`` [T, A].

    Frame ``i`` shows timestep ``i * every``: ``frame_timesteps(T, every)`` lists them.
    """
    frame_timesteps(len(actions), every)  # checks every
    backend = MujocoBackend(env, num_threads=1)
    batched = Target(**{k: np.asarray(v)[None] for k, v in vars(target).items()})
    models, init, _ = backend.reset(batched)
    m = models[0]
    ctrl = np.repeat(
        env.action_to_ctrl(np, np.asarray(actions, np.float32)), env.config.substeps, axis=0
    )
    states, _ = mj_rollout.rollout(m, mujoco.MjData(m), init, ctrl[None].astype(np.float64))
    states = np.concatenate(
        [init[:, None], states[:, env.config.substeps - 1 :: env.config.substeps]], axis=1
    )[0]
    d = mujoco.MjData(m)
    frames = []
    with mujoco.Renderer(m, height, width) as r:
        for s in states[: len(actions)][::every]:
            mujoco.mj_setState(m, d, s, mujoco.mjtState.mjSTATE_FULLPHYSICS)
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=camera)
            frames.append(r.render().copy())
    return np.stack(frames)


def write_gif(path: str, frames: np.ndarray, fps: float) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    tmp = path + ".tmp"
    images[0].save(
        tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
    )
    os.replace(tmp, path)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed-size bitmap default
        return ImageFont.load_default()


def write_contact_sheet(
    path: str, frames: np.ndarray, columns: int = 6, labels: Sequence[str] | None = None
) -> None:
    r"""Frames [F, H, W, 3] tiled row-major into one PNG; ``labels`` (one string per frame,
    e.g. from ``frame_labels``; lines split at ``\n``) are drawn white on a dark box in each
    tile's top-left corner."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(
            f"write_contact_sheet: frames must be [F > 0, H, W, 3], got {frames.shape}"
        )
    f, h, w, _ = frames.shape
    if labels is not None and len(labels) != f:
        raise ValueError(f"write_contact_sheet: {len(labels)} labels for {f} frames")
    rows = -(-f // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for i, fr in enumerate(frames):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = fr
    image = Image.fromarray(sheet)
    if labels is not None:
        draw = ImageDraw.Draw(image)
        font = _font(max(10, h // 16))
        pad = max(2, h // 60)
        for i, text in enumerate(labels):
            r, c = divmod(i, columns)
            x, y = c * w + pad, r * h + pad
            box = draw.multiline_textbbox((x, y), str(text), font=font)
            draw.rectangle((box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad), fill=(0, 0, 0))
            draw.multiline_text((x, y), str(text), fill=(255, 255, 255), font=font)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    image.save(tmp, format="PNG")
    os.replace(tmp, path)
