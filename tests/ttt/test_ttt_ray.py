"""``worldagen ttt`` and ``worldagen detect`` with ``eval.backend=ray``, against a real local Ray cluster (2 CPUs).

A tiny policy on the toy env: the scenes played on Ray are the local run's (per episode, exactly; the losses to
float noise), a worker killed mid-scene has its scene played again, whole, a rerun after the driver finished
sends no scene, and detect's groups give the local errors.
"""

import json
import sys
import time
from pathlib import Path

import pytest

from worldagen_rl.recipe import load_recipe, with_values
from worldagen_rl.ttt import loop
from worldagen_rl.ttt.detect import run_detect

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "acting"))
import _ray_toy  # noqa: E402
from _close import close  # noqa: E402

TINY = [
    "env.name=toy/Reach", "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=16", "data.batch_size=4", "data.workers=1", "data.episodes=2", "train.steps=2",
    "train.threads=1", "logger.backend=csv", "env.horizon=12", "data.stop_after_success=12", "model.m=2",
    "model.units=2", "eval.episodes=4", "eval.videos=0", "eval.workers=1",
    "ttt.frames=12", "ttt.windows=2", "ttt.explorations=1", "ttt.heldout_episodes=1", "ttt.rollout_episodes=1",
    "ttt.rank=4", "ttt.steps=1", "ttt.val_fraction=0", "ttt.scenes=[{mass: 2.0}]", "ttt.seeds=[0, 1]",
    "ttt.detect_units=2",
]
#: what differs between two runs of the same scenes: wall times, and where they ran
TIMES = ("explore_s", "adapt_s", "worker")


cluster = pytest.fixture(scope="module")(_ray_toy.cluster)


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory):
    yield from _ray_toy.trained_run(tmp_path_factory, TINY)


def _recipe(cfg, out, *overrides):
    return with_values(cfg, [f"out_dir={out}", f"eval.policy={cfg.out_dir}", *overrides])


def _without(scene: dict) -> dict:
    out = {k: v for k, v in scene.items() if k not in TIMES}
    for part in ("adaptation", "online"):
        if scene.get(part) is not None:
            out[part] = {k: v for k, v in scene[part].items() if k not in TIMES}
    return out


