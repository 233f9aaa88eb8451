"""Recipes: the schema, overrides, and the battery of bad recipes (one line, exit code 2)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from worldagen_rl.cli import main
from worldagen_rl.recipe import RecipeError, load_recipe, save_recipe

# recipes/studies/ holds study files (a grid of recipes: tests/app/test_study.py loads them)
RECIPES = sorted(p for p in Path(__file__).resolve().parents[1].joinpath("recipes").rglob("*.yaml")
                 if "studies" not in p.parts)


def test_defaults_and_overrides():
    cfg = load_recipe(None, ["train.steps=7", "env.cameras=[agentview]", "model.units=2"])
    assert cfg.train.steps == 7 and list(cfg.env.cameras) == ["agentview"] and cfg.model.units == 2
    assert cfg.data.store == "runs/lift/demos"  # interpolated from run_name


def test_saved_recipe_reads_back(tmp_path):
    cfg = load_recipe(None, ["run_name=x", "optim.lr=0.002"])
    save_recipe(cfg, tmp_path / "recipe.json")
    again = load_recipe(tmp_path / "recipe.json")  # a saved recipe runs again as it is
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
    "approximate slide while re-planning": ("eval:\n  replan_interval: 2\n  approximate_slide: true\n",
                                            "eval.approximate_slide"),
    "bad attention": ("model:\n  attn_implementation: flash\n", "model.attn_implementation"),
    "negative ensemble": ("eval:\n  temporal_ensemble: -0.5\n", "eval.temporal_ensemble"),
    "missed grasps past one": ("data:\n  missed_grasps: 1.5\n", "data.missed_grasps"),
    "missed grasps on a task without them": ("env:\n  name: robosuite/Door\ndata:\n  missed_grasps: 0.5\n",
                                             "data.missed_grasps"),
    # NaN passes `< 0`; every float of the schema must be finite
    "nan learning rate": ("optim:\n  lr: .nan\n", "optim.lr: expected a finite number, got nan"),
    "infinite ttt learning rate": ("ttt:\n  lr: .inf\n", "ttt.lr: expected a finite number, got inf"),
    "nan loss weight": ("loss:\n  obs_weight: .nan\n", "loss.obs_weight"),
    "negative threads": ("train:\n  threads: -1\n", "train.threads: expected a non-negative integer, got -1"),
    "negative stop after success": ("data:\n  stop_after_success: -3\n", "data.stop_after_success"),
    "zero learning rate": ("optim:\n  lr: 0.0\n", "optim.lr: expected a positive number"),
    "zero gradient clip": ("optim:\n  clip_grad: 0.0\n", "optim.clip_grad"),
    "negative weight decay": ("optim:\n  weight_decay: -0.1\n", "optim.weight_decay"),
    "negative warm-up": ("optim:\n  warmup_steps: -1\n", "optim.warmup_steps"),
    "min lr ratio past one": ("optim:\n  min_lr_ratio: 2.0\n", "optim.min_lr_ratio"),
    "negative loss weight": ("loss:\n  gripper_weight: -1.0\n", "loss.gripper_weight"),
    "negative seed": ("data:\n  seed: -1\n", "data.seed"),
    "zero horizon": ("env:\n  horizon: 0\n", "env.horizon"),
    "zero model width": ("model:\n  width: 0\n", "model.width"),
    "dropout of one": ("model:\n  dropout: 1.0\n", "model.dropout"),
    "bad encoder kernel": ("model:\n  encoder_kernel: 5\n", "model.encoder_kernel"),
    "negative history": ("eval:\n  history: -1\n", "eval.history"),
    "negative videos": ("eval:\n  videos: -2\n", "eval.videos"),
    "negative max bad steps": ("train:\n  max_bad_steps: -1\n", "train.max_bad_steps"),
    "zero lora alpha": ("ttt:\n  alpha: 0\n", "ttt.alpha"),
    "ttt dropout past one": ("ttt:\n  dropout: 1.5\n", "ttt.dropout"),
    "negative explore noise": ("ttt:\n  explore_noise: -0.3\n", "ttt.explore_noise"),
    "guard leaving nothing to train on": ("ttt:\n  val_fraction: 0.5\n  guard_fraction: 0.5\n", "ttt.guard_fraction"),
    "guard with online adaptation": ("ttt:\n  guard_fraction: 0.25\n  online: true\n",
                                     "ttt.guard_fraction: the guard judges an adaptation made before acting"),
    "negative held-out episodes": ("ttt:\n  heldout_episodes: -1\n", "ttt.heldout_episodes"),
    "no ttt seeds": ("ttt:\n  seeds: []\n", "ttt.seeds"),
    "negative ttt seed": ("ttt:\n  seeds: [0, -1]\n", "ttt.seeds[1]"),
    "unknown ablation": ("ttt:\n  ablations: [ranks]\n", "ttt.ablations[0]"),
    "task given twice": ("env:\n  tasks: [robosuite/Lift, robosuite/Lift]\n", "env.tasks"),
    "camera given twice": ("env:\n  cameras: [agentview, agentview]\n", "env.cameras"),
    "empty store path": ("data:\n  store: ''\n", "data.store: expected a path"),
    "empty out_dir": ("out_dir: ''\n", "out_dir: expected a path"),
    # shifts are checked at recipe load, not after the model has loaded
    "unknown shift": ("env:\n  shift: {gravity: 2}\n", "env.shift.gravity: unknown shift 'gravity'"),
    "shift out of range": ("env:\n  shift: {light: 20}\n", "env.shift.light"),
    "shift not a number": ("env:\n  shift: {mass: heavy}\n", "env.shift.mass"),
    "shift range upside down": ("env:\n  shift: {mass: [2.0, 1.0]}\n", "env.shift.mass"),
    "bad scene mass": ("ttt:\n  scenes: [{mass: 2.0}, {mass: -3}]\n", "ttt.scenes[1].mass"),
    "unknown scene shift": ("ttt:\n  scenes: [{gravity: 2}]\n", "ttt.scenes[0].gravity"),
    # cameras the env cannot render together: refused before an env (or its workers) is built
    "two primary cameras": ("env:\n  cameras: [frontview, agentview]\n", "env.cameras: cameras=('frontview', 'agentview') names 2 primary"),
    "two fetch cameras for one slot": ("env:\n  name: gym/FetchReach\n  cameras: [head_camera_rgb, external_camera_0]\n",
                                       "env.cameras: cameras 'head_camera_rgb' and 'external_camera_0' of gym/FetchReach"),
    "batch not shared evenly by the tasks": ("env:\n  tasks: [robosuite/Lift, robosuite/Door]\ndata:\n  batch_size: 5\n",
                                            "data.batch_size: expected a multiple of the 2 tasks"),
    # an empty file used to run the full defaults without a word
    "empty file": ("", "empty recipe"),
    "comment-only file": ("# lift, but nothing set yet\n\n", "empty recipe"),
    "empty mapping": ("{}\n", "empty recipe"),
    "unparsable device": ("train:\n  device: gpu\n", "train.device: 'gpu' is not a device torch knows"),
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


def _settings(path: Path) -> list[str]:
    """A recipe file's lines without comments and blank lines."""
    import re

    lines = (re.sub(r"\s+#.*$", "", line).rstrip() for line in path.read_text().splitlines()
             if not line.lstrip().startswith("#"))
    return [line for line in lines if line.strip()]


