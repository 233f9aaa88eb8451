"""The worldagen command's verbs that need no recipe."""

import json
import re
from pathlib import Path

import pytest

from worldagen_rl import cli
from worldagen_rl.cli import VERBS, main


def test_envs_lists_every_registered_env(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for name in ("robosuite/Lift", "robosuite/PickPlace", "gym/FetchPickAndPlace", "gym/FrankaKitchen"):
        assert name in out
    assert "lift the red cube" in out and "agentview" in out


def test_unknown_verb_is_exit_2(capsys):
    assert main(["juggle"]) == 2
    assert "unknown verb 'juggle'" in capsys.readouterr().out


def test_help_lists_the_verbs(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for verb in ("collect", "pretrain", "eval", "ttt", "quickstart", "model-info", "convert", "bench"):
        assert verb in out


def test_model_info_prints_counts(capsys):
    assert main(["model-info", "tiny"]) == 0
    out = capsys.readouterr().out.lower()
    assert "param" in out and "flop" in out


def test_convert_names_a_missing_source(tmp_path, capsys):
    code = main(["convert", str(tmp_path / "nothing"), str(tmp_path / "dest"), "--format", "calvin"])
    out = capsys.readouterr().out.strip()
    assert code in (1, 2) and len(out.splitlines()) == 1 and "nothing" in out


def test_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    import torch

    from worldagen_rl.train.checkpoint import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "run", step=1, model=torch.nn.Linear(2, 2))
    (ckpt / "config.json").write_text("{not json")
    code = main(["eval", f"out_dir={tmp_path}/run", "eval.episodes=1"])
    out = capsys.readouterr().out.strip()
    assert code == 1 and len(out.splitlines()) == 1 and str(ckpt / "config.json") in out


def test_a_file_system_fault_during_a_run_is_one_line(monkeypatch, capsys):
    # past the checks before the run (a folder made read-only meanwhile): the OS error, no traceback
    import worldagen_rl.cli as cli

    def fail(*args, **kwargs):
        raise PermissionError(13, "Permission denied", "/runs/lift/eval")

    monkeypatch.setattr(cli, "_run_recipe_verb", fail)
    assert main(["pretrain", "logger.backend="]) == 2
    assert capsys.readouterr().out.strip() == "worldagen: [Errno 13] Permission denied: '/runs/lift/eval'"


def _fake_run(run, *, action_dim=4, state_dim=4, size=32, drop=None, width=32, cameras=("image",), units=3,
              **config_fields):
    """A run folder holding one checkpoint of a tiny model, a policy folder (as pretraining writes them).

    ``config_fields`` go to its WorldAgenConfig (``n=2``, ``obs_weight=0.2``...).
    """
    import torch

    from worldagen_rl.models import WorldAgen, tiny
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.train.checkpoint import save_checkpoint

    config = tiny(depth=1, width=width, heads=2, kv_heads=2, head_dim=16, mlp_width=64, image_size=size, units=units,
                  cameras=tuple(cameras), action_dim=action_dim, state_dim=state_dim, instruction_dim=3,
                  **config_fields)
    stats = {k: {s: torch.zeros(d) for s in ("min", "max", "mean", "std")}
             for k, d in (("observation/state", state_dim), ("action", action_dim))}
    policy = WorldAgenPolicy(WorldAgen(config), stats=stats, vocabulary=["reach"])
    ckpt = save_checkpoint(run, step=1, model=policy.model, files=policy.metadata_files(step=1))
    if drop:
        (ckpt / drop).unlink()
    return ckpt


def test_a_checkpoint_of_another_action_size_is_refused_before_rolling_out(tmp_path, capsys):
    ckpt = _fake_run(tmp_path / "run")  # FetchReach's sizes: 4-d actions and states
    code = main(["eval", f"out_dir={tmp_path}/run", "env.name=robosuite/Lift", "env.size=32", "eval.episodes=1"])
    line = capsys.readouterr().out.strip()
    assert code == 2 and "\n" not in line
    assert line == (f"worldagen: {ckpt}: trained with 4-d actions and 4-d states; "
                    "env.name robosuite/Lift has 7-d actions and 7-d states")


def test_a_checkpoint_of_another_image_size_is_refused(tmp_path, capsys):
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7, size=32)
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=64", "eval.episodes=1"]) == 2
    assert capsys.readouterr().out.strip() == f"worldagen: {ckpt}: trained on 32 px images; env.size is 64"