def _logged(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_text() for p in folder.rglob("*.csv")}


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_ttt_on_ray_plays_the_local_scenes_survives_a_killed_worker_and_a_rerun_sends_nothing(
        policy_run, cluster, tmp_path, monkeypatch):
    t0 = time.perf_counter()
    local = loop.run_ttt(_recipe(policy_run, tmp_path / "local"), progress=False)
    t1 = time.perf_counter()
    (cluster / "armed").write_text("")  # the worker playing seed 100003 (scene seed 0's fourth episode) dies once
    on_ray = loop.run_ttt(_recipe(policy_run, tmp_path / "ray", "eval.backend=ray"), progress=False)
    t2 = time.perf_counter()
    print(f"\nttt, 2 scenes of the tiny policy: local {t1 - t0:.1f} s, ray (2 CPUs, one worker killed) {t2 - t1:.1f} s")
    assert not (cluster / "armed").exists() and list(cluster.glob("fired-*")), "no worker died"

    assert [s["scene"] for s in on_ray["scenes"]] == [s["scene"] for s in local["scenes"]] == [
        "Reach-0-mass2-seed0", "Reach-0-mass2-seed1"]
    for here, there in zip(local["scenes"], on_ray["scenes"]):
        for side in ("before", "after"):  # the same episodes, each once: the retried scene was played whole
            assert there[side]["per_episode"] == here[side]["per_episode"] and len(here[side]["per_episode"]) == 4
        assert close(_without(there), _without(here)), (there, here)
        # each scene says where it ran; its adapter is the local run's file, in the policy folder's adapters/
        assert there["worker"]["host"] and there["worker"]["processor"] and there["worker"]["pid"]
        assert "worker" not in here
        assert there["adapter_file"] == here["adapter_file"] and Path(there["adapter_file"]).is_file()
    out = tmp_path / "ray" / "ttt"
    assert sorted(p.name for p in out.glob("frames_*.png")) == sorted(p.name for p in (tmp_path / "local" / "ttt").glob(
        "frames_*.png")) and list(out.glob("frames_*.png"))
    # the logger got the same keys at the same steps
    assert _logged(tmp_path / "local" / "logs").keys() == _logged(tmp_path / "ray" / "logs").keys() != set()

    # the driver finished: a rerun keeps every scene file and sends no scene to Ray
    written = {p.name: p.read_bytes() for p in (out / "scenes").glob("*.json")}
    assert len(written) == 2
    monkeypatch.setattr(loop.RayScenes, "submit", lambda *a, **k: pytest.fail("a finished scene was sent again"))
    again = loop.run_ttt(_recipe(policy_run, tmp_path / "ray", "eval.backend=ray"), progress=False)
    assert {p.name: p.read_bytes() for p in (out / "scenes").glob("*.json")} == written
    assert again["scenes"] == json.loads(json.dumps(on_ray["scenes"]))


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_detect_on_ray_gives_the_local_errors(policy_run, cluster, tmp_path):
    # scene seeds 1 and 2: scene seed 0 plays the calibration's own seeds, and the toy env ignores the shift, so its
    # scores would tie the calibration's exactly in one process and to the last float bit across two
    seeds = "ttt.seeds=[1, 2]"
    local = run_detect(_recipe(policy_run, tmp_path / "local", seeds), progress=False)
    on_ray = run_detect(_recipe(policy_run, tmp_path / "ray", seeds, "eval.backend=ray"), progress=False)
    workers = on_ray.pop("workers")
    assert sorted(workers) == ["toy/Reach 0 mass seed 1", "toy/Reach 0 mass seed 2", "toy/Reach calibration"]
    assert all(w["host"] and w["processor"] for w in workers.values())
    assert close(json.loads(json.dumps(on_ray)), json.loads(json.dumps(local)))
    assert local["tasks"]["toy/Reach"]["errors"]["calibration"]
    assert _logged(tmp_path / "local" / "logs") == _logged(tmp_path / "ray" / "logs")


def test_without_ray_ttt_and_detect_refuse_the_ray_backend_in_one_line(monkeypatch):
    from worldagen_rl.acting import ray_backend
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.ttt.detect import RayErrors

    monkeypatch.setattr(ray_backend, "ray", None)
    cfg = load_recipe(None, ["eval.backend=ray"])
    for player in (loop.RayScenes, RayErrors):
        with pytest.raises(RecipeError, match=r"^recipe: eval.backend: ray needs the ray package.*pip install"):
            player(cfg, None)


@pytest.mark.slow
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("mode", [["ttt.trigger=auto"], ["ttt.online=true"]], ids=["auto", "online"])
def test_auto_trigger_and_online_ttt_on_ray_play_the_local_scenes(policy_run, cluster, tmp_path, mode):
    overrides = ["ttt.seeds=[1]", "eval.episodes=2", "logger.backend=", *mode]
    local = loop.run_ttt(_recipe(policy_run, tmp_path / "local", *overrides), progress=False)
    on_ray = loop.run_ttt(_recipe(policy_run, tmp_path / "ray", *overrides, "eval.backend=ray"), progress=False)
    (here,), (there,) = local["scenes"], on_ray["scenes"]
    assert there["after"]["per_episode"] == here["after"]["per_episode"]
    assert close(_without(there), _without(here)), (there, here)
    if mode == ["ttt.trigger=auto"]:  # the driver calibrated on Ray: the local threshold, in the run's calibration.json
        assert there["detection"]["threshold"] == pytest.approx(here["detection"]["threshold"], rel=1e-5)
        assert (tmp_path / "ray" / "ttt" / "calibration.json").is_file()
    else:
        assert there["online"]["steps"] == here["online"]["steps"] > 0