def test_no_recipe_that_sets_a_value_equals_another_but_for_comments():
    # a value shared by several tasks lives once, in recipes/_base/; a file left with nothing but its
    # base: list (a task's stage that adds nothing to the shared one) names no value, so repeats none
    # two tasks that happen to train the same number of steps (train.steps: 1000, each its own figure)
    alike = {("fetch_reach", "lift")}
    seen = {}
    for path in RECIPES:
        settings = _settings(path)
        if all(line.startswith("base:") for line in settings):
            continue
        other = seen.setdefault(tuple(settings), path)
        assert other == path or (other.parent.name, path.parent.name) in alike, f"{path} equals {other} but for comments"


def test_every_numeric_key_of_the_schema_has_a_range():
    # "check every value before any work": a new numeric field must be given its range
    import dataclasses
    import typing

    from worldagen_rl import recipe

    def numeric(schema, prefix=""):
        for name, hint in typing.get_type_hints(schema).items():
            if dataclasses.is_dataclass(hint):
                yield from numeric(hint, f"{prefix}{name}.")
            elif hint is not bool and bool({int, float, list[int]} & {hint, *typing.get_args(hint)}):
                yield prefix + name

    ranged = set(recipe._POSITIVE + recipe._POSITIVE_NUMBERS + recipe._NON_NEGATIVE + recipe._SHARES
                 + recipe._DROPOUTS + recipe._OTHER_NUMBERS)
    assert sorted(set(numeric(recipe.Recipe)) - ranged) == []
    assert sorted(ranged - set(numeric(recipe.Recipe))) == []