def test_a_policy_folder_without_a_file_names_the_file(tmp_path, capsys):
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7, drop="stats.json")
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "eval.episodes=1"]) == 1
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"worldagen: CheckpointError: {ckpt / 'stats.json'}: no such file")


def test_a_truncated_checkpoint_says_so_not_that_it_does_not_match(tmp_path, capsys):
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7)
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:500])
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "eval.episodes=1"]) == 1
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"worldagen: CheckpointError: {weights}: unreadable safetensors file")
    assert "does not match" not in line and "\n" not in line


def test_weights_of_another_model_name_the_tensors(tmp_path, capsys):
    import json

    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7, width=64)
    meta = json.loads((ckpt / "config.json").read_text())
    meta["width"] = 32  # the config no longer matches the weights
    (ckpt / "config.json").write_text(json.dumps(meta))
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "eval.episodes=1"]) == 1
    line = capsys.readouterr().out.strip()
    assert f"{ckpt / 'model.safetensors'}: does not match the model: " in line
    assert " of another shape, file vs model (type_embedding [6, 64] vs [6, 32], " in line and "\n" not in line


def test_model_info_of_an_unknown_preset_lists_the_presets(capsys):
    assert main(["model-info", "huge"]) == 2
    assert capsys.readouterr().out.strip() == "worldagen: model-info: unknown preset 'huge'; expected one of paper, tiny"


@pytest.mark.parametrize("argv, needle", [
    (["convert", "src"], "worldagen: convert: the following arguments are required: dest, --format"),
    (["convert", "src", "dest", "--format", "rlds"], "worldagen: convert: argument --format: invalid choice: 'rlds'"),
    (["convert", "src", "dest", "--format", "calvin", "--image-size", "32.5"], "invalid int value: '32.5'"),
    (["convert", "src", "dest", "--format", "calvin", "--image-size", "0"], "--image-size: expected a positive number"),
    (["model-info", "tiny", "paper"], "worldagen: model-info: unrecognized arguments: paper"),
])
def test_a_usage_error_is_one_line_exit_2(capsys, argv, needle):
    assert main(argv) == 2
    captured = capsys.readouterr()
    line = captured.out.strip()
    assert line.startswith("worldagen: ") and needle in line and "\n" not in line and not captured.err


def test_a_missing_checkpoint_is_named_before_the_envs_load(tmp_path, capsys):
    assert main(["eval", f"eval.checkpoint={tmp_path}/nothing"]) == 2
    assert capsys.readouterr().out.strip() == f"worldagen: <overrides>: eval.checkpoint: no such checkpoint {tmp_path}/nothing"


