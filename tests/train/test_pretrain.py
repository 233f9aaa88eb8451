"""Pretraining: the loop runs, logs, checkpoints, and a killed run resumes to the same losses."""

import json

import pytest

from worldagen_rl.errors import NonFiniteLossError
from worldagen_rl.recipe import load_recipe
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.train.pretrain import pretrain

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "optim.warmup_steps=2", "train.log_every=1",
    "train.threads=1",
]


def _cfg(tmp_path, store, *extra):
    return load_recipe(None, [f"out_dir={tmp_path}/run", f"data.store={store}", *TINY, *extra])


def _losses(run):
    return [json.loads(line) for line in (run / "losses.jsonl").read_text().splitlines()]


def test_runs_logs_and_checkpoints(tmp_path, synthetic_store):
    cfg = _cfg(tmp_path, synthetic_store, "train.steps=4", "train.checkpoint_every=2")
    summary = pretrain(cfg, progress=False)
    run = tmp_path / "run"
    assert summary["steps"] == 4 and set(summary["losses"]) == {"loss_arm", "loss_gripper", "loss_obs"}
    assert latest_checkpoint(run).name == "step-000004"
    assert (run / "losses.png").stat().st_size > 0
    assert (run / "recipe.json").is_file() and (latest_checkpoint(run) / "config.json").is_file()
    records = _losses(run)
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert all(r["lr"] > 0 for r in records), "no step may have a zero learning rate"
    assert list((run / "logs").rglob("*.csv")), "the csv logger wrote nothing"


def test_killed_run_resumes_to_the_same_losses(tmp_path, synthetic_store):
    full = _cfg(tmp_path / "a", synthetic_store, "train.steps=6", "train.checkpoint_every=3")
    pretrain(full, progress=False)
    expected = _losses(tmp_path / "a" / "run")

    killed = _cfg(tmp_path / "b", synthetic_store, "train.steps=6", "train.checkpoint_every=3")
    pretrain(killed, progress=False, stop_after=4)  # dies one step after the checkpoint at 3
    resumed = _cfg(tmp_path / "b", synthetic_store, "train.steps=6", "train.checkpoint_every=3", "train.resume=true")
    pretrain(resumed, progress=False)
    got = _losses(tmp_path / "b" / "run")
    assert [r["step"] for r in got] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(expected, got):
        for key in ("loss_arm", "loss_gripper", "loss_obs"):
            assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-9), (a["step"], key)


def test_non_finite_loss_stops_and_keeps_checkpoint(tmp_path, synthetic_store, monkeypatch):
    cfg = _cfg(tmp_path, synthetic_store, "train.steps=2", "train.checkpoint_every=2")
    pretrain(cfg, progress=False)
    ckpt = latest_checkpoint(tmp_path / "run")
    before = (ckpt / "model.safetensors").read_bytes()

    from worldagen_rl.objectives import WorldAgenLoss

    real_forward = WorldAgenLoss.forward

    def poisoned(self, td):
        out = real_forward(self, td)
        out["loss_obs"] = out["loss_obs"] * float("nan")
        return out

    monkeypatch.setattr(WorldAgenLoss, "forward", poisoned)
    again = _cfg(tmp_path, synthetic_store, "train.steps=4", "train.checkpoint_every=1", "train.resume=true",
                 "train.max_bad_steps=3")
    with pytest.raises(NonFiniteLossError, match=r"step 2: loss_obs non-finite in 3 steps"):
        pretrain(again, progress=False)
    assert latest_checkpoint(tmp_path / "run") == ckpt
    assert (ckpt / "model.safetensors").read_bytes() == before


def test_trains_on_cached_features_of_a_frozen_encoder(tmp_path, synthetic_store):
    from worldagen_rl.recipe import RecipeError

    vit = ["model.image_encoder=vit", "model.encoder_width=32", "train.steps=2", "logger.backend="]
    with pytest.raises(RecipeError, match="data.features: needs a frozen image encoder"):
        pretrain(_cfg(tmp_path, synthetic_store, *vit, "data.features=true"), progress=False)
    frozen = [*vit, "model.freeze_encoder=true"]
    pixels = pretrain(_cfg(tmp_path / "pixels", synthetic_store, *frozen), progress=False)
    cached = pretrain(_cfg(tmp_path / "cached", synthetic_store, *frozen, "data.features=true"), progress=False)
    assert list((synthetic_store / "features").glob("*/features.json")), "no feature cache beside the store"
    # the same seed, batches and weights: reading tokens instead of pixels changes no loss
    for term in ("loss_arm", "loss_gripper", "loss_obs"):
        assert cached["losses"][term] == pytest.approx(pixels["losses"][term], rel=1e-4, abs=1e-6), term


# -- the store against the recipe, before any work -----------------------------------


def _pretrain_cli(tmp_path, store, *extra):
    from worldagen_rl.cli import main

    return main(["pretrain", f"out_dir={tmp_path}/run", f"data.store={store}", *TINY, "train.steps=1", *extra])