@pytest.mark.parametrize("device, needle", [
    ("cuda", "this machine has no cuda device; expected cpu, got 'cuda'"),
    ("cuda:0", "this machine has no cuda device"),
    ("mps", "this machine has no mps device"),
])
def test_a_device_this_machine_lacks_is_refused_at_load(monkeypatch, capsys, device, needle):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    monkeypatch.setattr(torch.mps, "is_available", lambda: False, raising=False)
    assert main(["pretrain", f"train.device={device}"]) == 2
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "train.device" in line and needle in line


def test_a_gpu_index_past_the_count_is_refused(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    from worldagen_rl.recipe import check_device

    with pytest.raises(RecipeError, match=r"train.device: this machine has 1 cuda device\(s\) \(0..0\), got 'cuda:3'"):
        check_device(load_recipe(None, ["train.device=cuda:3"]), "x")
    check_device(load_recipe(None, ["train.device=cuda:0"]), "x")


def test_pretrain_itself_checks_the_device(monkeypatch, tmp_path):
    import torch

    from worldagen_rl.train.pretrain import pretrain

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    (tmp_path / "meta.json").write_text("{}")  # past the store check; the device is refused before the store opens
    with pytest.raises(RecipeError, match="train.device: this machine has no cuda device"):
        pretrain(load_recipe(None, [f"data.store={tmp_path}", "train.device=cuda", f"out_dir={tmp_path}/run"]))
    assert not (tmp_path / "run").exists()


def test_a_gpu_recipe_loads_and_reads_back_on_a_cpu_machine(tmp_path, monkeypatch):
    # only the verbs that train need the device: eval of a GPU run's recipe works here
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = load_recipe(None, ["train.device=cuda"])
    save_recipe(cfg, tmp_path / "recipe.json")
    assert load_recipe(tmp_path / "recipe.json").train.device == "cuda"


@pytest.mark.parametrize("verb", ["ttt", "ttt-ablations"])
def test_ttt_without_scenes_is_refused_before_the_model_loads(tmp_path, capsys, verb):
    assert main([verb, f"out_dir={tmp_path}/nothing", "logger.backend="]) == 2
    line = capsys.readouterr().out.strip()
    assert line == "worldagen: <overrides>: ttt.scenes: expected at least one shift (e.g. [{mass: 2.0}]), got none"


@pytest.mark.parametrize("verb, key", [("pretrain", "out_dir"), ("eval", "out_dir"), ("collect", "data.store"),
                                       ("quickstart", "data.store")])
def test_a_path_under_a_file_is_refused_before_any_work(tmp_path, capsys, verb, key):
    from worldagen_rl.cli import _quickstart_recipe

    where = _quickstart_recipe() if verb == "quickstart" else "<overrides>"  # the quickstart's own recipe
    taken = tmp_path / "taken"
    taken.write_text("")
    for target in (taken, taken / "run"):  # the file itself, or a folder to be made under it
        assert main([verb, f"{key}={target}", "logger.backend="]) == 2
        line = capsys.readouterr().out.strip()
        assert line == f"worldagen: {where}: {key}: {target}: {taken} is a file, expected a folder"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod")
def test_a_read_only_folder_is_refused(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert main(["collect", f"data.store={locked}/demos"]) == 2
        assert f"data.store: {locked}/demos: cannot write in {locked} (permission denied)" in capsys.readouterr().out
    finally:
        locked.chmod(0o700)


def test_a_read_only_parent_is_refused(tmp_path, capsys, monkeypatch):
    # as root chmod does not bite: the check asks os.access, so ask it to say no for the folder
    from worldagen_rl.recipe import check_writable

    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == locked else real(p, mode, **kw))
    with pytest.raises(RecipeError, match=rf"x.yaml: out_dir: {locked}/a/b: cannot write in {locked} \(permission denied\)"):
        check_writable(load_recipe(None, [f"out_dir={locked}/a/b"]), ["out_dir"], "x.yaml")
    check_writable(load_recipe(None, [f"out_dir={tmp_path}/a/b"]), ["out_dir"], "x.yaml")  # a writable parent
    assert main(["pretrain", f"out_dir={locked}/run", "logger.backend="]) == 2
    assert capsys.readouterr().out.strip() == (f"worldagen: <overrides>: out_dir: {locked}/run: "
                                               f"cannot write in {locked} (permission denied)")


def test_a_recipe_that_only_names_its_base_is_not_empty(tmp_path):
    (tmp_path / "base.yaml").write_text("train:\n  steps: 3\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\n")
    assert load_recipe(tmp_path / "child.yaml").train.steps == 3
    (tmp_path / "base.yaml").write_text("")
    with pytest.raises(RecipeError, match=f"{tmp_path / 'base.yaml'}: empty recipe"):
        load_recipe(tmp_path / "child.yaml")


def test_a_list_of_bases_merges_in_order_each_relative_to_the_file_naming_it(tmp_path):
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "train.yaml").write_text("train:\n  steps: 3\n  checkpoint_every: 3\n")
    (tmp_path / "shared" / "more.yaml").write_text("base: train.yaml\ntrain:\n  steps: 5\n")  # shared/train.yaml
    (tmp_path / "task.yaml").write_text("run_name: task\ntrain:\n  steps: 4\n")
    (tmp_path / "child.yaml").write_text("base: [task.yaml, shared/more.yaml]\ndata:\n  episodes: 7\n")
    cfg = load_recipe(tmp_path / "child.yaml")
    # the later base wins over the earlier, the file itself over both
    assert (cfg.run_name, cfg.train.steps, cfg.train.checkpoint_every, cfg.data.episodes) == ("task", 5, 3, 7)
    (tmp_path / "child.yaml").write_text("base: [shared/more.yaml, task.yaml]\n")
    assert load_recipe(tmp_path / "child.yaml").train.steps == 4


