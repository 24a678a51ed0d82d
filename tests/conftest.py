"""Test setup: CPU backend, deterministic, and shared compiled objects."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
