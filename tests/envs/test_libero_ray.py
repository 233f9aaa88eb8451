"""``eval.backend=ray`` from the LIBERO venv: a LIBERO task's official states played on a local Ray cluster.

Run in the LIBERO venv with Ray installed (``docs/ray.md``)::

    MUJOCO_GL=egl .venv-libero/bin/python -m pytest -q -m libero tests/envs/test_libero_ray.py

Elsewhere the module is skipped with the reason.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch  # noqa: F401 - torchrl before LIBERO: robosuite first crashes when triton loads
from torchrl.envs.utils import check_env_specs  # noqa: F401

from _libero_util import ON_LIBERO_SIM

from benchmarks.render import tiny_policy
from worldagen_rl.acting.evaluate import run_eval
from worldagen_rl.recipe import load_recipe

pytestmark = ON_LIBERO_SIM
ROOT = Path(__file__).resolve().parents[2]


def test_ray_plays_the_official_states_of_the_local_run(tmp_path):
    ray = pytest.importorskip("ray", reason="the ray extra is not installed in the LIBERO venv (docs/ray.md)")
    folder = tiny_policy(32, n=1, m=3, units=3).save_pretrained(tmp_path / "policy")

    def evaluate(out, *overrides):
        cfg = load_recipe(None, [
            "env.name=libero/libero_object/0", "env.size=32", "env.horizon=9", "env.mesh_cells=32",
            "eval.split=test", "eval.init_states=[3,0]", "eval.episodes=2", "eval.world_step=false",
            "eval.workers=1", "logger.backend=", f"eval.policy={folder}", f"out_dir={tmp_path / out}", *overrides])
        return run_eval(cfg, progress=False)["tasks"][0]

    local = evaluate("local")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}})
    try:
        on_ray = evaluate("ray", "eval.backend=ray", "ray.shard_episodes=1")
    finally:
        ray.shutdown()
    assert [e["init_state"] for e in local["per_episode"]] == [3, 0]
    keep = ("seed", "init_state", "success", "length", "subtasks_done", "unstable")
    assert [{k: e.get(k) for k in keep} for e in on_ray["per_episode"]] == \
        [{k: e.get(k) for k in keep} for e in local["per_episode"]]
    assert [w["seeds"] for w in on_ray["workers"]] == [[s, s] for s in (e["seed"] for e in local["per_episode"])]