def test_a_bit_flipped_episode_is_refused_before_any_work(tmp_path, synthetic_store, capsys):
    record = json.loads((synthetic_store / "episodes" / "ep_000002" / "episode.json").read_text())
    file = synthetic_store / "episodes" / "ep_000002" / record["files"]["observation/state"]["path"]
    raw = bytearray(file.read_bytes())
    raw[8:12] = b"\xff\xff\x7f\x7f"  # a float32 of 3.4e38, same size
    file.write_bytes(bytes(raw))
    assert _pretrain_cli(tmp_path, synthetic_store) == 2
    out = capsys.readouterr().out.strip()
    assert out == (f"worldagen: recipe: data.store: {file}: altered (crc32 mismatch; episode 2 of {synthetic_store})")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("store_kwargs, extra, message", [
    ({"env": "gym/FetchReach"}, (),
     "recipe: env.name: 'robosuite/Lift', but the store {store} holds episodes of 'gym/FetchReach'"),
    ({"size": 16}, (),
     "recipe: env.size: 32 px, but the store {store} holds 16x16 images (set env.size=16 or make a 32 px store)"),
    ({"steps": 12}, ("model.units=3", "model.m=5"),
     "recipe: model.units: 3 units of n=1, m=5 need episodes of 20 steps, but the longest in {store} has 12 "
     "(lower model.units or model.m)"),
])
def test_a_store_that_does_not_fit_the_recipe_is_one_line(tmp_path, store_factory, capsys, store_kwargs, extra,
                                                           message):
    store = store_factory(tmp_path / "demos", episodes=2, **store_kwargs)
    assert _pretrain_cli(tmp_path, store, *extra) == 2
    assert capsys.readouterr().out.strip() == "worldagen: " + message.format(store=store)
    assert not (tmp_path / "run").exists()


def test_tasks_whose_stores_differ_in_action_size_are_refused(tmp_path, store_factory):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.train.factory import check_stores

    root = tmp_path / "demos"
    store_factory(root / "robosuite_Lift", episodes=1)
    store_factory(root / "robosuite_Stack", episodes=1, env="robosuite/Stack", action_dim=4)
    cfg = load_recipe(None, [f"data.store={root}", "env.tasks=[robosuite/Lift,robosuite/Stack]", *TINY])
    with pytest.raises(RecipeError, match=r"env.tasks: the store .*robosuite_Stack has action size 4, but "
                                          r".*robosuite_Lift has 7; one model trains on one layout"):
        check_stores(cfg)


def test_a_second_run_on_the_same_folder_is_refused(tmp_path, synthetic_store):
    import os

    from worldagen_rl.data.store import exclusive_lock
    from worldagen_rl.train.checkpoint import CheckpointError

    run = tmp_path / "run"
    run.mkdir()
    held = exclusive_lock(run, "a run")  # as the first run holds it (an flock: released if it is killed)
    try:
        with pytest.raises(CheckpointError, match=rf"^{run}/.lock: the run folder {run} is being written by another "
                                                  rf"process \(pid {os.getpid()}\)$"):
            pretrain(_cfg(tmp_path, synthetic_store, "train.steps=1"), progress=False)
        assert not (run / "recipe.json").exists() and not (run / "losses.jsonl").exists()
    finally:
        os.close(held)
    pretrain(_cfg(tmp_path, synthetic_store, "train.steps=1"), progress=False)
    assert (run / "losses.jsonl").is_file()


def test_episodes_too_short_for_the_window_are_said(tmp_path, store_factory):
    from worldagen_rl.train.factory import check_stores

    store = store_factory(tmp_path / "demos", episodes=2, steps=30)
    store_factory(tmp_path / "short", episodes=1, steps=12)
    from worldagen_rl.data.store import TrajectoryStore

    with TrajectoryStore.open(store, writable=True) as writer:
        writer.add_episode(TrajectoryStore.open(tmp_path / "short").episode(0).exclude("episode"), seed=9)
    cfg = _cfg(tmp_path, store, "model.units=3", "model.m=5")
    with pytest.warns(UserWarning, match=r"demos: 1 of its 3 episodes are shorter than the 20 steps model.units=3 "
                                         r"\(n=1, m=5\) needs and are never trained on"):
        check_stores(cfg)


def test_a_store_collected_from_other_cameras_is_refused(tmp_path, store_factory):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.train.factory import check_stores

    store = store_factory(tmp_path / "demos", episodes=1, extra={"collect": {"cameras": None, "size": 32}})
    with pytest.raises(RecipeError, match=r"^recipe: env.cameras: \['agentview'\], but the store .*demos was collected "
                                          r"from the env defaults$"):
        check_stores(_cfg(tmp_path, store, "env.cameras=[agentview]"))
    check_stores(_cfg(tmp_path, store))


