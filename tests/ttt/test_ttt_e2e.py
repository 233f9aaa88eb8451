"""``run_ttt`` from a recipe: pretrain a tiny model, then explore, adapt and evaluate in a shifted Lift."""

import json

import pytest

from worldagen_rl.recipe import load_recipe, with_values
from worldagen_rl.train.pretrain import pretrain
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.ttt.loop import run_ttt


TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "train.threads=1", "logger.backend=",
    "env.horizon=30", "eval.episodes=1", "eval.videos=0", "eval.workers=1", "train.steps=2",
    "ttt.frames=24", "ttt.windows=2", "ttt.explorations=1", "ttt.heldout_episodes=1", "ttt.seeds=[0]",
    "ttt.scenes=[{mass: 3.0}]", "ttt.rank=4", "ttt.steps=1", "ttt.val_fraction=0",
]


@pytest.mark.slow
def test_run_ttt_end_to_end(tmp_path, store_factory):
    store = store_factory(tmp_path / "demos", size=32)
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={store}", *TINY])
    pretrain(cfg, progress=False)
    payload = run_ttt(cfg, progress=False)

    out = tmp_path / "run" / "ttt"
    saved = json.loads((out / "ttt.json").read_text())
    assert saved == json.loads(json.dumps(payload))
    (scene,) = saved["scenes"]
    assert scene["shift"] == {"mass": 3.0} and scene["task"] == "robosuite/Lift"
    for when in ("before", "after"):
        figures = scene[when]
        assert figures["episodes"] == 1
        assert 0 <= figures["success_low"] <= figures["success"] <= figures["success_high"] <= 1
        assert figures["world_model_loss"] > 0
    assert scene["after"]["world_model_loss"] != scene["before"]["world_model_loss"]
    assert scene["adaptation"]["windows"] == 2 and scene["adaptation"]["steps"] == 1
    assert scene["explore_s"] > 0 and scene["adapt_s"] > 0
    for name in ("ttt.md", "ttt_before_after.png", f"frames_{scene['scene']}.png", "recipe.json"):
        assert (out / name).is_file(), name

    # the saved adapter is a rank-4 LoRA on the pretrained backbone
    from worldagen_rl.acting.policy_env import load_policy

    model = load_policy(cfg).model
    manager = AdapterManager(model, rank=64)
    manager.load(scene["adapter_file"])
    assert manager.config(manager.active)["rank"] == 4
    assert any(bool(p.abs().sum() > 0) for k, p in manager.state_dict().items() if k.endswith("lora_B"))


@pytest.mark.slow
def test_detect_auto_trigger_and_online_ttt_end_to_end(tmp_path, store_factory):

    from worldagen_rl.ttt.detect import run_detect

    store = store_factory(tmp_path / "demos", size=32)
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={store}", *TINY, "eval.episodes=2",
                             "ttt.detect_units=2"])
    pretrain(cfg, progress=False)

    payload = run_detect(cfg, progress=False)
    out = tmp_path / "run" / "detect"
    assert json.loads((out / "detect.json").read_text()) == json.loads(json.dumps(payload))
    report = payload["tasks"]["robosuite/Lift"]
    assert [len(e) for e in report["errors"]["calibration"]] == [6, 6]  # 30 steps: units 1..6 start (steps 1, 6, .., 26), 8 asked
    assert {r["family"] for r in report["rows"]} == {"mass"} and (out / "detect.md").is_file()

    auto = with_values(cfg, {"ttt": {"trigger": "auto"}})
    (scene,) = run_ttt(auto, progress=False)["scenes"]
    detection = scene["detection"]
    assert detection["units"] == 2 and detection["episodes"] == 1
    assert scene["triggered"] == (detection["score"] > detection["threshold"])
    calibration = json.loads((tmp_path / "run" / "ttt" / "calibration.json").read_text())["robosuite/Lift"]
    assert calibration["threshold"] == detection["threshold"] and len(calibration["errors"]) == 2

    online = with_values(cfg, {"out_dir": f"{tmp_path}/online", "eval": {"policy": f"{tmp_path}/run"},
                                   "ttt": {"online": True}})
    (scene,) = run_ttt(online, progress=False)["scenes"]
    assert scene["online"]["steps"] == scene["online"]["units"] > 0 and scene["after"]["episodes"] == 2
    assert scene["after"]["world_model_loss"] != scene["before"]["world_model_loss"]
