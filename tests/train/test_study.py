"""The study runner on a toy env and a tiny model: a 2 x 2 x 1 grid, a killed run, the report, flagged cells."""

import json
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from worldagen_rl.envs import registry
from worldagen_rl.recipe import RecipeError
from worldagen_rl.train import study as study_mod
from worldagen_rl.train.metrics import mcnemar_exact
from worldagen_rl.train.study import Cell, Study, build_report, run_cell, run_study

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from _toy_env import INSTRUCTION, ToyReachEnv  # noqa: E402

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=16", "data.batch_size=4", "data.workers=1", "train.log_every=1",
    "train.checkpoint_every=1", "train.steps=2", "logger.backend=", "env.horizon=12", "data.stop_after_success=12",
    "model.m=2", "model.units=2",
]


def _toy_factory(*, size=16, cameras=None, seed=None, shift=None, terminate_on_success=True, **kwargs):
    env = ToyReachEnv(size=size, horizon=40, terminate_on_success=terminate_on_success)
    if seed is not None:
        env.set_seed(seed)
    return env


@pytest.fixture
def toy_env(monkeypatch):
    registry._load_all()  # the real envs first, so that loading them later does not clash
    info = registry.EnvInfo(name="toy/Reach", factory=_toy_factory, cameras=("image", "wrist_image"),
                            default_cameras=("image", "wrist_image"), action_dim=7, state_dim=7,
                            instruction=INSTRUCTION, horizon=40)
    monkeypatch.setitem(registry._REGISTRY, "toy/Reach", info)
    return info


@pytest.fixture
def study_file(tmp_path, toy_env):
    text = {
        "study": "toy_study", "overrides": ["env.name=toy/Reach", *TINY],
        "regimes": {"few": ["data.episodes=2"], "more": ["data.episodes=3"]},
        "arms": {"wm": ["model.world_model=true"], "nowm": ["model.world_model=false"]},
        "seeds": [0], "validation_episodes": 2, "test_episodes": 3,
        "results": str(tmp_path / "results"), "runs": str(tmp_path / "runs"),
    }
    path = tmp_path / "toy_study.yaml"
    path.write_text(json.dumps(text))  # JSON is YAML
    return path


class Killed(Exception):
    """Stands for the process being killed in the middle of a cell."""


def test_grid_runs_resumes_after_a_kill_and_reports_from_files(study_file, tmp_path):
    torch.manual_seed(0)
    study = Study(study_file)
    assert [c.name for c in study.cells] == ["few-wm-s0", "few-nowm-s0", "more-wm-s0", "more-nowm-s0"]
    ran = []

    def killed_in_second(s, cell):
        ran.append(cell.name)
        if len(ran) == 2:  # train one step of the second cell, then die inside it
            from worldagen_rl.train.pretrain import pretrain

            cfg = s.recipe(cell)
            from worldagen_rl.train.jobs import run_collect

            run_collect(cfg, progress=False)
            pretrain(cfg, progress=False, stop_after=1)
            raise Killed
        return run_cell(s, cell, progress=False)

    with pytest.raises(Killed):
        run_study(study, execute=killed_in_second)
    assert ran == ["few-wm-s0", "few-nowm-s0"]
    assert study.finished(Cell("few", "wm", 0)) is not None and study.finished(Cell("few", "nowm", 0)) is None
    # the same regime's store is shared by both arms: collected once
    assert len(list((tmp_path / "runs" / "stores").iterdir())) == 1

    ran.clear()
    report = run_study(study, execute=lambda s, c: ran.append(c.name) or run_cell(s, c, progress=False))
    assert ran == ["few-nowm-s0", "more-wm-s0", "more-nowm-s0"]  # the finished cell skipped
    steps = [json.loads(line)["step"] for line in (tmp_path / "runs" / "few-nowm-s0" / "losses.jsonl").read_text().splitlines()]
    assert steps == [1, 2], "the killed cell's training resumed where it stopped"
    cell = json.loads((tmp_path / "results" / "cells" / "few-nowm-s0.json").read_text())
    assert cell["figures"]["validation"]["first_seed"] == 100_000 and cell["figures"]["test"]["first_seed"] == 500_000
    assert [s for s, _ in cell["figures"]["test"]["per_episode"]] == [500_000, 500_001, 500_002]
    assert cell["recipe"]["model"]["world_model"] is False and cell["code"]["commit"]

    # the report from the cell files alone equals the one written during the run
    assert build_report(Study(study_file)) == report == json.loads((tmp_path / "results" / "report.json").read_text())
    assert not report["flagged"] and not report["missing"]
    assert [p["regime"] for p in report["paired"]] == ["few", "more"]
    assert all(p["test"]["pairs"] == 3 for p in report["paired"])
    assert (tmp_path / "results" / "success.png").stat().st_size > 0
    from worldagen_rl.cli import main

    assert main(["study", str(study_file), "--report"]) == 0
    assert build_report(Study(study_file)) == report

    # nothing left to do: a rerun executes no cell
    ran.clear()
    run_study(study, execute=lambda s, c: ran.append(c.name))
    assert ran == []


