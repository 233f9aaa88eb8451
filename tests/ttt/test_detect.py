"""Shift detection: the threshold, AUROC and detection rates equal their direct computations."""

import itertools
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from worldagen_rl.ttt.detect import ShiftDetector, auroc, detection_report, episode_errors, scores_after


def _direct_auroc(pos, neg):
    pairs = list(itertools.product(pos, neg))
    return sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in pairs) / len(pairs)


def test_auroc_and_threshold_match_a_direct_computation():
    rng = np.random.default_rng(0)
    calm = np.round(rng.normal(0.010, 0.002, 200), 4)  # rounded: ties happen
    hot = np.round(rng.normal(0.013, 0.003, 120), 4)
    assert auroc(hot, calm) == pytest.approx(_direct_auroc(hot, calm), abs=1e-12)
    det = ShiftDetector(false_alarm=0.05).calibrate(calm)
    # the smallest calibration score with at most 5% of them (10 of 200) strictly above
    direct = min(t for t in calm if (calm > t).sum() <= 10)
    assert det.threshold == direct
    assert det.rate(calm) <= 0.05 and det.rate(hot) == pytest.approx((hot > direct).mean())
    assert auroc(calm, calm) == pytest.approx(0.5) and auroc([1.0], [0.0]) == 1.0


def test_report_after_k_units_and_the_decision():
    calm = [[0.010, 0.011, 0.009, 0.010]] * 10 + [[0.012, 0.010, 0.010, 0.011]] * 10
    shifted = {"light": [[0.011, 0.030, 0.030, 0.030]] * 8, "mass": [[0.010, 0.010, 0.011, 0.010]] * 8}
    report = detection_report(calm, shifted, units=(1, 2, 4))
    light = {r["units"]: r for r in report["rows"] if r["family"] == "light"}
    # after one unit light's first error (0.011) is below the 95% threshold (0.012): not yet
    assert light[1]["detection_rate"] == 0.0 and light[2]["detection_rate"] == 1.0
    assert light[2]["auroc"] == pytest.approx(_direct_auroc(scores_after(shifted["light"], 2), scores_after(calm, 2)))
    assert report["decides_after"] == {"light": 2, "mass": None}
    assert all(r["false_alarm_measured_on"] == "calibration" for r in report["rows"])
    held = detection_report(calm, shifted, units=(2,), in_distribution_test=[[0.02, 0.02]] * 4)
    assert held["rows"][0]["false_alarm_rate"] == 1.0 and held["rows"][0]["false_alarm_measured_on"] == "held-out"


def test_episode_errors_read_the_actors_key_and_drop_the_steps_without_a_prediction():
    rollout = TensorDict({("world", "error"): torch.tensor([math.nan, 0.2, math.nan, 0.3])}, [4])
    assert episode_errors(rollout) == pytest.approx([0.2, 0.3])
    with pytest.raises(KeyError, match="world step"):
        episode_errors(TensorDict({}, [4]))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="false_alarm"):
        ShiftDetector(false_alarm=0.0)
    with pytest.raises(RuntimeError, match="calibrate"):
        ShiftDetector().fires(0.1)
    with pytest.raises(ValueError, match="no finite"):
        ShiftDetector().calibrate([math.nan])


def test_calibrate_and_scene_score_read_the_first_units():
    from worldagen_rl.ttt.detect import calibrate, scene_score

    calm = [[0.01 * (e % 20 + 1), 5.0] for e in range(20)]  # the second unit must not count for units=1
    det = calibrate(calm, units=1)
    assert det.threshold == 0.19 and det.rate(s[0] for s in calm) <= 0.05  # one of 20 lies above it
    assert scene_score([[0.5], [0.1], [0.2, 9.0]], units=1) == 0.2
    assert math.isnan(scene_score([[]], units=1))


def test_a_rollout_of_the_acting_policy_carries_its_live_error():
    # the executor copies the world step's error into the step at which it plans, NaN elsewhere
    from _toy_ttt import SIZE, SMALL, encoder, make_env
    from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

    from worldagen_rl.models.config import tiny
    from worldagen_rl.models.worldagen import WorldAgen
    from worldagen_rl.transforms.history import UnitHistory
    from worldagen_rl.transforms.instruction import EncodeInstruction
    from worldagen_rl.transforms.multistep import UnitChunkExecutor

    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=SIZE, instruction_dim=encoder().dim, **SMALL)).eval()
    env = TransformedEnv(SerialEnv(1, [lambda: make_env(seed=1)]),
                         Compose(InitTracker(), EncodeInstruction(encoder()), UnitHistory(1, 5, 2)))
    with torch.no_grad():
        rollout = env.rollout(12, policy=UnitChunkExecutor(model.actor(world_step=True), n=1, m=5),
                              break_when_any_done=False)
    finite = torch.isfinite(rollout["world", "error"][0]).nonzero().flatten().tolist()
    assert finite == [1, 6, 11]  # units 1, 2, 3 start: the predictions of units 0, 1, 2 meet their frames
    assert len(episode_errors(rollout[0])) == 3