def test_resuming_a_run_of_another_layout_is_refused_before_any_work(tmp_path, store_factory, capsys):
    first = store_factory(tmp_path / "a", episodes=1)
    pretrain(_cfg(tmp_path, first, "train.steps=1"), progress=False)
    other = store_factory(tmp_path / "b", episodes=1, action_dim=4)
    before = (tmp_path / "run" / "losses.jsonl").read_text()
    assert _pretrain_cli(tmp_path, other, "train.resume=true", "train.steps=2") == 2
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"worldagen: recipe: train.resume: the checkpoint {tmp_path}/run/checkpoints/step-000001 "
                          f"has action_dim 7, the store {other} and recipe give 4; ")
    assert (tmp_path / "run" / "losses.jsonl").read_text() == before


# ------------------------------------------------ evaluation during training (train.eval_every)
EVAL = ["env.horizon=21", "eval.workers=1", "train.eval_episodes=1"]


def test_eval_during_training_logs_keeps_best_and_leaves_the_losses_alone(tmp_path, synthetic_store):
    from worldagen_rl.acting.run_folder import best_checkpoint, resolve_checkpoint

    plain = _cfg(tmp_path / "plain", synthetic_store, *EVAL, "train.steps=4", "train.checkpoint_every=4")
    pretrain(plain, progress=False)
    run = tmp_path / "evals" / "run"
    evals = _cfg(tmp_path / "evals", synthetic_store, *EVAL, "train.steps=4", "train.checkpoint_every=4",
                 "train.eval_every=2")
    pretrain(evals, progress=False)
    # the evaluations draw from no RNG the training reads: the same losses, bit for bit
    assert _losses(tmp_path / "plain" / "run") == _losses(run)
    scalars = run / "logs" / "pretrain" / "scalars" / "eval"
    rows = [line.split(",") for line in (scalars / "success.csv").read_text().splitlines()]
    assert [int(step) for step, _ in rows] == [2, 4]
    assert all(0 <= float(v) <= 1 for _, v in rows)
    assert {p.stem for p in scalars.glob("*.csv")} == {"success", "success_low", "success_high", "episode_length"}
    # each evaluated step has a checkpoint holding its figures; ties go to the later one
    figures = json.loads((run / "checkpoints" / "step-000002" / "eval.json").read_text())
    assert figures["step"] == 2 and figures["episodes"] == 1 and figures["tasks"][0]["task"] == "robosuite/Lift"
    assert best_checkpoint(run).name == "step-000004"
    assert resolve_checkpoint(run / "checkpoints" / "best").name == "step-000004"
    assert best_checkpoint(tmp_path / "plain" / "run") is None


def test_best_checkpoint_survives_a_resume(tmp_path, synthetic_store, monkeypatch):
    from worldagen_rl.train import evaluate
    from worldagen_rl.acting.run_folder import best_checkpoint

    rates = {2: 0.5, 4: 0.25, 6: 0.0}  # the best is the first evaluation

    def scripted(cfg, parts, episodes):
        step = scripted.step = scripted.step + 2
        return {"success": rates[step], "success_low": 0.0, "success_high": 1.0, "episodes": episodes,
                "episode_length": 1.0, "tasks": []}

    scripted.step = 0
    monkeypatch.setattr(evaluate, "evaluate_during_training", scripted)
    args = ["train.steps=6", "train.checkpoint_every=6", "train.eval_every=2", "logger.backend="]
    pretrain(_cfg(tmp_path, synthetic_store, *args), progress=False, stop_after=3)  # killed after step 3
    run = tmp_path / "run"
    assert best_checkpoint(run).name == "step-000002"
    pretrain(_cfg(tmp_path, synthetic_store, *args, "train.resume=true"), progress=False)
    assert best_checkpoint(run).name == "step-000002", "the resumed run forgot the best success before it"
    # a fresh run in the same folder would overwrite this one's checkpoints and best: refused
    from worldagen_rl.recipe import RecipeError

    with pytest.raises(RecipeError, match="train.resume=true"):
        pretrain(_cfg(tmp_path, synthetic_store, *args), progress=False)
    assert best_checkpoint(run).name == "step-000002"


def test_eval_during_training_is_skipped_once_where_the_env_cannot_be_built(tmp_path, store_factory, capsys):
    store = store_factory(tmp_path / "calvin", env="calvin/D")  # a converted dataset: no env to act in here
    cfg = _cfg(tmp_path, store, "env.name=calvin/D", "train.steps=2", "train.eval_every=1", "logger.backend=")
    pretrain(cfg, progress=False)
    captured = capsys.readouterr()
    said = [line for line in (captured.out + captured.err).splitlines() if "eval_every" in line]
    assert said == ["pretrain: train.eval_every=1: no evaluation during training, calvin/D is not a registered env"]


def test_eval_during_training_is_refused_under_fsdp(tmp_path, synthetic_store, monkeypatch):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.train import distributed

    monkeypatch.setattr(distributed, "init_distributed", lambda: (0, 2))
    cfg = _cfg(tmp_path, synthetic_store, "train.distributed=fsdp", "train.eval_every=1")
    with pytest.raises(RecipeError, match=r"^recipe: train.eval_every: .*train.distributed=fsdp"):
        pretrain(cfg, progress=False)
    assert not (tmp_path / "run").exists(), "refused before any work"