@pytest.mark.parametrize("base, message", [
    ("[task.yaml, nothing.yaml]", "base: no such recipe file {tmp}/nothing.yaml"),
    ("nothing.yaml", "base: no such recipe file {tmp}/nothing.yaml"),
    ("[task.yaml, 3]", "base: expected a recipe file or a list of them, got ['task.yaml', 3]"),
    ("[]", "base: expected a recipe file or a list of them, got []"),
    ("{a: b}", "base: expected a recipe file or a list of them, got {'a': 'b'}"),
])
def test_a_bad_base_is_one_line_naming_the_file_and_key(tmp_path, capsys, base, message):
    (tmp_path / "task.yaml").write_text("run_name: task\n")
    (tmp_path / "child.yaml").write_text(f"base: {base}\n")
    assert main(["collect", str(tmp_path / "child.yaml")]) == 2
    assert capsys.readouterr().out.strip() == f"worldagen: {tmp_path}/child.yaml: " + message.replace("{tmp}", str(tmp_path))


def test_a_loop_through_a_list_of_bases_is_named(tmp_path):
    (tmp_path / "a.yaml").write_text("base: [b.yaml]\n")
    (tmp_path / "b.yaml").write_text("base: [c.yaml, a.yaml]\n")
    (tmp_path / "c.yaml").write_text("run_name: c\n")
    with pytest.raises(RecipeError, match=f"^{tmp_path / 'a.yaml'}: base: the chain of base recipes loops$"):
        load_recipe(tmp_path / "a.yaml")


def test_a_folder_given_as_the_recipe_is_named(tmp_path, capsys):
    assert main(["collect", str(tmp_path)]) == 2
    assert capsys.readouterr().out.strip() == f"worldagen: {tmp_path}: a folder, expected a recipe file (.yaml)"


