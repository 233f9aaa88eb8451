"""Offscreen rendering for every env test: mujoco and robosuite read MUJOCO_GL when first imported."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
