"""Offscreen rendering for the TTT env tests (the tiny backbones the adapter and hook tests use are in tests/conftest.py)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco reads it when first imported: before any test module here
