"""TTT on demand (``ttt.trigger``): never changes nothing, auto adapts only where the detector fires."""

import json
import math

import pytest
import torch
from test_loop import _parts, _settings, toy  # noqa: F401  (the toy model, env and held-out windows)

from worldagen_rl.envs.shifts import make_shift
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.ttt.adapt import observation_loss
from worldagen_rl.ttt.detect import calibrate, scene_score, scores_after
from worldagen_rl.ttt.loop import calibrated_detector, run_scenes

UNITS = 3
#: in-distribution live errors: 40 episodes around 0.010 (what calibration sees)
CALM = [[0.010 + 0.0001 * ((7 * e + u) % 13) for u in range(UNITS)] for e in range(40)]


class Spy:
    """Counts the calls of a part and answers with ``answer(*args)``."""

    def __init__(self, answer):
        self.answer, self.calls = answer, []

    def __call__(self, *args):
        self.calls.append(args)
        return self.answer(*args)


def _evaluate(model, heldout):
    def evaluate(task, scene, seed):
        loss = observation_loss(WorldAgenLoss(model), heldout)
        return {"success": float(loss < 0.02), "success_low": 0.0, "success_high": 1.0, "episodes": 1,
                "chain_length": 0.0}
    return evaluate


def _auto_parts(toy_parts, model, heldout):
    """Toy parts whose probe errors are the calibration's in an unshifted scene, ten times them in a shifted one."""
    parts = toy_parts
    parts.evaluate = _evaluate(model, heldout)  # takes an unshifted scene (None) too
    parts.calibration = Spy(lambda task, units: [e[:units] for e in CALM])
    parts.probe = Spy(lambda task, scene, seed, units: [[v * (10.0 if scene is not None else 1.0) for v in e[:units]]
                                                       for e in CALM[5:11]])
    parts.explore_env = Spy(parts.explore_env)
    return parts


def test_never_leaves_every_figure_as_a_run_without_ttt(toy, tmp_path):
    model, make_env, heldout = toy
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    parts = _parts(model, make_env, heldout)
    parts.explore_env = Spy(parts.explore_env)
    (never,) = run_scenes(parts, _settings(scenes=[{"mass": 2.0}], trigger="never"), tmp_path / "never",
                          progress=False)
    # a run without TTT: the evaluation and the held-out loss of the pretrained model
    plain = {"success": None, "success_low": None, "success_high": None, "episodes": None, "chain_length": None,
             "world_model_loss": observation_loss(WorldAgenLoss(model), heldout), "world_model_loss_rollouts": None,
             "unstable": None, "per_episode": None}
    plain.update(parts.evaluate("toy/Reach", make_shift({"mass": 2.0}, seed=0), 0))
    assert json.dumps(never["after"]) == json.dumps(never["before"]) == json.dumps(plain)
    assert never["triggered"] is False and never["adaptation"]["steps"] == 0 and never["adapter_file"] is None
    assert parts.explore_env.calls == [] and not (tmp_path / "never" / "adapters").exists()
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())
    # and "before" is what an adapting run measures before it adapts
    (always,) = run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}]), tmp_path / "always",
                           progress=False)
    assert json.dumps(always["before"]) == json.dumps(never["after"]) and always["triggered"] is True