def _fake_result(study, cell, outcomes, **change):
    result = {
        "study": study.spec.study, "cell": {"regime": cell.regime, "arm": cell.arm, "seed": cell.seed, "name": cell.name},
        "recipe_hash": study.recipe_hash(cell), "code": {"commit": "abc", "tree": "t1", "dirty": False},
        "recipe": OmegaConf.to_container(study.recipe(cell), resolve=True),
        # the study asks 2 validation and 3 test episodes: validation plays the first two outcomes
        "figures": {split: {"success": sum(o) / len(o), "low": 0.0, "high": 1.0, "episodes": len(o),
                            "first_seed": first, "per_episode": [[first + k, ok] for k, ok in enumerate(o)]}
                    for split, first, o in (("validation", 100_000, outcomes[:2]), ("test", 500_000, outcomes))},
    }
    result.update(change)
    return result


def test_report_flags_cells_of_another_recipe_or_commit(study_file, tmp_path):
    study = Study(study_file)
    cells = tmp_path / "results" / "cells"
    cells.mkdir(parents=True)
    wm, nowm = [True, True, True], [True, False, False]
    for cell in study.cells:
        result = _fake_result(study, cell, wm if cell.arm == "wm" else nowm)
        (cells / f"{cell.name}.json").write_text(json.dumps(result))
    report = build_report(study)
    assert not report["flagged"]
    few = next(p for p in report["paired"] if p["regime"] == "few")
    assert (few["test"]["won"], few["test"]["lost"], few["test"]["p"]) == (2, 0, mcnemar_exact(2, 0))

    other_recipe = _fake_result(study, Cell("few", "wm", 0), [False] * 3)
    other_recipe["recipe"]["optim"]["lr"] = 0.5
    (cells / "few-wm-s0.json").write_text(json.dumps(other_recipe))
    other_code = _fake_result(study, Cell("more", "nowm", 0), nowm, code={"commit": "def", "tree": "t2", "dirty": False})
    (cells / "more-nowm-s0.json").write_text(json.dumps(other_code))
    stray = _fake_result(study, Cell("few", "wm", 0), wm)
    stray["cell"] = {"regime": "x", "arm": "wm", "seed": 9, "name": "x-wm-s9"}
    (cells / "stray.json").write_text(json.dumps(stray))
    report = build_report(study)
    why = {f["file"]: f["why"] for f in report["flagged"]}
    assert why["few-wm-s0.json"] == "run from another recipe than the study's (optim.lr: 0.5 in the cell, 0.001 in the study)"
    assert why["more-nowm-s0.json"].startswith("run at another code version")
    assert why["stray.json"] == "not a cell of this study's grid"
    # flagged cells are in no pooled figure and no paired test
    assert {(p["regime"], p["arm"]) for p in report["pooled"]} == {("few", "nowm"), ("more", "wm")}
    assert report["paired"] == [] and set(report["missing"]) == {"few-wm-s0", "more-nowm-s0"}
    assert "Flagged" in study_mod.report_markdown(report)
    # the flagged file is not taken for a finished cell: a rerun would run it again
    assert study.finished(Cell("few", "wm", 0)) is None
    # a key the schema gained since a cell ran (at its default) is the same run; another value is not
    old = _fake_result(study, Cell("more", "wm", 0), wm)
    del old["recipe"]["train"]["eval_every"]
    assert study.difference(Cell("more", "wm", 0), old) is None
    old["recipe"]["train"]["gone"] = 1
    assert study.difference(Cell("more", "wm", 0), old) == "train.gone: in the cell's recipe, not in today's schema"
    # a model key recorded as None (before the model group held WorldAgenConfig's defaults: "the preset's")
    # is the same run where today's value is the one that preset gives; another value is not
    old = _fake_result(study, Cell("more", "wm", 0), wm)
    old["recipe"]["model"]["mlp_width"] = None  # stood for the preset's 384; the study sets 64
    old["recipe"]["model"]["decoder_width"] = None  # stood for the preset's 64, the study's too
    assert study.difference(Cell("more", "wm", 0), old) == "model.mlp_width: None in the cell, 64 in the study"
    old["recipe"]["model"]["mlp_width"] = 64
    assert study.difference(Cell("more", "wm", 0), old) is None
    short = _fake_result(study, Cell("more", "wm", 0), wm[:2])
    assert study.difference(Cell("more", "wm", 0), short) == "test: 2 episodes in the cell, the study asks 3"