@pytest.mark.parametrize("verb", ["collect", "pretrain", "eval", "ttt", "ttt-ablations", "quickstart"])
def test_verb_help_lists_its_recipe_keys_with_type_default_and_meaning(capsys, verb):
    # --help after a verb used to be read as a recipe path ("no such recipe file")
    assert main([verb, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: worldagen {verb} [RECIPE.yaml]")
    rows = {line.split()[0]: line.split(None, 3)[1:] for line in out.splitlines() if line.startswith("  ")}
    assert rows["env.size"] == ["int", "64", "image height and width"]
    assert ("optim.lr" in rows) == (verb in ("pretrain", "quickstart"))
    assert ("ttt.rank" in rows) == verb.startswith("ttt")
    assert all(len(r) == 3 for r in rows.values()), "every key has a type, a default and one line of help"


@pytest.mark.parametrize("verb, logs", [("collect", False), ("pretrain", True), ("eval", True), ("ttt", True),
                                        ("ttt-ablations", True), ("detect", True), ("quickstart", True)])
def test_verb_help_lists_the_logger_keys_of_the_verbs_that_log(capsys, verb, logs):
    """eval, ttt, ttt-ablations and detect log to logger.backend (make_logger) and did not say so; collect does not log."""
    lines = _help_lines(verb, capsys)
    rows = {line.split()[0] for line in lines if line.startswith("  ")}
    if logs:
        assert {"logger.backend", "logger.project"} <= rows
        assert "mlflow" in next(line for line in lines if line.startswith("  logger.backend"))
    else:
        assert not {k for k in rows if k.startswith("logger.")}


def _help_lines(verb, capsys):
    capsys.readouterr()
    assert main([verb, "--help"]) == 0
    return capsys.readouterr().out.splitlines()


def test_pretrain_help_lists_the_eval_keys_its_evaluation_while_training_reads(capsys):
    rows = {line.split()[0] for line in _help_lines("pretrain", capsys) if line.startswith("  ")}
    assert {"eval.split", "eval.seed", "eval.workers", "eval.replan_interval", "train.eval_every"} <= rows
    assert not {"eval.policy", "eval.adapter", "eval.episodes", "eval.videos"} & rows


@pytest.mark.parametrize("verb", ["pretrain", "eval", "ttt"])
def test_a_logger_backend_whose_package_is_missing_stops_before_any_work(tmp_path, capsys, monkeypatch, verb):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mlflow" else real(name, *a))
    argv = [verb, "logger.backend=mlflow", f"out_dir={tmp_path}/run", f"data.store={tmp_path}/store",
            f"ttt.heldout_dir={tmp_path}/heldout", "ttt.scenes=[{mass: 2.0}]"]
    assert main(argv) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: <overrides>: logger.backend: mlflow needs the mlflow package, which is not installed here: "
        "pip install mlflow (or logger.backend=csv, or logger.backend= for no logger)")
    assert not any(tmp_path.iterdir()), "nothing written"


def test_quickstart_without_a_recipe_runs_recipes_lift_quickstart_yaml(capsys):
    import yaml
    from worldagen_rl.recipe import load_recipe, recipe_dict

    shipped = recipe_dict(load_recipe("recipes/lift/quickstart.yaml"))
    assert main(["quickstart", "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == shipped
    assert main(["quickstart", "train.steps=7", "--print-config"]) == 0  # overrides go over it
    assert yaml.safe_load(capsys.readouterr().out) == {**shipped, "train": {**shipped["train"], "steps": 7}}
    # a recipe given replaces it, overrides still apply
    assert main(["quickstart", "recipes/lift/pretrain.yaml", "model.m=4", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["resampler_tokens"] == 4 and printed["model"]["m"] == 4  # the tiny preset's 4, not the file's 16


def test_quickstart_reads_its_settings_from_the_file_alone(tmp_path, monkeypatch, capsys):
    # nothing is added in code: a setting changed in the file is the quickstart's
    import yaml

    import worldagen_rl.app.jobs as jobs

    edited = tmp_path / "quickstart.yaml"
    edited.write_text(f"base: {jobs.quickstart_recipe()}\nmodel:\n  resampler_tokens: 8\n")
    monkeypatch.setattr(jobs, "quickstart_recipe", lambda: edited)
    assert main(["quickstart", "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["model"]["resampler_tokens"] == 8
    assert main(["quickstart", "--help"]) == 0
    assert f"default (from {edited})" in capsys.readouterr().out


def test_quickstart_help_shows_its_recipes_values(capsys):
    import re

    def rows(verb):
        assert main([verb, "--help"]) == 0
        out = capsys.readouterr().out
        return out, {r[0]: r[1:] for r in (re.split(r"\s{2,}", line.strip()) for line in out.splitlines()
                                           if line.startswith("  "))}

    out, quickstart = rows("quickstart")
    assert "recipe keys (key, type, default (from recipes/lift/quickstart.yaml), meaning):" in out
    assert quickstart["model.resampler_tokens"][:2] == ["int", "16"]
    assert quickstart["data.missed_grasps"][1] == "0.5" and quickstart["env.cameras"][1] == "[]"
    assert rows("pretrain")[1]["model.resampler_tokens"][:2] == ["int", "4"]  # the schema's: WorldAgenConfig's


def test_every_schema_key_has_help():
    from worldagen_rl.recipe import recipe_keys

    assert [key for key, _, _, text in recipe_keys() if not text] == []


def test_print_config_prints_the_resolved_recipe_and_stops(tmp_path, capsys):
    import yaml

    recipe = tmp_path / "r.yaml"
    recipe.write_text("run_name: demo\nmodel:\n  m: 4\n")
    assert main(["pretrain", str(recipe), "train.steps=7", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["out_dir"] == "runs/demo" and printed["data"]["store"] == "runs/demo/demos"  # resolved
    assert printed["model"]["m"] == 4 and printed["train"]["steps"] == 7
    assert not Path("runs/demo").exists(), "nothing is run"
    # a bad recipe is still refused
    assert main(["pretrain", "model.n=9", "--print-config"]) == 2


def test_an_unknown_option_is_one_line(capsys):
    assert main(["eval", "--fast"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: eval: unknown option '--fast'; expected a recipe, key=value, --help or --print-config")


def test_clip_without_its_folder_is_refused_before_the_store_opens(tmp_path, capsys):
    assert main(["pretrain", "model.text_encoder=clip", f"data.store={tmp_path}/nothing"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: <overrides>: model.text_encoder_path: the clip text encoder needs a local CLIP folder, got none")


@pytest.mark.parametrize("override, needle", [
    ("model.m=3", "recipe: model.m: 3, but the policy {ckpt} has m=5 (leave model.m unset to act with the policy's)"),
    ("model.text_encoder=minilm", "recipe: model.text_encoder: 'minilm', but the policy {ckpt} has "
                                  "text_encoder='learned' (leave model.text_encoder unset to act with the policy's)"),
    ("model.units=4", "recipe: model.units: 4, but the policy {ckpt} has units=3 (leave model.units unset to act "
                      "with the policy's)"),
    ("model.causal=true", "recipe: model.causal: True, but the policy {ckpt} has causal=False (leave model.causal "
                          "unset to act with the policy's)"),
    ("model.depth=2", "recipe: model.depth: 2, but the policy {ckpt} has depth=1 (leave model.depth unset to act "
                      "with the policy's)"),
    ("eval.history=5", "{ckpt}: trained on windows of 3 units; acting would keep 6 (eval.history=5), at most 3"),
])
def test_a_recipe_whose_model_keys_disagree_with_the_policy_is_refused_in_one_line(tmp_path, capsys, override, needle):
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7)
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "eval.episodes=1", override]) == 2
    assert capsys.readouterr().out.strip() == "worldagen: " + needle.format(ckpt=ckpt)


def test_a_recipe_at_its_model_defaults_acts_with_the_policys_layout(tmp_path):
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.acting.policy_env import load_policy

    _fake_run(tmp_path / "run", action_dim=7, state_dim=7, units=4)  # not the recipe's default of 3
    cfg = load_recipe(None, [f"eval.policy={tmp_path}/run", "env.size=32"])
    policy = load_policy(cfg)
    assert policy.config.units == 4 and policy.history(cfg.eval.history) == 3


@pytest.mark.parametrize("verb", ["eval", "ttt", "detect"])
def test_a_recipe_naming_two_policies_is_refused_in_one_line(tmp_path, capsys, verb):
    a, b = _fake_run(tmp_path / "a"), _fake_run(tmp_path / "b")
    assert main([verb, f"eval.policy={a}", f"eval.checkpoint={b}", "ttt.scenes=[{mass: 2.0}]"]) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: <overrides>: eval.policy={a} and eval.checkpoint={b} both name a policy: give one")


def test_ttt_adapts_the_policy_eval_acts_with(tmp_path, monkeypatch):
    """``worldagen ttt`` resolves eval.policy as ``worldagen eval`` does (it used to take eval.checkpoint only)."""
    from worldagen_rl.recipe import RecipeError, load_recipe
    from worldagen_rl.acting import policy_env
    from worldagen_rl.ttt import loop

    policy, other = _fake_run(tmp_path / "policy"), _fake_run(tmp_path / "other")
    loaded = []

    def record(cfg, checkpoint=None):  # the folder TTT would load, then stop before any env
        loaded.append(policy_env.policy_folder(cfg, checkpoint))
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "ttt_parts", record)
    cfg = load_recipe(None, [f"out_dir={tmp_path}/out", f"eval.policy={tmp_path}/policy", "ttt.scenes=[{mass: 2.0}]"])
    with pytest.raises(KeyboardInterrupt):
        loop.run_ttt(cfg, progress=False)
    assert loaded == [policy_env.policy_folder(cfg)] == [policy.resolve()]
    both = load_recipe(None, [f"eval.policy={policy}", f"eval.checkpoint={other}"])
    with pytest.raises(RecipeError, match="both name a policy"):
        policy_env.policy_folder(both)


def test_acting_with_an_observation_chunk_needs_causal(capsys):
    assert main(["eval", "model.n=2"]) == 2
    assert "model.causal: acting with model.n=2 > 1 needs model.causal=true" in capsys.readouterr().out


def test_an_env_that_renders_fewer_cameras_than_the_model_reads_is_refused(tmp_path, capsys):
    _fake_run(tmp_path / "run", action_dim=7, state_dim=7, cameras=("image", "wrist_image"))
    code = main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "eval.episodes=1", "env.cameras=[agentview]"])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert code == 2 and line == ("worldagen: recipe: env.cameras: the model reads the cameras ['image', 'wrist_image']; "
                                  "robosuite/Lift with ['agentview'] renders no 'wrist_image'")


def test_verify_reports_a_good_store_and_names_an_altered_file(tmp_path, capsys):
    import json

    import torch
    from tensordict import TensorDict

    from worldagen_rl.data.store import TrajectoryStore

    store = TrajectoryStore.create(tmp_path / "s", env="toy/Reach")
    for T in (3, 4):
        store.add_episode(TensorDict({"action": torch.randn(T, 2)}, [T]))
    store.close()
    assert main(["verify", str(tmp_path / "s")]) == 0
    assert capsys.readouterr().out.strip() == f"{tmp_path / 's'}: 2 episodes, 7 steps, 6 files: sizes and crc32 match"
    record = json.loads((tmp_path / "s" / "episodes" / "ep_000001" / "episode.json").read_text())
    file = tmp_path / "s" / "episodes" / "ep_000001" / record["files"]["action"]["path"]
    raw = bytearray(file.read_bytes())
    raw[3] ^= 0xFF
    file.write_bytes(bytes(raw))
    assert main(["verify", str(tmp_path / "s")]) == 2
    out = capsys.readouterr().out.strip()
    assert out == f"worldagen: {file}: altered (crc32 mismatch; episode 1 of {tmp_path / 's'})"
    assert main(["verify", str(tmp_path / "nothing")]) == 2
    assert "not a trajectory store" in capsys.readouterr().out


def test_convert_options_a_format_cannot_use_are_exit_2(tmp_path, capsys):
    assert main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "calvin", "--action-key", "foo"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: --action-key: CALVIN's actions are 'rel_actions' or 'actions', got 'foo'")
    assert main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "libero", "--action-key", "a"]) == 2
    capsys.readouterr()
    assert main(["convert", str(tmp_path), str(tmp_path / "d"), "--format", "calvin", "--image-size", "0"]) == 2
    assert "--image-size: expected a positive number of pixels, got 0" in capsys.readouterr().out


def test_a_nonsense_mujoco_gl_is_one_line_exit_2_naming_the_accepted_values(tmp_path):
    """In a fresh process, where ``import mujoco`` would raise on it with a traceback."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "foo"}
    for argv in (["eval", f"out_dir={tmp_path}/run"], ["collect", f"data.store={tmp_path}/store"], ["envs"]):
        proc = subprocess.run([sys.executable, "-m", "worldagen_rl", *argv], env=env, capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[1], timeout=300)
        assert proc.returncode == 2, (argv, proc.stderr[-2000:])
        assert proc.stdout.strip() == ("worldagen: MUJOCO_GL='foo': not a renderer mujoco knows; expected egl, osmesa "
                                       "or glfw (e.g. MUJOCO_GL=egl, which renders offscreen without a display)"), argv
        assert "Traceback" not in proc.stderr
    assert not any(tmp_path.iterdir()), "nothing written"


@pytest.mark.parametrize("value", ["egl", "EGL ", "osmesa", "glfw", "glx", "", "disable", "off"])
def test_every_mujoco_gl_that_mujoco_takes_passes(monkeypatch, value):
    import worldagen_rl.cli as cli

    monkeypatch.setattr(cli.platform, "system", lambda: "Linux")
    monkeypatch.setenv("MUJOCO_GL", value)
    cli._check_mujoco_gl()


def test_verbs_without_a_simulator_do_not_read_mujoco_gl(monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "foo")
    assert main(["model-info", "tiny"]) == 0
    capsys.readouterr()
    assert main(["eval", "--help"]) == 0


# -- the registry of verbs


@pytest.mark.parametrize("name", list(VERBS))
def test_every_verb_has_one_line_of_help_and_answers_help(capsys, name):
    verb = VERBS[name]
    assert verb.name == name and verb.help and "\n" not in verb.help
    assert main([name, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.strip(), f"worldagen {name} --help printed nothing"
    if verb.takes_recipe or verb.parser is not None:  # ours: it says what the verb does
        assert verb.help in " ".join(out.split())


def test_the_command_help_and_the_module_docstring_list_every_registered_verb_with_its_help(capsys):
    assert main(["--help"]) == 0
    lines = capsys.readouterr().out.splitlines()
    doc = " ".join(cli.__doc__.split())
    for verb in VERBS.values():
        assert any(line.split() == [verb.name, *verb.help.split()] for line in lines), verb.name
        # the docstring's list is written by hand: "* ``name [its arguments]``: its help"
        assert re.search(rf"\* ``{re.escape(verb.name)}( [^`]*)?``: {re.escape(verb.help)}", doc), verb.name
    assert len(re.findall(r"^\* ``", cli.__doc__, re.M)) == len(VERBS), "a verb in the docstring that is not registered"


@pytest.mark.parametrize("name", [v.name for v in VERBS.values() if v.takes_recipe])
def test_recipe_verb_help_names_the_keys_of_every_group_it_reads_and_no_other(capsys, name):
    from worldagen_rl.recipe import recipe_keys

    verb = VERBS[name]
    rows = {line.split()[0] for line in _help_lines(name, capsys) if line.startswith("  ")}

    def read(key):
        return key in verb.reads or (key.split(".")[0] if "." in key else "") in verb.reads

    assert rows == {key for key, *_ in recipe_keys() if read(key)}
    for group in verb.reads:
        assert any(read(key) and (key == group or key.startswith(f"{group}.") or "." not in key) for key in rows)


@pytest.mark.parametrize("name, arguments", [
    ("convert", ["src", "dest", "--format", "--image-size", "--camera-map", "--state-map", "--action-key"]),
    ("verify", ["store"]),
    ("model-info", ["preset"]),
    ("manifest", ["folder"]),
    ("study", ["study", "--report", "--cells", "--check", "--seal", "--jobs"]),
])
def test_a_verb_with_arguments_of_its_own_names_them_in_its_help(capsys, name, arguments):
    assert main([name, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: worldagen {name}")
    for argument in arguments:
        assert argument in out


def test_a_verb_with_arguments_of_its_own_refuses_others_in_one_line(capsys):
    assert main(["envs", "robosuite/Lift"]) == 2
    assert capsys.readouterr().out.strip() == (
        "worldagen: envs: unrecognized arguments: robosuite/Lift (see worldagen envs --help)")
    assert main(["verify"]) == 2  # was argparse's own exit, its usage on stderr
    assert capsys.readouterr().out.strip().startswith("worldagen: verify: the following arguments are required: store")


def test_the_verbs_without_a_simulator_run_in_a_fresh_process_whatever_mujoco_gl(tmp_path):
    """Their modules import mujoco (through torchrl.envs), which raised on MUJOCO_GL=foo before any of our code ran."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "foo"}
    proc = subprocess.run([sys.executable, "-m", "worldagen_rl", "model-info", "tiny"], env=env, capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parents[1], timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "param" in proc.stdout.lower() and "Traceback" not in proc.stderr


# -- acting verbs: the geometry of the policy folder, not the recipe's


def test_ttt_checks_the_exploration_window_of_the_policy_it_adapts_not_the_recipes(tmp_path, capsys):
    from worldagen_rl.transforms.units import window_length

    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7, units=4)  # the recipe's default is 3 units
    need = window_length(1, 5, 4)
    assert window_length(1, 5, 3) < need - 1, "a frame count the recipe's layout would take"
    assert main(["ttt", f"out_dir={tmp_path}/run", "ttt.scenes=[{mass: 2.0}]", f"ttt.frames={need - 1}"]) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: <overrides>: ttt.frames: an exploration window of 4 units (n=1, m=5, the policy {ckpt}'s) "
        f"needs {need} steps of one trajectory, got ttt.frames={need - 1}")


def test_a_policy_that_cannot_act_is_refused_before_its_model_loads(tmp_path, capsys, monkeypatch):
    from worldagen_rl.policy import WorldAgenPolicy

    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7, n=2)  # n > 1 without the causal rule

    def loaded(*args, **kwargs):
        raise AssertionError("the model loaded")

    monkeypatch.setattr(WorldAgenPolicy, "from_pretrained", loaded)
    assert main(["eval", f"eval.policy={tmp_path}/run", f"out_dir={tmp_path}/out", "env.size=32"]) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: {ckpt}: trained with n=2 observations a unit and causal=False: acting with n > 1 needs the "
        "causal rule (frames from inside the chunk do not exist yet)")
    assert not (tmp_path / "out").exists()


def test_the_recipes_model_keys_do_not_decide_where_a_policy_exists(tmp_path, capsys):
    # model.n=2 without causal would be refused for the recipe; the policy (n=1) decides, and refuses the disagreement
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7)
    assert main(["eval", f"out_dir={tmp_path}/run", "env.size=32", "model.n=2"]) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: recipe: model.n: 2, but the policy {ckpt} has n=1 (leave model.n unset to act with the policy's)")


def _as_clip(ckpt, text_encoder_path=None):
    """The folder's config and vocabulary say the clip text encoder (the weights are not read before the refusal)."""
    for name, extra in (("config.json", {}), ("vocabulary.json", {"text_encoder_path": text_encoder_path})):
        data = json.loads((ckpt / name).read_text())
        (ckpt / name).write_text(json.dumps({**data, "text_encoder": "clip", **extra}))


def test_a_clip_policy_needs_a_clip_folder_whatever_the_recipe_says(tmp_path, capsys, monkeypatch):
    ckpt = _fake_run(tmp_path / "run", action_dim=7, state_dim=7)
    _as_clip(ckpt)
    argv = ["eval", f"out_dir={tmp_path}/run", "env.size=32"]  # the recipe's text encoder: the learned one
    assert main(argv) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: <overrides>: model.text_encoder_path: the policy {ckpt} reads instructions with the clip text "
        "encoder, which needs a local CLIP folder: got none, and its vocabulary.json saves none")
    ran = []
    monkeypatch.setattr(cli, "_run_recipe_verb", lambda job: ran.append(job.policy.folder) or 0)
    (tmp_path / "clip").mkdir()  # the recipe's path, which it checks exists
    assert main([*argv, f"model.text_encoder_path={tmp_path}/clip"]) == 0 and ran == [ckpt]
    _as_clip(ckpt, text_encoder_path=str(tmp_path / "clip"))  # the folder it was trained with: the loader's to open
    assert main(argv) == 0 and ran == [ckpt, ckpt]


# -- acting verbs: no loss setting they would ignore

_TRAINERS = "pretrain, quickstart"


@pytest.mark.parametrize("verb", ["eval", "ttt", "ttt-ablations", "detect"])
def test_a_loss_override_to_an_acting_verb_is_refused_in_one_line(tmp_path, capsys, verb):
    argv = [verb, f"out_dir={tmp_path}/out", "ttt.scenes=[{mass: 2.0}]", "loss.obs_weight=0.5"]
    assert main(argv) == 2
    assert capsys.readouterr().out.strip() == (
        f"worldagen: {verb}: loss.obs_weight=0.5: {verb} acts with the policy's own loss settings and would ignore "
        f"it (loss.* weighs the losses of training: {_TRAINERS})")
    assert not any(tmp_path.iterdir()), "nothing written"


def test_the_verbs_that_train_read_the_loss_overrides(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(cli, "_run_recipe_verb", lambda job: ran.append((job.verb.name, job.cfg.loss.obs_weight)) or 0)
    for verb in ("pretrain", "quickstart"):
        assert main([verb, "loss.obs_weight=0.5", "logger.backend=", f"out_dir={tmp_path}/run",
                     f"data.store={tmp_path}/store"]) == 0
    assert ran == [("pretrain", 0.5), ("quickstart", 0.5)]
    assert {v.name for v in VERBS.values() if "loss" in v.reads} == set(_TRAINERS.split(", "))


def test_a_recipe_files_loss_value_is_refused_only_where_it_differs_from_the_policys(tmp_path, capsys, monkeypatch):
    ran = []
    monkeypatch.setattr(cli, "_run_recipe_verb", lambda job: ran.append(job.policy.folder) or 0)
    recipe = tmp_path / "lift.yaml"
    recipe.write_text("loss:\n  obs_weight: 0.2\n")
    plain = tmp_path / "plain.yaml"
    plain.write_text("run_name: plain\n")  # its loss group: the schema's defaults
    trained_at_default = _fake_run(tmp_path / "a", action_dim=7, state_dim=7)
    trained_at_02 = _fake_run(tmp_path / "b", action_dim=7, state_dim=7, obs_weight=0.2)
    for file, run, refused in ((recipe, "a", True), (recipe, "b", False), (plain, "a", False), (plain, "b", False)):
        capsys.readouterr()
        code = main(["eval", str(file), f"eval.policy={tmp_path / run}", f"out_dir={tmp_path}/out"])
        assert code == (2 if refused else 0), (file, run)
    assert ran == [trained_at_02, trained_at_default, trained_at_02]
    main(["eval", str(recipe), f"eval.policy={tmp_path}/a", f"out_dir={tmp_path}/out"])
    assert capsys.readouterr().out.strip() == (
        f"worldagen: {recipe}: loss.obs_weight: 0.2, but the policy {trained_at_default} was trained with "
        "obs_weight=0.1; eval acts with the policy's (leave loss.obs_weight at its default 0.1)")


def _eval_json(path: Path, outcomes, first=100000) -> Path:
    """A small eval.json as `worldagen eval` writes it (one task row, per-episode seeds and outcomes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([{
        "task": "robosuite/Lift", "success": sum(outcomes) / len(outcomes), "episodes": len(outcomes),
        "split": "validation", "first_seed": first,
        "per_episode": [{"seed": first + k, "success": ok, "length": 40, "subtasks_done": int(ok), "unstable": False}
                        for k, ok in enumerate(outcomes)]}]))
    return path


def test_compare_prints_the_table_and_writes_the_json(tmp_path, capsys):
    a = _eval_json(tmp_path / "a" / "eval" / "eval.json", [True] * 12 + [False] * 3)
    b = _eval_json(tmp_path / "b.json", [False] * 10 + [True] * 5)
    out = tmp_path / "compare.json"
    assert main(["compare", str(tmp_path / "a"), str(b), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| robosuite/Lift | 80.0% [54.8, 93.0] (12/15) | 33.3% [15.2, 58.3] (5/15) | 15 | 10 / 3 / 2 |" in printed
    figures = json.loads(out.read_text())
    assert (figures["pooled"]["won"], figures["pooled"]["lost"], figures["pooled"]["ties"]) == (10, 3, 2)
    assert figures["pooled"]["p"] == pytest.approx(0.0923, abs=1e-4) and figures["pooled"]["measurable"] is False
    assert "no measurable difference" in printed  # 10 / 3 is p = 0.092: said plainly


def test_compare_refuses_other_scenes_in_one_line_and_writes_nothing(tmp_path, capsys):
    a = _eval_json(tmp_path / "a.json", [True, False, True])
    b = _eval_json(tmp_path / "b.json", [True, False, True], first=200000)
    out = tmp_path / "compare.json"
    assert main(["compare", str(a), str(b), "--json", str(out)]) == 2
    printed = capsys.readouterr().out.strip()
    assert len(printed.splitlines()) == 1 and "seed=100000" in printed and "seed=200000" in printed
    assert not out.exists()


def test_compare_refuses_a_file_of_neither_format_in_one_line(tmp_path, capsys):
    a = _eval_json(tmp_path / "a.json", [True])
    other = tmp_path / "report.json"
    other.write_text(json.dumps({"study": "x"}))
    assert main(["compare", str(a), str(other)]) == 2
    printed = capsys.readouterr().out.strip()
    assert len(printed.splitlines()) == 1 and str(other) in printed and "eval_info.json" in printed
    assert main(["compare", str(a), str(a), "--key", " , "]) == 2
    assert "--key: expected fields" in capsys.readouterr().out


def test_compare_is_a_verb_without_a_simulator(capsys):
    assert "compare" in VERBS and not VERBS["compare"].simulator
    assert main(["compare", "--help"]) == 0
    assert "--json OUT" in capsys.readouterr().out
