"""End to end through the CLI with tiny overrides: collect -> pretrain -> resume -> eval, and the quickstart."""

import json

import pytest

from worldagen_rl.cli import main
from worldagen_rl.data.store import TrajectoryStore

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "data.episodes=2", "data.workers=1",
    "train.threads=1", "train.log_every=1", "logger.backend=", "eval.episodes=2", "eval.videos=1",
    "eval.workers=1",
]
SHORT = "env.horizon=21"  # evaluation episodes of an untrained policy run to here


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_collect_pretrain_resume_eval(tmp_path):
    run = [f"out_dir={tmp_path}/run", f"data.store={tmp_path}/demos", *TINY]
    assert main(["collect", "recipes/lift/collect.yaml", *run]) == 0
    assert "executed_action" in TrajectoryStore.open(tmp_path / "demos").schema  # beside the labels
    assert main(["pretrain", "recipes/lift/pretrain.yaml", *run, "train.steps=2", "train.checkpoint_every=1"]) == 0
    assert main(["pretrain", "recipes/lift/pretrain.yaml", *run, "train.steps=3", "train.resume=true"]) == 0
    losses = [json.loads(line) for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in losses] == [1, 2, 3]
    assert main(["eval", "recipes/lift/eval.yaml", *run, SHORT]) == 0
    result = json.loads((tmp_path / "run" / "eval" / "eval.json").read_text())
    assert result[0]["episodes"] == 2


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_quickstart_tiny(tmp_path, capsys):
    # the quickstart's demonstrations need the full horizon; a store made first is resumed, not redone
    assert main(["collect", f"out_dir={tmp_path}/qs", f"data.store={tmp_path}/qs/demos", *TINY,
                 "data.missed_grasps=0.5"]) == 0  # the quickstart's collection settings
    assert main(["quickstart", f"out_dir={tmp_path}/qs", f"data.store={tmp_path}/qs/demos", *TINY,
                 "train.steps=2", SHORT]) == 0
    summary = json.loads((tmp_path / "qs" / "quickstart.json").read_text())
    assert summary["episodes"] == 2 and summary["train_steps"] == 2
    assert "peak_memory_mb" in summary and "| task |" in capsys.readouterr().out
    recipe = json.loads((tmp_path / "qs" / "recipe.json").read_text())  # the quickstart's own settings
    assert recipe["data"]["random_start"] and recipe["model"]["resampler_tokens"] == 16
    assert recipe["model"]["encoder_kernel"] == 3 and recipe["data"]["missed_grasps"] == 0.5
