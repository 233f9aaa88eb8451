"""Recipes: the schema, overrides, and the battery of bad recipes (one line, exit code 2)."""

import subprocess
import sys
from pathlib import Path

import pytest

from worldagen_rl.cli import main
from worldagen_rl.recipe import RecipeError, load_recipe, recipe_from_json, save_recipe

RECIPES = sorted(Path(__file__).resolve().parents[1].joinpath("recipes").rglob("*.yaml"))


def test_defaults_and_overrides():
    cfg = load_recipe(None, ["train.steps=7", "env.cameras=[agentview]", "model.units=2"])
    assert cfg.train.steps == 7 and list(cfg.env.cameras) == ["agentview"] and cfg.model.units == 2
    assert cfg.data.store == "runs/lift/demos"  # interpolated from run_name


def test_saved_recipe_reads_back(tmp_path):
    cfg = load_recipe(None, ["run_name=x", "optim.lr=0.002"])
    save_recipe(cfg, tmp_path / "recipe.json")
    again = recipe_from_json(tmp_path / "recipe.json")
    assert again.optim.lr == 0.002 and again.out_dir == "runs/x"


BAD = {
    "unknown key": ("model:\n  widht: 3\n", "model.widht"),
    "unknown group": ("modle:\n  width: 3\n", "modle"),
    "wrong type": ("train:\n  steps: many\n", "train.steps"),
    "n > m": ("model:\n  n: 4\n  m: 2\n", "model.n"),
    "bad choice": ("model:\n  mask: leaky\n", "model.mask"),
    "negative": ("data:\n  episodes: 0\n", "data.episodes"),
    "unknown env": ("env:\n  name: robosuite/Juggle\n", "env.name"),
    "unknown camera": ("env:\n  name: robosuite/Lift\n  cameras: [ceiling]\n", "env.cameras"),
    "not yaml": ("model: [unclosed\n", "not valid YAML"),
    "replan past the chunk": ("model:\n  m: 5\neval:\n  replan_interval: 6\n", "eval.replan_interval"),
    "replan zero": ("eval:\n  replan_interval: 0\n", "eval.replan_interval"),
    "ensemble without every step": ("eval:\n  replan_interval: 2\n  temporal_ensemble: 0.1\n", "eval.temporal_ensemble"),
    "bad attention": ("model:\n  attn_implementation: flash\n", "model.attn_implementation"),
    "negative ensemble": ("eval:\n  temporal_ensemble: -0.5\n", "eval.temporal_ensemble"),
    "missed grasps past one": ("data:\n  missed_grasps: 1.5\n", "data.missed_grasps"),
    "missed grasps on a task without them": ("env:\n  name: robosuite/Door\ndata:\n  missed_grasps: 0.5\n",
                                             "data.missed_grasps"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_recipe_one_line_exit_2(tmp_path, capsys, case):
    text, needle = BAD[case]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    code = main(["collect", str(path)])
    out = capsys.readouterr().out.strip()
    assert code == 2
    assert len(out.splitlines()) == 1, out
    assert needle in out and str(path) in out


def test_missing_recipe_file(capsys):
    assert main(["eval", "no/such/recipe.yaml"]) == 2
    assert "no such recipe file" in capsys.readouterr().out


def test_missing_store_is_named(tmp_path, capsys):
    assert main(["pretrain", f"data.store={tmp_path}/nothing", "logger.backend="]) == 2
    out = capsys.readouterr().out
    assert "data.store" in out and "worldagen collect" in out


def test_missing_task_store_of_a_multi_task_recipe_is_named(tmp_path, capsys):
    # collect writes one store per task under data.store; a missing one is named before any work
    (tmp_path / "robosuite_Lift").mkdir()
    (tmp_path / "robosuite_Lift" / "meta.json").write_text("{}")
    assert main(["pretrain", f"data.store={tmp_path}", "env.tasks=[robosuite/Lift,robosuite/Door]",
                 "logger.backend="]) == 2
    line = capsys.readouterr().out.strip()
    assert "data.store" in line and str(tmp_path / "robosuite_Door" / "meta.json") in line and "\n" not in line


def test_bad_override_syntax():
    with pytest.raises(RecipeError, match="expected key=value"):
        load_recipe(None, ["train.steps=3", "oops"])


def test_value_for_a_section_says_what_was_given():
    # "logger=csv" where logger is a section: the message shows the value, not a bare "ValidationError"
    with pytest.raises(RecipeError, match="LoggerConfig. value: csv"):
        load_recipe(None, ["logger=csv"])


def test_module_entry_point_exit_code():
    proc = subprocess.run([sys.executable, "-m", "worldagen_rl", "pretrain", "model.n=9"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "model.n" in proc.stdout


@pytest.mark.parametrize("path", RECIPES, ids=[str(p.relative_to(p.parents[1])) for p in RECIPES])
def test_every_shipped_recipe_validates(path):
    from worldagen_rl.recipe import check_env

    cfg = load_recipe(path)
    if cfg.env.name.startswith("calvin/"):
        # CALVIN's simulator is not wrapped (docs/calvin.md): only its pretraining recipe, which reads the store, ships
        assert path.name == "pretrain.yaml", f"{path}: needs a calvin env, which is not registered here"
    else:
        check_env(cfg, str(path))
