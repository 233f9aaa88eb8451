"""ttt.identity: what each kept TTT result depends on, declared once on the recipe's fields, and its keys."""

import dataclasses
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

from worldagen_rl.io import json_digest
from worldagen_rl.recipe import KEPT_RESULTS, EvalConfig, Recipe, TTTConfig, load_recipe, read_by
from worldagen_rl.ttt.identity import (
    DEPENDS_ON, READ_BY, adaptation_key, before_key, calibration_key, depends, recipe_values, scene_key, scene_kinds,
    scene_record,
)
from worldagen_rl.ttt.loop import calibrated_detector
from worldagen_rl.ttt.settings import TTTSettings

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
#: the keys the hand-kept lists (DEPENDS_ON, _NOT_READ in ttt/loop.py before the split) gave, per recipe
GOLDEN = json.loads((HERE / "identity_keys.json").read_text())


@pytest.mark.parametrize("row", GOLDEN["rows"], ids=lambda row: " ".join(row["overrides"]) or "defaults")
def test_every_key_is_the_one_the_hand_kept_lists_gave(row):
    """Declared on the fields, the keys of the figures before, the adaptation (both kinds), the calibration and
    what a scene file records come out byte-identical, so every kept result stays found."""
    policy = GOLDEN["policy"]
    cfg = load_recipe(None, row["overrides"])
    settings, recipe = TTTSettings.from_recipe(cfg), recipe_values(cfg)
    before = before_key(cfg, policy)
    assert before == row["before"]
    assert scene_key(settings, policy, before, recipe) == row["online" if settings.online else "adaptation"]
    for kind in ("adaptation", "online"):
        assert adaptation_key(settings, row["base"], kind) == row[kind]
    assert calibration_key(policy, settings, recipe) == row["calibration"]
    assert list(scene_kinds(settings)) == row["kinds"]
    assert json_digest(scene_record(settings, policy, recipe))[:12] == row["record"]
    assert json_digest(recipe)[:12] == row["recipe_values"]


def test_every_ttt_setting_says_which_kept_results_read_it():
    """A new ``ttt`` field must declare what reads it (``read_by()``: nothing), else a result kept under its old
    value would be reused silently; env and eval keys inherit their group's unless they declare their own."""
    undeclared = [f.name for f in dataclasses.fields(TTTConfig) if "read_by" not in f.metadata]
    assert undeclared == []
    groups = {f.name: f.metadata.get("read_by") for f in dataclasses.fields(Recipe)}
    assert groups["env"] == groups["eval"] == ("before", "calibration") and groups["ttt"] is None
    for f in dataclasses.fields(EvalConfig):
        assert READ_BY.get(f"eval.{f.name}", ()) == f.metadata.get("read_by", groups["eval"])
    assert "eval.workers" not in READ_BY and READ_BY["eval.episodes"] == ("before", "calibration")
    assert set(DEPENDS_ON) == set(KEPT_RESULTS) and "ttt.lr" in DEPENDS_ON["online"]
    assert not any(key.startswith(("model.", "train.", "optim.", "loss.")) for key in READ_BY)


def test_a_field_read_by_an_unknown_result_is_refused_where_it_is_declared():
    with pytest.raises(ValueError, match="'befor' is not a kept TTT result"):
        read_by("befor")
    with pytest.raises(ValueError, match="'adapted' is not a kept result"):
        depends(["adapted"], TTTSettings(), {})


def test_a_setting_changes_the_keys_of_the_results_that_read_it_and_no_others():
    cfg = load_recipe(None)
    settings, recipe = TTTSettings.from_recipe(cfg), recipe_values(cfg)
    key = scene_key(settings, "p", before_key(cfg, "p"), recipe)
    # read by the adaptation: its key changes, the figures before do not
    other = load_recipe(None, ["ttt.patience=3"])
    assert before_key(other, "p") == before_key(cfg, "p")
    assert scene_key(TTTSettings.from_recipe(other), "p", before_key(other, "p"), recipe) != key
    # read by none: nothing changes
    other = load_recipe(None, ["ttt.grid_frames=2", "ttt.heldout_dir=/elsewhere", "eval.videos=0"])
    assert before_key(other, "p") == before_key(cfg, "p")
    assert scene_key(TTTSettings.from_recipe(other), "p", before_key(other, "p"), recipe_values(other)) == key


def _committed_calibrations():
    return sorted((ROOT / "docs" / "results").rglob("calibration.json"))


@pytest.mark.parametrize("path", _committed_calibrations(), ids=lambda p: str(p.parent.parent.relative_to(ROOT)))
def test_a_rerun_of_a_committed_auto_run_calibrates_nothing_again(path, tmp_path):
    """Each committed ``calibration.json`` is read back for its run's units: no calibration episode is played and
    the threshold is the committed one (the entries predate their key: kept on their units, with a notice)."""
    shutil.copy(path, tmp_path / "calibration.json")
    committed = json.loads(path.read_text())
    cfg = load_recipe(ROOT / "recipes" / "lift" / "ttt_quickstart.yaml", ["ttt.trigger=auto", "eval.policy=POLICY"])

    def calibration(task, units):
        raise AssertionError(f"{path}: {task} calibrated again")

    parts = SimpleNamespace(calibration=calibration, policy_digest="0" * 64, recipe=recipe_values(cfg))
    for task, entry in committed.items():
        with pytest.warns(UserWarning, match="from before calibrations recorded their policy"):
            detector = calibrated_detector(parts, TTTSettings.from_recipe(cfg), tmp_path, task)
        assert detector.threshold == entry["threshold"]
    assert json.loads((tmp_path / "calibration.json").read_text()) == committed  # nothing rewritten
    assert len(_committed_calibrations()) >= 6


def test_a_setting_added_after_results_were_kept_enters_their_keys_only_when_set():
    """``env.mesh_cells`` is newer than the kept Lift results: at its default (None) every key is as it was,
    set it is read by the figures before TTT and the calibration like the rest of the env group."""
    plain, set_ = load_recipe(None), load_recipe(None, ["env.name=libero/libero_object/0", "env.mesh_cells=32"])
    named = load_recipe(None, ["env.name=libero/libero_object/0"])
    assert "env.mesh_cells" not in recipe_values(plain) and recipe_values(set_)["env.mesh_cells"] == 32
    assert before_key(named, "p") != before_key(set_, "p")
    assert READ_BY["env.mesh_cells"] == ("before", "calibration") and "eval.backend" not in READ_BY


def test_the_guard_is_read_by_the_adaptation_alone_and_only_where_it_is_on():
    settings = lambda *o: TTTSettings.from_recipe(load_recipe(None, list(o)))  # noqa: E731
    assert READ_BY["ttt.guard_fraction"] == ("adaptation",)
    assert "ttt.guard_fraction" not in recipe_values(load_recipe(None))  # off: the kept keys as they were
    on = settings("ttt.guard_fraction=0.25")
    assert adaptation_key(on, "k") != adaptation_key(settings(), "k")
    assert before_key(load_recipe(None, ["ttt.guard_fraction=0.25"]), "p") == before_key(load_recipe(None), "p")
