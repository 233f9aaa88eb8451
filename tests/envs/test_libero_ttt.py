"""``worldagen ttt`` on a LIBERO scene under a LIBERO-PRO perturbation, from the LIBERO venv (issue 35's runs).

Run in the LIBERO venv (``scripts/libero_venv.sh``, ``docs/libero.md``)::

    MUJOCO_GL=egl .venv-libero/bin/python -m pytest -q -m libero tests/envs/test_libero_ttt.py

Elsewhere the module is skipped with the reason.
"""

from __future__ import annotations

import math

import torch  # noqa: F401 - torchrl before LIBERO: robosuite first crashes when triton loads
from torchrl.envs.utils import check_env_specs  # noqa: F401

from _libero_util import ON_LIBERO_SIM

from benchmarks.render import tiny_policy
from worldagen_rl.recipe import load_recipe
from worldagen_rl.ttt.loop import run_ttt

pytestmark = ON_LIBERO_SIM


def test_ttt_explores_adapts_and_measures_a_libero_pro_scene(tmp_path):
    folder = tiny_policy(32, n=1, m=3, units=3).save_pretrained(tmp_path / "policy")
    cfg = load_recipe(None, [
        # a window is N=3 units of m=3 actions after n=1 frame, 12 steps: 13 give two windows per exploration
        "env.name=libero/libero_object/0", "env.size=32", "env.horizon=13", "env.mesh_cells=32",
        "eval.split=test", "eval.init_states=[0]", "eval.episodes=1", "eval.world_step=false", "eval.workers=1",
        "logger.backend=", f"eval.policy={folder}", f"out_dir={tmp_path / 'ttt'}",
        # one LIBERO-PRO scene, explored by the policy twice; two windows each: the first exploration's train,
        # the second's judge (the guard)
        "ttt.scenes=[{pro_object: 1}]", "ttt.seeds=[0]", "ttt.explore=policy", "ttt.frames=13", "ttt.explorations=2",
        "ttt.windows=2", "ttt.steps=1", "ttt.val_fraction=0", "ttt.guard_fraction=0.5", "ttt.rank=4",
        "ttt.heldout_episodes=1", "ttt.rollout_episodes=1", "ttt.grid_frames=0",
    ])
    report = run_ttt(cfg, progress=False)
    (scene,) = report["scenes"]
    assert scene["shift"] == {"pro_object": 1} and scene["task"] == "libero/libero_object/0"
    adaptation = scene["adaptation"]
    assert adaptation["windows"] == 2 and adaptation["steps"] == 1 and len(adaptation["guard_loss"]) == 2
    assert all(math.isfinite(v) for v in adaptation["guard_loss"] + adaptation["loss_obs"])
    for when in ("before", "after"):
        assert math.isfinite(scene[when]["world_model_loss"]) and math.isfinite(scene[when]["world_model_loss_rollouts"])
        assert scene[when]["episodes"] == 1
    if adaptation["guard_kept"]:
        assert scene["adapter_file"] is not None and scene["after"] != scene["before"]
    else:  # refused: the policy as pretrained, nothing saved
        assert scene["adapter_file"] is None and scene["after"] == scene["before"]
    assert (tmp_path / "ttt" / "ttt" / "ttt.md").is_file()
