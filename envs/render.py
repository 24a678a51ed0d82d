"""Offscreen rendering of hand episodes to GIF and a PNG contact sheet.

An episode is re-simulated on C MuJoCo from its target and actions (the simulation is
deterministic), so datasets need not store physics states. Needs an OpenGL backend:
``MUJOCO_GL=egl`` works headless; ``gl_available()`` says whether one can be created.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout
from PIL import Image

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


def episode_frames(
    env: MplHand, target: Target, actions: np.ndarray, every: int = 1, width: int = 320, height: int = 240,
    camera: str = "side",
) -> np.ndarray:
    """RGB frames [F, H, W, 3] of one episode: ``target`` unbatched, ``actions`` [T, A]."""
    backend = MujocoBackend(env, num_threads=1)
    batched = Target(**{k: np.asarray(v)[None] for k, v in vars(target).items()})
    models, init, _ = backend.reset(batched)
    m = models[0]
    ctrl = np.repeat(env.action_to_ctrl(np, np.asarray(actions, np.float32)), env.config.substeps, axis=0)
    states, _ = mj_rollout.rollout(m, mujoco.MjData(m), init, ctrl[None].astype(np.float64))
    states = np.concatenate([init[:, None], states[:, env.config.substeps - 1 :: env.config.substeps]], axis=1)[0]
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
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)


def write_contact_sheet(path: str, frames: np.ndarray, columns: int = 6) -> None:
    """Frames tiled row-major into one PNG."""
    f, h, w, _ = frames.shape
    rows = -(-f // columns)
    sheet = np.full((rows * h, columns * w, 3), 255, np.uint8)
    for i, fr in enumerate(frames):
        r, c = divmod(i, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = fr
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Image.fromarray(sheet).save(path)
