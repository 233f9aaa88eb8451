"""Online TTT: one loss_obs step per executed unit on the policy's own latest units; no adapter left after a scene."""

import torch
from _toy_ttt import SIZE, SMALL, encoder, make_env, windows
from test_loop import _parts, _settings, toy  # noqa: F401
from torchrl.envs import Compose, InitTracker, SerialEnv, StepCounter, TransformedEnv

from worldagen_rl.models.config import tiny
from worldagen_rl.models.worldagen import WorldAgen
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.instruction import EncodeInstruction
from worldagen_rl.transforms.multistep import UnitChunkExecutor
from worldagen_rl.models.adapters import AdapterManager
from worldagen_rl.ttt.hook import OptimizerSettings, check_no_language
from worldagen_rl.ttt.loop import run_scenes
from worldagen_rl.ttt.online import OnlineAdaptation, unit_ends


def acting(model, seed=1, horizon=40):
    """The toy env as evaluation makes the policy act in it (one env), and the chunk executor."""
    env = TransformedEnv(SerialEnv(1, [lambda: make_env(seed=seed)]),
                         Compose(InitTracker(), StepCounter(max_steps=horizon), EncodeInstruction(encoder()),
                                 UnitHistory(1, 5, 2)))
    return env, UnitChunkExecutor(model.actor(world_step=True), n=1, m=5)


def test_one_step_per_executed_unit_lowers_loss_obs_on_its_own_units():
    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=SIZE, instruction_dim=encoder().dim, **SMALL)).eval()
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    adapters = AdapterManager(model, rank=8)
    adapters.add("scene", seed=0)
    env, policy = acting(model)
    online = OnlineAdaptation(policy, WorldAgenLoss(model), adapters.parameters("scene"), windows(1),
                              optim=OptimizerSettings(lr=5e-3))
    with torch.no_grad():
        rollout = env.rollout(12, policy=online, break_when_any_done=False)
    # units end before steps 1, 6 and 11 of the episode: three executed units, three steps
    ends = [t for t in range(12) if unit_ends(t, 1, 5) is not None]
    assert ends == [1, 6, 11] and online.report.units == online.report.steps == 3
    report = online.report.to_dict()
    assert all(a < b for a, b in zip(report["loss_obs_after"], report["loss_obs"]))
    assert report["loss_obs_after_mean"] < report["loss_obs_before_mean"]
    assert torch.isfinite(rollout["world", "error"][0, 1])  # the world step ran as it acted
    # only the adapter trained; removing it gives back the pretrained model
    adapters.remove("scene")
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def test_each_step_trains_on_the_latest_units_and_the_frame_that_came_after_them():
    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=SIZE, instruction_dim=encoder().dim, **SMALL)).eval()
    adapters = AdapterManager(model, rank=8)
    adapters.add("scene", seed=0)
    env, policy = acting(model)
    online = OnlineAdaptation(policy, WorldAgenLoss(model), adapters.parameters("scene"), windows(1),
                              optim=OptimizerSettings(lr=5e-3))
    cut = []
    original = online.latest_window
    online.latest_window = lambda *args: cut.append(original(*args)) or cut[-1]
    with torch.no_grad():
        rollout = env.rollout(22, policy=online, break_when_any_done=False)  # past the 17 steps it keeps
    adapters.remove("scene")
    image = rollout["observation", "image"][0]
    assert [w["unit"].shape[1] for w in cut] == [1, 2, 3, 3, 3]  # units 0..4 end at steps 1, 6, 11, 16, 21
    last = cut[-1]["unit"]  # units 2, 3, 4 (steps 6..20) and the frame of step 21
    assert torch.equal(last["observation", "image"][0, :, 0], image[[6, 11, 16]])
    assert torch.equal(last["target", "image"][0, -1, 0], image[21])
    assert torch.equal(last["action"][0, -1], rollout["action"][0, 16:21])  # the actions it executed
    check_no_language(cut[-1])  # relabelled as TTT's exploration windows are


def test_an_online_scene_steps_while_evaluating_and_leaves_no_adapter(toy, tmp_path):
    model, make_env_, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    parts = _parts(model, make_env_, heldout)
    seen = []

    def evaluate_online(task, scene, seed, wrap):
        seen.append((task, scene.values, seed))
        env, policy = acting(model, seed=seed, horizon=8)
        with torch.no_grad():
            env.rollout(8, policy=wrap(policy), break_when_any_done=False)
        return parts.evaluate(task, scene, seed)

    parts.evaluate_online = evaluate_online
    (r,) = run_scenes(parts, _settings(scenes=[{"mass": 2.0}], online=True), tmp_path, progress=False)
    assert seen == [("toy/Reach", {"mass": 2.0}, 0)]  # the scene and seed of the evaluation before
    assert r["online"]["steps"] == r["online"]["units"] == 2 and r["adaptation"]["steps"] == 2  # units end at 1, 6
    assert r["after"]["world_model_loss"] != r["before"]["world_model_loss"]
    assert [c[3] for c in parts.evaluate.calls] == [False, True]  # before: the base model; online: the adapter
    assert not any("lora_" in n for n, _ in model.named_parameters())
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())
