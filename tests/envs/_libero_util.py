"""What the tests on LIBERO's real simulator share: the marker that runs them in the LIBERO venv and skips them elsewhere."""

import os

import pytest

from worldagen_rl.envs.libero_env import libero_available

#: a module of tests on LIBERO's simulator: ``-m libero`` selects it; without LIBERO it is skipped with the reason
ON_LIBERO_SIM = [
    pytest.mark.libero,
    pytest.mark.skipif(
        not libero_available(),
        reason="LIBERO is not installed here: it lives in its own venv (scripts/libero_venv.sh, docs/libero.md)",
    ),
]
os.environ.setdefault("MUJOCO_GL", "egl")
