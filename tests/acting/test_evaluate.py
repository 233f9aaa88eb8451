"""Evaluation: a checkpoint rolls out in the real env through a collector; figures, videos, determinism."""

import json

import pytest

from worldagen_rl.recipe import load_recipe, with_values
from worldagen_rl.acting.evaluate import run_eval
from worldagen_rl.train.pretrain import pretrain

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "train.threads=1", "logger.backend=",
    "env.horizon=21", "eval.episodes=2", "eval.videos=1", "eval.workers=1",
]


@pytest.fixture
def trained(tmp_path, synthetic_store):
    cfg = load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={synthetic_store}", *TINY, "train.steps=2"])
    pretrain(cfg, progress=False)
    return cfg


def test_eval_writes_figures_and_is_deterministic(trained, tmp_path):
    first = run_eval(trained, progress=False)
    out = tmp_path / "run" / "eval"
    saved = json.loads((out / "eval.json").read_text())
    assert saved[0]["task"] == "robosuite/Lift" and saved[0]["episodes"] == 2
    assert 0 <= saved[0]["success_low"] <= saved[0]["success"] <= saved[0]["success_high"] <= 1
    assert saved[0]["episode_length"] == 21  # an untrained policy runs to the horizon
    # episode k is seed eval.seed + k, and eval.json says so per episode
    assert [e["seed"] for e in saved[0]["per_episode"]] == [100_000, 100_001] and saved[0]["split"] == "validation"
    assert [e["length"] for e in saved[0]["per_episode"]] == [21, 21]
    assert saved[0]["world_model_error"] > 0  # one whole window (20 steps) fits in each rollout
    assert (out / "robosuite_Lift_world_model.png").stat().st_size > 0
    assert "success [95% CI]" in (out / "eval.md").read_text()
    assert "| world-model error (pixel MSE) |" in (out / "eval.md").read_text()  # the header names its unit
    assert list((out / "videos").rglob("*.mp4"))
    assert (out / "recipe.json").is_file()
    # played again into another folder (into this one it would be kept: test_a_finished_evaluation_is_kept...)
    again = with_values(trained, {"eval": {"policy": str(tmp_path / "run")}, "out_dir": str(tmp_path / "again")})
    second = run_eval(again, progress=False)
    for result in (first, second):
        for task in result["tasks"]:
            task.pop("seconds")
    assert first == second, "same checkpoint and seed must give the same figures"


def test_eval_can_re_plan_every_step_on_a_sliding_grid(trained):

    from worldagen_rl.acting.policy_env import load_policy, make_policy_env

    cfg = with_values(trained, {"eval": {"temporal_ensemble": 0.01, "episodes": 1, "videos": 0}})
    env, policy = make_policy_env(cfg, load_policy(cfg), "robosuite/Lift", seed=3)
    try:
        assert env.transform[-1].anchor == "current" and not policy.actor.use_cache
        assert policy.interval == 1 and policy.temporal_ensemble == 0.01
        rollout = env.rollout(7, policy)
    finally:
        env.close()
    # every step is the start of the unit the actor read
    assert rollout["unit", "step_count"][0, :, -1, 0].tolist() == list(range(7))
    again = with_values(cfg, {"eval": {"policy": str(cfg.out_dir)}, "out_dir": f"{cfg.out_dir}-again"})
    first, second = run_eval(cfg, progress=False), run_eval(again, progress=False)
    for result in (first, second):
        for task in result["tasks"]:
            task.pop("seconds")
    assert first == second