def test_auto_adapts_the_shifted_scene_and_leaves_the_unshifted_one(toy, tmp_path):
    model, make_env, heldout = toy
    parts = _auto_parts(_parts(model, make_env, heldout), model, heldout)
    settings = _settings(scenes=[{}, {"mass": 2.0}], trigger="auto", detect_units=UNITS)
    calm, shifted = run_scenes(parts, settings, tmp_path, progress=False)

    threshold = calibrate(CALM, UNITS).threshold
    assert calm["triggered"] is False and calm["detection"]["threshold"] == threshold
    assert calm["detection"]["score"] == scene_score(CALM[5:11], UNITS) <= threshold
    assert json.dumps(calm["after"]) == json.dumps(calm["before"]) and calm["adapter_file"] is None
    assert shifted["triggered"] is True and shifted["detection"]["score"] > threshold
    assert shifted["adaptation"]["steps"] == 1 and shifted["after"] != shifted["before"]
    # exploration ran for the shifted scene alone; only its adapter was saved
    assert [c[1] is not None for c in parts.explore_env.calls] == [True]
    (saved,) = (tmp_path / "adapters").glob("*.safetensors")
    assert str(saved) == shifted["adapter_file"] and saved.name.startswith(f"{shifted['scene']}--")
    # calibrated once for the run, on the units the trigger judges
    assert parts.calibration.calls == [("toy/Reach", UNITS)]
    assert [c[3] for c in parts.probe.calls] == [UNITS, UNITS]
    table = (tmp_path / "calibration.json").read_text()
    assert json.loads(table)["toy/Reach"]["threshold"] == threshold
    # a scene that fires adapts exactly as trigger=always adapts it
    (always,) = run_scenes(_parts(model, make_env, heldout), _settings(scenes=[{"mass": 2.0}]), tmp_path / "always",
                           progress=False)
    assert json.dumps(always["after"]) == json.dumps(shifted["after"])
    assert always["adaptation"]["loss_obs"] == shifted["adaptation"]["loss_obs"]


def test_calibration_threshold_is_the_direct_computation_and_is_kept_for_the_run(toy, tmp_path):
    errors = [[0.01 * ((3 * e) % 17), 0.02, 0.005 * (e % 5)] for e in range(60)]
    scores = [sum(e[:2]) / 2 for e in errors]
    assert scores_after(errors, 2) == pytest.approx(scores)
    allowed = math.floor(0.05 * len(scores))  # at most 5% of in-distribution episodes above it
    direct = min(t for t in scores if sum(s > t for s in scores) <= allowed)
    assert calibrate(errors, 2).threshold == direct

    model, make_env, heldout = toy
    parts = _parts(model, make_env, heldout)
    parts.calibration = Spy(lambda task, units: [e[:units] for e in errors])
    settings = _settings(trigger="auto", detect_units=2)
    first = calibrated_detector(parts, settings, tmp_path, "toy/Reach")
    again = calibrated_detector(parts, settings, tmp_path, "toy/Reach")  # a resumed run: read back, not rolled out
    assert first.threshold == again.threshold == direct and len(parts.calibration.calls) == 1
    calibrated_detector(parts, _settings(trigger="auto", detect_units=3), tmp_path, "toy/Reach")
    assert len(parts.calibration.calls) == 2  # other units: calibrated again


def test_the_calibration_is_keyed_on_the_policy_and_an_old_one_is_read_with_a_notice(tmp_path):
    from types import SimpleNamespace

    calls = []

    def calibration(task, units):
        calls.append(task)
        return CALM

    settings = _settings(trigger="auto", detect_units=UNITS)
    parts = SimpleNamespace(calibration=calibration, policy_digest="ab" * 32, recipe={"eval.episodes": 40})
    threshold = calibrated_detector(parts, settings, tmp_path, "toy/Reach").threshold
    assert calls == ["toy/Reach"]
    assert calibrated_detector(parts, settings, tmp_path, "toy/Reach").threshold == threshold and len(calls) == 1
    # another policy (the folder retrained in place), or other episodes: calibrated again
    calibrated_detector(SimpleNamespace(**{**vars(parts), "policy_digest": "cd" * 32}), settings, tmp_path, "toy/Reach")
    calibrated_detector(SimpleNamespace(**{**vars(parts), "recipe": {"eval.episodes": 4}}), settings, tmp_path,
                        "toy/Reach")
    assert len(calls) == 3
    # an entry written before entries had a key (docs/results/ttt_lift): kept on its units, with one line
    path = tmp_path / "calibration.json"
    saved = json.loads(path.read_text())
    del saved["toy/Reach"]["key"]
    path.write_text(json.dumps(saved))
    with pytest.warns(UserWarning, match="from before calibrations recorded their policy") as said:
        calibrated_detector(parts, settings, tmp_path, "toy/Reach")
    assert len(calls) == 3 and len(said) == 1