def test_an_unreadable_recipe_is_not_called_invalid_yaml(tmp_path, monkeypatch):
    # as root a chmod does not bite: make the read itself fail as it would for another user
    from omegaconf import OmegaConf

    path = tmp_path / "locked.yaml"
    path.write_text("train:\n  steps: 3\n")

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(OmegaConf, "load", denied)
    with pytest.raises(RecipeError, match=rf"^{path}: cannot read the recipe \(Permission denied\)$"):
        load_recipe(path)


@pytest.mark.parametrize("key", ["model.backbone_path", "model.encoder_path", "model.text_encoder_path"])
def test_a_model_file_that_does_not_exist_is_named_at_load(tmp_path, key):
    with pytest.raises(RecipeError, match=rf"<overrides>: {key}: no such file or folder {tmp_path}/nothing"):
        load_recipe(None, [f"{key}={tmp_path}/nothing"])


@pytest.mark.parametrize("override, key", [("ttt.frames=10", "ttt.frames"), ("env.horizon=12", "env.horizon")])
def test_ttt_explorations_too_short_for_a_window_are_refused_before_the_model_loads(tmp_path, capsys, override, key):
    # n=1, m=5, 3 units: a window needs 20 steps of one trajectory
    assert main(["ttt", f"out_dir={tmp_path}/nothing", "ttt.scenes=[{mass: 2.0}]", override]) == 2
    line = capsys.readouterr().out.strip()
    assert line == (f"worldagen: <overrides>: {key}: an exploration window of 3 units (n=1, m=5) needs 20 steps "
                    f"of one trajectory, got {override}")


QUICKSTART = Path(__file__).resolve().parents[1] / "recipes" / "lift" / "quickstart.yaml"


def test_the_quickstart_recipe_holds_the_settings_the_readme_reports():
    # the figures the README reports were trained with these; a change here is a new quickstart
    cfg = load_recipe(QUICKSTART)
    assert (cfg.env.name, cfg.data.episodes, cfg.train.steps, cfg.data.batch_size, cfg.eval.episodes) == (
        "robosuite/Lift", 100, 600, 64, 50)
    assert cfg.data.random_start and cfg.data.missed_grasps == 0.5 and cfg.data.context_actions == "executed"
    assert (cfg.model.preset, cfg.model.resampler_tokens, cfg.model.encoder_kernel) == ("tiny", 16, 3)


def test_every_setting_of_the_quickstart_recipe_says_what_it_is_for():
    import yaml

    lines = QUICKSTART.read_text().splitlines()
    settings = [line for line in lines if line.startswith("  ") and not line.lstrip().startswith("#")]
    assert settings and all("  # " in line for line in settings), [l for l in settings if "  # " not in l]
    assert set(yaml.safe_load(QUICKSTART.read_text())) == {"base", "data", "model", "train", "logger"}


def test_the_model_group_is_worldagen_configs_own_fields_and_defaults():
    """One schema, one place for defaults: every model key is a WorldAgenConfig field with its default."""
    import dataclasses

    from worldagen_rl.models.config import PRESET_VALUES, WorldAgenConfig, paper, tiny
    from worldagen_rl.recipe import MODEL_FROM_DATA, ModelConfig
    from worldagen_rl.train.factory import model_config

    config_fields = {f.name: f.default for f in dataclasses.fields(WorldAgenConfig)}
    recipe_fields = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    assert recipe_fields.keys() - config_fields.keys() == {"preset", "text_encoder_path"}
    assert config_fields.keys() - recipe_fields.keys() == set(MODEL_FROM_DATA)
    assert all(recipe_fields[k] == config_fields[k] for k in recipe_fields.keys() & config_fields.keys())
    sizes = dict(cameras=("image", "wrist_image"), state_dim=7, action_dim=7, instruction_dim=3)
    assert model_config(load_recipe(None, []), **sizes) == tiny(**sizes)
    # a preset's values start the recipe; the recipe's own keys win over them
    cfg = load_recipe(None, ["model.preset=paper", "model.depth=2", "model.text_encoder=learned", "env.size=224"])
    assert cfg.model.width == PRESET_VALUES["paper"]["width"] and cfg.model.depth == 2
    assert model_config(cfg, **sizes) == paper(depth=2, text_encoder="learned", image_size=224, **sizes)