def test_a_finished_evaluation_is_kept_and_another_is_never_written_over_it(trained, tmp_path, monkeypatch, capsys):
    import worldagen_rl.acting.evaluate as evaluate

    first = run_eval(trained, progress=False)
    out = tmp_path / "run" / "eval"
    written = (out / "eval.json").read_text()
    assert json.loads(written)[0]["measured_with"]["eval.episodes"] == 2

    def no_episodes(*args, **kwargs):
        raise AssertionError("a finished evaluation was played again")

    with monkeypatch.context() as m:  # the same policy, scenes and settings: 0 episodes played
        m.setattr(evaluate, "eval_task", no_episodes)
        again = run_eval(with_values(trained, {"eval": {"workers": 2, "videos": 0}}), progress=False)
    assert again == json.loads(json.dumps(first)) and (out / "eval.json").read_text() == written
    assert "0 episodes played" in capsys.readouterr().out
    # other settings: the new figures are written, the old ones moved aside whole
    other = run_eval(with_values(trained, {"eval": {"episodes": 1}}), progress=False)
    assert other["tasks"][0]["episodes"] == 1
    moved = list((out / "superseded").glob("eval-*/eval.json"))
    assert len(moved) == 1 and moved[0].read_text() == written
    assert "eval.episodes differ" in capsys.readouterr().out


def test_an_evaluation_from_before_measured_with_is_kept_when_it_says_it_is_this_one(trained, tmp_path):
    import warnings

    run_eval(trained, progress=False)
    file = tmp_path / "run" / "eval" / "eval.json"
    rows = json.loads(file.read_text())
    for row in rows:
        del row["measured_with"]
    file.write_text(json.dumps(rows))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kept = run_eval(trained, progress=False)
    assert kept["tasks"] == rows and any("written before evaluations recorded" in str(w.message) for w in caught)
    run_eval(with_values(trained, {"eval": {"split": "test"}}), progress=False)  # another: moved aside
    assert json.loads(next((file.parent / "superseded").glob("eval-*/eval.json")).read_text()) == rows


def test_eval_of_a_model_without_world_modelling(tmp_path, synthetic_store):
    # the paper's ablation: eval.world_step is on by default, and there is no world head to run
    cfg = load_recipe(None, [f"out_dir={tmp_path}/nowm", f"data.store={synthetic_store}", *TINY, "train.steps=1",
                             "model.world_model=false", "eval.episodes=1", "eval.videos=0"])
    pretrain(cfg, progress=False)
    result = run_eval(cfg, progress=False)
    assert result["tasks"][0]["episodes"] == 1 and result["tasks"][0]["world_model_error"] is None


@pytest.mark.slow
def test_eval_episodes_are_the_same_scenes_whatever_the_number_of_workers(trained):

    from worldagen_rl.envs.runtime import SEED_KEY, close_env
    from worldagen_rl.keys import IMAGE_KEY
    from worldagen_rl.acting.rollout import rollout_episodes
    from worldagen_rl.acting.policy_env import load_policy, make_policy_env

    parts = load_policy(trained)
    seen = {}
    for workers in (1, 2):
        cfg = with_values(trained, {"eval": {"workers": workers}})
        env, policy = make_policy_env(cfg, parts, "robosuite/Lift", seed=500)
        try:
            episodes, _, rollouts = rollout_episodes(env, policy, 3, seeds=[500, 501, 502], keep_rollouts=6,
                                                     progress=False)
        finally:
            close_env(env)
        first_frames = {int(r[0][SEED_KEY]): r[0][IMAGE_KEY] for r in rollouts}
        assert [e.seed for e in episodes] == [500, 501, 502]
        outcomes = [(e.seed, e.length, e.success, e.unstable) for e in episodes]
        seen[workers] = (outcomes, {s: first_frames[s] for s in (500, 501, 502)})
    assert seen[1][0] == seen[2][0]
    for s in (500, 501, 502):
        assert (seen[1][1][s] == seen[2][1][s]).all(), f"seed {s}: a different scene with 2 workers"
    assert not (seen[1][1][500] == seen[1][1][501]).all(), "two seeds, one scene"


