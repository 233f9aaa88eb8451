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
