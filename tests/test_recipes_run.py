"""Every shipped pretraining recipe whose data can be made here collects a short episode and trains one step."""

import json
import math
import sys
from pathlib import Path

import pytest

from worldagen_rl.cli import main
from worldagen_rl.recipe import load_recipe, task_names

sys.path.insert(0, str(Path(__file__).resolve().parent / "envs"))
from _libero_util import ON_LIBERO_SIM  # noqa: E402

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
# the papers' datasets, not made here: their recipes are validated in test_recipe.py and their readers tested on
# small files in the real layouts (tests/data)
DATASET_RECIPES = ("libero_10", "calvin")
# recipes/_base/ holds what the tasks' recipes share: each task's own pretrain.yaml runs it
PRETRAIN = sorted(p for p in RECIPES.glob("*/pretrain.yaml") if p.parent.name not in DATASET_RECIPES + ("_base",))
TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.workers=1", "train.threads=1",
    "train.log_every=1", "logger.backend=",
    # one short expert episode per task, kept whether or not the expert finishes in time
    "data.episodes=1", "data.keep_failed=true", "env.horizon=30", "train.steps=1",
]


def test_every_recipe_folder_is_run_or_named_as_a_dataset_recipe():
    folders = {d.name for d in RECIPES.iterdir() if (d / "pretrain.yaml").is_file()} - {"_base"}
    assert {p.parent.name for p in PRETRAIN} == folders - set(DATASET_RECIPES)
    assert set(DATASET_RECIPES) <= folders and len(PRETRAIN) >= 10


def _tasks(path: Path) -> list[str]:
    return task_names(load_recipe(path))


def _on_libero(path: Path) -> bool:
    return any(name.startswith("libero/") for name in _tasks(path))


def _case(path: Path):
    """A recipe's case; a LIBERO recipe's runs in the LIBERO venv (``-m libero``) and is skipped elsewhere."""
    return pytest.param(path, id=path.parent.name, marks=ON_LIBERO_SIM if _on_libero(path) else [])


def test_libero_recipes_are_run_in_the_libero_venv():
    assert {"libero_object", "libero_spatial"} <= {p.parent.name for p in PRETRAIN if _on_libero(p)}


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("path", [_case(p) for p in PRETRAIN])
def test_recipe_collects_and_trains_one_step(path, tmp_path):
    # four windows per task: a multi-task recipe's batch gives each task an equal share
    batch = 4 * len(_tasks(path))
    run = [f"out_dir={tmp_path}/run", f"data.store={tmp_path}/demos", f"data.batch_size={batch}", *TINY]
    assert main(["collect", str(path), *run]) == 0
    assert main(["pretrain", str(path), *run]) == 0
    losses = [json.loads(line) for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in losses] == [1]
    terms = {k: v for k, v in losses[0].items() if k.startswith("loss")}
    assert terms and all(math.isfinite(v) for v in terms.values()), terms
    assert (tmp_path / "run" / "checkpoints" / "step-000001" / "model.safetensors").is_file()