def test_eval_logs_each_task_and_its_videos_to_the_recipe_logger(trained, tmp_path):

    cfg = with_values(trained, {"logger": {"backend": "csv"}, "eval": {"episodes": 1}})
    result = run_eval(cfg, progress=False)
    logs = tmp_path / "run" / "logs" / "eval"
    scalars = logs / "scalars" / "robosuite" / "Lift"
    figures = {"success", "success_low", "success_high", "episode_length", "world_model_error"}
    assert {p.stem for p in scalars.glob("*.csv")} == figures
    for name in figures:
        step, value = (scalars / f"{name}.csv").read_text().strip().split(",")
        assert int(step) == 2, "logged at the checkpoint's training step"
        assert float(value) == pytest.approx(result["tasks"][0][name])
    assert list((tmp_path / "run" / "eval" / "videos").rglob("*.mp4")), "the mp4 files are written whatever the logger"
    # and the logger holds the videos too: mp4 with torchcodec, else uint8 tensors
    logged = list((logs / "videos").rglob("episode_0*"))
    assert len(logged) == 1 and logged[0].suffix in (".mp4", ".pt")


def test_clips_go_to_the_logger_as_videos(tmp_path, capsys):
    import importlib.util

    import numpy as np
    import torch
    from torchrl.record.loggers import CSVLogger

    from worldagen_rl.acting.loggers import log_clips

    clips = [np.full((5, 8, 8, 3), i, np.uint8) for i in range(2)]
    logger = CSVLogger("eval", log_dir=str(tmp_path), video_format="pt")
    assert log_clips(logger, "toy/Reach", clips, step=3) == 2
    video = torch.load(tmp_path / "eval" / "videos" / "toy" / "Reach" / "episode_1_3.pt")
    assert video.shape == (1, 5, 3, 8, 8) and int(video.max()) == 1
    if importlib.util.find_spec("torchcodec") is None:  # torchrl's csv default (mp4) cannot encode here
        mp4 = CSVLogger("eval", log_dir=str(tmp_path / "mp4"), video_format="mp4")
        assert log_clips(mp4, "toy/Reach", clips) == 0 and log_clips(mp4, "toy/Reach", clips) == 0
        assert capsys.readouterr().out.splitlines() == ["CSVLogger: videos not logged (torchcodec is not installed)"]


@pytest.mark.slow
def test_a_policy_folder_copied_away_evaluates_from_a_recipe_without_a_model_section(trained, tmp_path):
    """``eval.policy``: a policy folder (or a run folder) alone, the recipe's model keys at their defaults."""
    import shutil

    from worldagen_rl.acting.run_folder import latest_checkpoint

    def figures(result):
        return [{k: v for k, v in t.items() if k not in ("seconds", "policy")} for t in result["tasks"]]

    from_run = run_eval(trained, progress=False)
    folder = shutil.copytree(latest_checkpoint(trained.out_dir), tmp_path / "handed_over")
    shutil.rmtree(folder / "training_state")  # what a user hands on: the policy, not the optimiser
    # no model.* key: the layout and sizes come from the policy folder
    bare = load_recipe(None, [f"out_dir={tmp_path}/elsewhere", f"eval.policy={folder}", "env.size=32",
                              "env.horizon=21", "eval.episodes=2", "eval.videos=0", "logger.backend="])
    from_folder = run_eval(bare, progress=False)
    assert figures(from_folder) == figures(from_run)
    assert from_folder["tasks"][0]["policy"] == str(folder)
    # a run folder stands for its last checkpoint
    by_run = load_recipe(None, [f"out_dir={tmp_path}/elsewhere2", f"eval.policy={trained.out_dir}", "env.size=32",
                                "env.horizon=21", "eval.episodes=2", "eval.videos=0", "logger.backend="])
    assert figures(run_eval(by_run, progress=False)) == figures(from_run)


