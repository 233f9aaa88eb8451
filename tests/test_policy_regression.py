"""The trained policy behaves the same across the redesign of the seam between training and acting.

A tiny policy trained a few steps on a synthetic store, then evaluated on
Lift and adapted once by TTT in a shifted Lift: its figures must equal those
recorded before ``WorldAgenPolicy`` existed (``policy_regression.json``,
written by this module with ``WORLDAGEN_RECORD=1`` at the commit named in it).
Same host: bit-identical; another host's float kernels may differ in the last
bits, so floats are compared at rel 1e-5 and counts exactly.
"""

import json
import os
from pathlib import Path

import pytest
import torch

from worldagen_rl.recipe import load_recipe

RECORD = Path(__file__).with_name("policy_regression.json")

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "train.threads=1", "logger.backend=",
    "env.horizon=30", "eval.episodes=2", "eval.videos=0", "eval.workers=1", "train.steps=3",
    "train.checkpoint_every=3", "ttt.frames=24", "ttt.windows=2", "ttt.explorations=1",
    "ttt.heldout_episodes=1", "ttt.seeds=[0]", "ttt.scenes=[{mass: 3.0}]", "ttt.rank=4",
    # recorded with the paper's one step, before the shipped default became ten early-stopped steps
    "ttt.steps=1", "ttt.val_fraction=0", "ttt.rollout_episodes=0",
    # and with random exploration, before the shipped default became exploring with the policy
    "ttt.explore=random",
]


def figures(tmp_path: Path, make_store) -> dict:
    """Pretrain, evaluate and adapt the tiny policy; the figures that must not move."""
    from worldagen_rl.acting.evaluate import run_eval
    from worldagen_rl.train.pretrain import pretrain
    from worldagen_rl.ttt.loop import run_ttt

    torch.set_num_threads(1)
    store = make_store(tmp_path / "demos", size=32)
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={store}", *TINY])
    trained = pretrain(cfg, progress=False)
    evaluated = run_eval(cfg, progress=False)
    adapted = run_ttt(cfg, progress=False)
    (task,) = evaluated["tasks"]
    (scene,) = adapted["scenes"]
    return {
        "train_losses": trained["losses"],
        "eval": {k: task[k] for k in ("success", "episode_length", "world_model_error", "episodes")},
        "ttt": {
            "loss_obs": scene["adaptation"]["loss_obs"],
            "loss_obs_after": scene["adaptation"]["loss_obs_after"],
            "before": {k: scene["before"][k] for k in ("success", "world_model_loss")},
            "after": {k: scene["after"][k] for k in ("success", "world_model_loss")},
        },
    }


def _close(a, b, path="") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-5), f"{path}: {a} != {b} (recorded)"
    else:
        assert a == b, f"{path}: {a} != {b} (recorded)"


@pytest.mark.slow
def test_tiny_policy_figures_equal_those_recorded_before_the_redesign(tmp_path, store_factory):
    got = json.loads(json.dumps(figures(tmp_path, store_factory)))
    if os.environ.get("WORLDAGEN_RECORD"):
        import subprocess

        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
        RECORD.write_text(json.dumps({"commit": commit, "figures": got}, indent=1) + "\n")
    recorded = json.loads(RECORD.read_text())["figures"]
    _close(got, recorded)
