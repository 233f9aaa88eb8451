"""``worldagen ttt`` killed by SIGKILL from outside while it runs, then the same command again.

The real command on a real env (FetchReach, a tiny model pretrained here):
the process is killed as soon as its first scene is finished, wherever it
then is in the second; the rerun keeps the first scene's result file as it
was and finishes the second.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from worldagen_rl.cli import main
from worldagen_rl.data.collect import collect_demos
from worldagen_rl.recipe import load_recipe
from worldagen_rl.train.pretrain import pretrain

ROOT = Path(__file__).parents[2]
TASK = "gym/FetchReach"
RECIPE = [
    f"env.name={TASK}", "env.size=32", "env.horizon=30", "data.episodes=2", "data.stop_after_success=24",
    "data.batch_size=4", "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2",
    "model.head_dim=16", "model.mlp_width=64", "train.steps=2", "train.threads=1", "logger.backend=",
    "eval.episodes=2", "eval.videos=0", "eval.workers=1", "ttt.frames=24", "ttt.windows=2", "ttt.explorations=2",
    "ttt.heldout_episodes=1", "ttt.seeds=[0]", "ttt.rank=4", "ttt.scenes=[{light: 0.5}, {light: 0.8}]",
]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_worldagen_ttt_killed_after_a_scene_resumes(tmp_path):
    args = [f"out_dir={tmp_path}/run", f"data.store={tmp_path}/demos", *RECIPE]
    cfg = load_recipe(None, args)
    collect_demos(TASK, cfg.data.store, 2, size=32, max_steps=30, stop_after_success=24,
                  env_kwargs={"terminate_on_success": False}, progress=False)
    pretrain(cfg, progress=False)

    scenes = tmp_path / "run" / "ttt" / "scenes"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "worldagen_rl", "ttt", *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    try:
        while not (scenes.is_dir() and any(scenes.glob("*.json"))):
            if proc.poll() is not None:
                pytest.fail(f"ttt exited ({proc.returncode}) before its first scene: {proc.stderr.read().decode()[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the first scene never finished")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    (first,) = scenes.glob("*.json")
    kept = first.read_bytes(), first.stat().st_mtime_ns
    assert not (tmp_path / "run" / "ttt" / "ttt.json").exists()

    assert main(["ttt", *args]) == 0
    assert (first.read_bytes(), first.stat().st_mtime_ns) == kept, "the finished scene was run again"
    saved = json.loads((tmp_path / "run" / "ttt" / "ttt.json").read_text())
    assert [s["shift"] for s in saved["scenes"]] == [{"light": 0.5}, {"light": 0.8}]
    assert saved["scenes"][0] == json.loads(kept[0])["result"]
    assert saved["overall"]["scenes"] == 2
    assert sorted(p.name for p in scenes.iterdir()) == sorted(f"{s['scene']}.json" for s in saved["scenes"])