def test_detect_verb_help_and_bad_keys_are_one_line(capsys, tmp_path):
    from worldagen_rl.cli import main

    assert main(["detect", "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: worldagen detect") and "ttt.detect_units" in text and "ttt.scenes" in text
    for args, needle in (
        (["ttt.detect_unitz=3"], "ttt.detect_unitz"),
        (["ttt.detect_units=0", "ttt.scenes=[{mass: 2.0}]"], "ttt.detect_units: expected a positive integer, got 0"),
        ([], "ttt.scenes: expected at least one shift"),
        (["ttt.trigger=sometimes"], "ttt.trigger: expected one of ['always', 'never', 'auto'], got 'sometimes'"),
        (["ttt.online=true", "ttt.trigger=never"], "ttt.online: adapts while acting"),
    ):
        assert main(["detect", f"out_dir={tmp_path}/run", *args]) == 2, args
        line = capsys.readouterr().out.strip()
        assert "\n" not in line and needle in line, line


def test_detect_report_files(tmp_path):
    import json

    from worldagen_rl.ttt.detect import write_detect_report

    calm = [[0.010, 0.011, 0.009, 0.010]] * 20
    shifted = {"light": [[0.011, 0.030, 0.030, 0.030]] * 8, "mass": [[0.010, 0.010, 0.011, 0.010]] * 8}
    report = detection_report(calm, shifted, units=(1, 2, 4))
    table = write_detect_report({"tasks": {"toy/Reach": report}}, tmp_path / "detect")
    assert json.loads((tmp_path / "detect" / "detect.json").read_text())["tasks"]["toy/Reach"] == report
    assert (tmp_path / "detect" / "detect.md").read_text() == table + "\n"
    light = [line for line in table.splitlines() if "| light | 2 |" in line]
    assert light and "100.0%" in light[0] and light[0].endswith("| 8 | 1 |")  # 0.011 > 0.010 already after one unit


def test_finished_groups_are_kept_for_a_rerun_and_other_settings_play_again(tmp_path):
    from worldagen_rl.ttt.detect import _Played

    path = tmp_path / "detect" / "played.json"
    played = _Played(path, {"units": 8, "episodes": 2})
    played.add("robosuite/Lift calibration", [[0.01, 0.02], [0.03]])
    assert _Played(path, {"units": 8, "episodes": 2}).groups == {"robosuite/Lift calibration": [[0.01, 0.02], [0.03]]}
    assert _Played(path, {"units": 4, "episodes": 2}).groups == {}  # other settings: every group again


class _Policy:
    folder = "policy"
    weights_digest = "ab" * 32

    def error_unit(self, *, weighted=False):  # a policy trained with obs_norm="patch"
        return "loss_obs (0.1 x patch-normalised pixel MSE)" if weighted else "patch-normalised pixel MSE"


def _fake_errors(cfg, policy, task, seeds, *, shift=None, units=None, **kwargs):
    """Live errors that depend on the shift alone: a shifted scene's are higher from the second unit on."""
    high = 0.0 if shift is None else 0.02
    return [[0.01 + 0.0001 * (s % 7), 0.01 + high + 0.0001 * (s % 5)] + [0.01] * (units - 2) for s in seeds]


def test_detect_logs_its_auroc_figures_to_the_recipes_logger(tmp_path, monkeypatch):
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.ttt import detect

    monkeypatch.setattr(detect, "load_policy", lambda cfg: _Policy())
    monkeypatch.setattr(detect, "live_errors", _fake_errors)
    cfg = load_recipe(None, [f"out_dir={tmp_path}", "ttt.scenes=[{light: 0.4}]", "eval.episodes=20",
                             "logger.backend=csv"])
    payload = detect.run_detect(cfg, progress=False)
    scalars = tmp_path / "logs" / "detect" / "scalars" / "robosuite" / "Lift" / "light"
    logged = {int(s): float(v) for s, v in (line.split(",") for line in (scalars / "auroc.csv").read_text().split())}
    rows = payload["tasks"]["robosuite/Lift"]["rows"]
    assert logged == {r["units"]: pytest.approx(r["auroc"]) for r in rows} and logged[2] == 1.0
    assert (scalars / "detection_rate.csv").is_file()
    # the table names the unit of the live errors its thresholds are in: the policy's, unweighted
    assert "| threshold (patch-normalised pixel MSE) |" in (tmp_path / "detect" / "detect.md").read_text()
    # the finished groups are keyed on the policy's weights, not its folder
    played = __import__("json").loads((tmp_path / "detect" / "played.json").read_text())["settings"]
    assert played["policy"] == _Policy.weights_digest and played["recipe"]["eval.episodes"] == 20


def test_played_groups_of_another_policy_are_played_again_and_old_files_are_read_with_a_notice(tmp_path):
    from worldagen_rl.ttt.detect import _Played

    path = tmp_path / "played.json"
    old = {"units": 8, "episodes": 2, "policy": "runs/a/checkpoints/step-000600"}  # as files were written before
    _Played(path, old).add("robosuite/Lift calibration", [[0.01]])
    new = {"units": 8, "episodes": 2, "policy": "ab" * 32, "recipe": {}}
    with pytest.warns(UserWarning, match="played before detect keyed its episodes on the policy's weights"):
        assert _Played(path, new, legacy=old).groups == {"robosuite/Lift calibration": [[0.01]]}
    _Played(path, new).add("robosuite/Lift calibration", [[0.02]])
    assert _Played(path, {**new, "policy": "cd" * 32}, legacy=old).groups == {}  # another policy: played again


def test_played_groups_kept_before_the_backend_left_their_key_are_kept(tmp_path):
    from worldagen_rl.ttt.detect import _Played

    path = tmp_path / "played.json"
    now = {"units": 8, "episodes": 2, "policy": "ab" * 32, "recipe": {"eval.episodes": 2}}
    _Played(path, {**now, "recipe": {"eval.episodes": 2, "eval.backend": "local"}}).add("toy calibration", [[0.01]])
    assert _Played(path, now).groups == {"toy calibration": [[0.01]]}  # ray or local, the same episodes