def test_bad_study_files_are_one_line(tmp_path, toy_env):
    path = tmp_path / "s.yaml"
    for text, words in [
        ('{"study": "x", "regimes": {}, "arms": {"a": []}}', "regimes: expected at least one regime"),
        ('{"study": "x", "regimes": {"r": []}, "arms": {"a": [], "b": []}, "compare": ["a", "c"]}', "compare: expected two"),
        ('{"study": "x", "regimes": {"r": ["model.n=9"]}, "arms": {"a": []}}', "model.n"),
        ('{"study": "x", "regimes": {"r": []}, "arms": {"a": []}, "bogus": 1}', "bogus"),
    ]:
        path.write_text(text)
        with pytest.raises(RecipeError, match=words):
            Study(path)
    from worldagen_rl.cli import main

    assert main(["study", str(tmp_path / "nope.yaml")]) == 2


def test_commit_puts_the_cell_file_alone_in_a_commit(tmp_path, monkeypatch):
    import subprocess

    repo = tmp_path / "repo"
    (repo / "docs" / "cells").mkdir(parents=True)
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, check=True, capture_output=True, text=True).stdout
    git("init", "-q")
    git("config", "user.email", "t@t"), git("config", "user.name", "t")
    (repo / "other.txt").write_text("x")
    git("add", "other.txt"), git("commit", "-qm", "first")
    (repo / "other.txt").write_text("changed, not to be committed")
    cell = repo / "docs" / "cells" / "a.json"
    cell.write_text("{}")
    monkeypatch.chdir(repo)  # the runner gives paths relative to where it runs
    study_mod._commit(Path("docs/cells/a.json"), "cell a")
    assert git("log", "-1", "--format=%s").strip() == "cell a"
    assert git("show", "--name-only", "--format=", "HEAD").split() == ["docs/cells/a.json"]
    assert "other.txt" in git("status", "--porcelain")


STUDIES = sorted(Path(__file__).resolve().parents[2].joinpath("recipes", "studies").glob("*.yaml"))


@pytest.mark.parametrize("path", STUDIES, ids=[p.name for p in STUDIES])
def test_every_shipped_study_loads_with_every_cell_recipe(path):
    from worldagen_rl.recipe import check_env

    study = Study(path)  # loads and checks every cell's recipe
    assert len(study.cells) == len(study.spec.regimes) * len(study.spec.arms) * len(study.spec.seeds)
    for cell in study.cells[:: len(study.spec.arms)]:
        cfg = study.recipe(cell, "test" if study.spec.test_episodes else "validation")
        check_env(cfg, str(path))
        assert cfg.eval.split in ("validation", "test") and cfg.eval.seed is None


def test_the_wm_lift_quickstart_regime_is_the_quickstart():
    # the study's ceiling case is the shipped quickstart: the same recipe but where and how fast it runs
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.train.jobs import quickstart_recipe

    root = Path(__file__).resolve().parents[2]
    study = Study(root / "recipes" / "studies" / "wm_lift.yaml")
    cell = next(c for c in study.cells if c.name == "quickstart-wm-s0")
    cell_recipe = study_mod._flatten(study_mod._identity(OmegaConf.to_container(study.recipe(cell), resolve=True)))
    # the quickstart as it was shipped when the study ran: 1,000 steps (600 since issue 25), which the regime names
    shipped = study_mod._flatten(study_mod._identity(OmegaConf.to_container(
        load_recipe(quickstart_recipe(), ["train.steps=1000"]))))
    assert {"eval.split", "eval.episodes", "eval.seed"} <= set(study_mod._NOT_IDENTITY)  # left out with the paths
    assert cell_recipe == shipped