@pytest.mark.slow
def test_eval_adapter_acts_with_a_saved_adapter(trained, tmp_path):
    import torch

    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.acting.run_folder import latest_checkpoint
    from worldagen_rl.acting.policy_env import load_policy
    from worldagen_rl.models.adapters import AdapterManager

    ckpt = latest_checkpoint(trained.out_dir)
    manager = AdapterManager(load_policy(trained).model, rank=4)
    manager.add("scene")
    torch.manual_seed(0)
    for p in manager.parameters("scene"):
        torch.nn.init.normal_(p, std=0.5)
    manager.save("scene", ckpt / "adapters" / "scene.safetensors")
    plain = run_eval(trained, progress=False)["tasks"][0]

    adapted = run_eval(with_values(trained, {"eval": {"adapter": "scene"}}), progress=False)["tasks"][0]
    assert adapted["adapter"] == "scene" and adapted["world_model_error"] != plain["world_model_error"]
    with pytest.raises(RecipeError, match="TTT adapts the pretrained policy"):
        from worldagen_rl.ttt.parts import ttt_parts

        ttt_parts(with_values(trained, {"eval": {"adapter": "scene"}}))


def test_eval_json_says_which_policy_and_envs_and_another_env_is_refused_before_any_work(trained, tmp_path, capsys,
                                                                                          monkeypatch):
    import warnings

    from worldagen_rl.cli import main
    from worldagen_rl.io import sha256_file
    from worldagen_rl.acting.run_folder import latest_checkpoint

    import worldagen_rl.acting.evaluate as evaluate
    import worldagen_rl.acting.policy_env as policy_env

    ckpt = latest_checkpoint(trained.out_dir)
    assert (ckpt / "manifest.json").is_file()  # pretraining's checkpoints are sealed too
    checks = []
    check = policy_env.check_trained_envs
    counted = lambda *args: checks.append(args) or check(*args)  # noqa: E731
    monkeypatch.setattr(policy_env, "check_trained_envs", counted)
    monkeypatch.setattr(evaluate, "check_trained_envs", counted, raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no notice: the checkpoint has its manifest and envs
        row = run_eval(trained, progress=False)["tasks"][0]
    assert len(checks) == 1  # the envs are checked once per evaluation, and that check's record is what rows keep
    assert row["policy_sha256"] == sha256_file(ckpt / "model.safetensors")
    assert row["trained_on"] == ["robosuite/Lift"] and row["allow_other_env"] is False and row["other_env"] is False
    assert json.loads((tmp_path / "run" / "eval" / "eval.json").read_text())[0]["trained_on"] == ["robosuite/Lift"]

    out = tmp_path / "stack"
    capsys.readouterr()  # the table the eval above printed
    code = main(["eval", f"eval.policy={ckpt}", f"out_dir={out}", "env.name=robosuite/Stack", "env.size=32",
                 "logger.backend="])
    printed = capsys.readouterr().out.strip().splitlines()
    assert code == 2 and len(printed) == 1 and "robosuite/Stack, but the policy" in printed[0]
    assert not out.exists()


def test_a_policy_with_nan_statistics_is_one_line_exit_2_and_nothing_written(tmp_path, capsys):
    import torch

    from worldagen_rl.cli import main
    from worldagen_rl.models import WorldAgen
    from worldagen_rl.models.config import tiny
    from worldagen_rl.policy import WorldAgenPolicy

    stats = {k: {"min": -torch.ones(7), "max": torch.ones(7), "mean": torch.zeros(7), "std": torch.ones(7)}
             for k in ("observation/state", "action")}
    stats["action"]["std"][3] = float("nan")  # a store with a NaN in it gives such statistics
    model = WorldAgen(tiny(image_size=32, instruction_dim=4, depth=1, width=32, heads=2, kv_heads=2, head_dim=16))
    folder = WorldAgenPolicy(model, stats=stats, vocabulary=["lift", "stack"],
                             recipe={"env": {"name": "robosuite/Lift"}}).save_pretrained(tmp_path / "p")
    out = tmp_path / "out"
    code = main(["eval", f"eval.policy={folder}", f"out_dir={out}", "env.size=32", "logger.backend="])
    printed = capsys.readouterr().out.strip().splitlines()
    assert code == 2 and printed == [f"worldagen: PolicyFolderError: {folder / 'stats.json'}: action.std[3]: nan; "
                                     "expected finite numbers"]
    assert not out.exists()
