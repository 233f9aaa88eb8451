"""The study runner on a toy env and a tiny model: a 2 x 2 x 1 grid, a killed run, the report, flagged cells."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from worldagen_rl.envs import registry
from worldagen_rl.recipe import RecipeError, recipe_dict
from worldagen_rl.app import study as study_mod
from worldagen_rl.acting.metrics import SuccessRate, mcnemar_exact
from worldagen_rl.train.pretrain import read_records
from worldagen_rl.app.study import FIGURES_DIGEST, Cell, Study, build_report, run_cell, run_study

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
from _study_kill import toy_info  # noqa: E402

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=16", "data.batch_size=4", "data.workers=1", "train.log_every=1",
    "train.checkpoint_every=1", "train.steps=2", "logger.backend=", "env.horizon=12", "data.stop_after_success=12",
    "model.m=2", "model.units=2",
]


@pytest.fixture
def toy_env(monkeypatch):
    info = toy_info()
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
            from worldagen_rl.app.jobs import run_collect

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
    steps = [json.loads(line)["step"] for line in (study.run_dir(Cell("few", "nowm", 0)) / "losses.jsonl").read_text().splitlines()]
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


def _fake_result(study, cell, outcomes, sealed=True, **change):
    result = {
        "study": study.spec.study, "cell": {"regime": cell.regime, "arm": cell.arm, "seed": cell.seed, "name": cell.name},
        "recipe_hash": study.recipe_hash(cell), "code": {"commit": "abc", "tree": "t1", "dirty": False},
        "recipe": recipe_dict(study.recipe(cell)),
        # the study asks 2 validation and 3 test episodes: validation plays the first two outcomes
        "figures": {split: {"success": rate.rate, "low": rate.low, "high": rate.high, "episodes": len(o),
                            "first_seed": first, "per_episode": [[first + k, ok] for k, ok in enumerate(o)]}
                    for split, first, o in (("validation", 100_000, outcomes[:2]), ("test", 500_000, outcomes))
                    for rate in [SuccessRate.of(o)]},
    }
    result.update(change)
    return study_mod.seal(result) if sealed else result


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
    from worldagen_rl.recipe import flat_keys, load_recipe
    from worldagen_rl.app.jobs import quickstart_recipe

    root = Path(__file__).resolve().parents[2]
    study = Study(root / "recipes" / "studies" / "wm_lift.yaml")
    cell = next(c for c in study.cells if c.name == "quickstart-wm-s0")
    cell_recipe = flat_keys(study_mod._identity(recipe_dict(study.recipe(cell))))
    # the quickstart as it was shipped when the study ran: 1,000 steps (600 since issue 25), which the regime names
    shipped = flat_keys(study_mod._identity(recipe_dict(
        load_recipe(quickstart_recipe(), ["train.steps=1000"]))))
    assert {"eval.split", "eval.episodes", "eval.seed"} <= set(study_mod._NOT_IDENTITY)  # left out with the paths
    assert cell_recipe == shipped


# -- issue 32: names, identity, digests, resume, the CI check, logging --------------------------------------
def _write_study(path, **spec):
    text = {"study": "s", "regimes": {"r": []}, "arms": {"a": []}, "seeds": [0], **spec}
    path.write_text(json.dumps(text))
    return path


@pytest.mark.parametrize("regimes, arms, words", [
    ({"r1-a": [], "r1": []}, {"b": [], "a-b": []}, "'r1-a': expected a name of letters, digits and _"),
    ({"../../x": []}, {"a": []}, "regimes: '../../x': expected a name"),
    ({"r": []}, {"a/b": []}, "arms: 'a/b': expected a name"),
    ({"r": []}, {"": []}, "arms: '': expected a name"),
    ({"lift": [], "Lift": []}, {"a": []}, "cells lift-a-s0 and Lift-a-s0 would share"),  # one file where case is ignored
])
def test_cell_names_are_injective_and_stay_inside_the_study(tmp_path, toy_env, regimes, arms, words):
    # before: r1-a x b and r1 x a-b were both r1-a-b-s0 (the second resumed the first's checkpoint and
    # overwrote its result), and a regime ../../x wrote outside the study's folders
    path = _write_study(tmp_path / "s.yaml", regimes=regimes, arms=arms,
                        results=str(tmp_path / "results"), runs=str(tmp_path / "runs"))
    with pytest.raises(RecipeError, match=words):
        Study(path)
    from worldagen_rl.cli import main

    assert main(["study", str(path)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.yaml"], "nothing written"


def test_a_dropped_cell_must_be_of_the_grid(tmp_path, toy_env):
    path = _write_study(tmp_path / "s.yaml", dropped={"r-b-s0": "never"})
    with pytest.raises(RecipeError, match="dropped: 'r-b-s0': expected a cell of the grid"):
        Study(path)


def test_a_cell_is_what_it_reads_not_the_defaults_of_settings_it_never_uses(study_file, tmp_path):
    # the TTT defaults changed after the committed cells ran (ttt.explore random -> policy, ...): a cell
    # trains and evaluates, it never reads ttt.* or logger.*, so its identity leaves them out
    study = Study(study_file)
    cell = Cell("few", "wm", 0)
    result = _fake_result(study, cell, [True, False, True])
    result["recipe"]["ttt"].update(explore="random", windows=6, steps=1, val_fraction=0.0)
    del result["recipe"]["ttt"]["rollout_episodes"]
    result["recipe"]["logger"] = {"backend": "wandb", "project": "elsewhere"}
    result["recipe"]["run_name"] = "other"
    assert study.difference(cell, result) is None
    spec = json.loads(study_file.read_text())
    spec["overrides"] += ["ttt.steps=3", "ttt.explore=random", "logger.backend=csv"]
    other = tmp_path / "other.yaml"
    other.write_text(json.dumps(spec))
    assert Study(other).recipe_hash(cell) == study.recipe_hash(cell)
    assert Study(other).run_dir(cell) == study.run_dir(cell), "the same run: resumed, its evaluations reused"
    # another learning rate is another run: its own folder, never the old run's checkpoints or evaluations
    spec["overrides"] += ["optim.lr=0.5"]
    other.write_text(json.dumps(spec))
    assert Study(other).run_dir(cell) != study.run_dir(cell)
    assert Study(other).recipe(cell, "test").out_dir == str(Study(other).run_dir(cell) / "test")
    # what it reads still counts
    result["recipe"]["train"]["steps"] = 3
    assert study.difference(cell, result) == "train.steps: 3 in the cell, 2 in the study"
    assert set(study_mod._identity(result["recipe"])) == set(study_mod.CELL_READS)


def test_report_never_writes_empty_tables_over_the_readme(study_file, tmp_path):
    study = Study(study_file)
    results = tmp_path / "results"
    results.mkdir()
    readme = results / "README.md"
    readme.write_text(f"# toy\n{study_mod.TABLE_START}\nthe tables of the finished cells\n{study_mod.TABLE_END}\n")
    with pytest.raises(RecipeError, match="no finished cell to report .4 pending.; the report and the README's"):
        study_mod.write_report(study)
    from worldagen_rl.cli import main

    assert main(["study", str(study_file), "--report"]) == 2
    assert readme.read_text().count("the tables of the finished cells") == 1
    assert sorted(p.name for p in results.iterdir()) == ["README.md"]
    # a run that finishes nothing (another runner holds every cell) writes no report either
    assert run_study(study, execute=lambda s, c: pytest.fail("no cell to run"), limit=0)["cells"] == []
    assert sorted(p.name for p in results.iterdir()) == ["README.md"]


def _grid_files(study, tmp_path, sealed=True):
    cells = tmp_path / "results" / "cells"
    cells.mkdir(parents=True)
    for cell in study.cells:
        outcomes = [True, True, True] if cell.arm == "wm" else [False, False, False]
        (cells / f"{cell.name}.json").write_text(json.dumps(_fake_result(study, cell, outcomes, sealed=sealed), indent=1))
    return cells


def test_a_hand_edited_cell_file_is_flagged_everywhere_and_never_run_over(study_file, tmp_path, capsys):
    study = Study(study_file)
    cells = _grid_files(study, tmp_path)
    from worldagen_rl.cli import main

    assert main(["study", str(study_file), "--check"]) == 0
    # the cell at 100% while its episodes (and so the pooled row) say 0%
    path = cells / "few-nowm-s0.json"
    edited = json.loads(path.read_text())
    edited["figures"]["test"].update(success=1.0, low=0.439, high=1.0)
    path.write_text(json.dumps(edited))
    # a subtler edit: outcomes and rate changed together, consistently; only the digest says so
    path2 = cells / "more-nowm-s0.json"
    edited2 = json.loads(path2.read_text())
    rate = SuccessRate.of([True] * 3)
    edited2["figures"]["test"].update(success=rate.rate, low=rate.low, high=rate.high,
                                      per_episode=[[s, True] for s, _ in edited2["figures"]["test"]["per_episode"]])
    path2.write_text(json.dumps(edited2))
    capsys.readouterr()
    assert study.status(Cell("few", "nowm", 0)).why == "test: 100.0% stated, 0.0% in its episodes"
    assert main(["study", str(study_file), "--cells"]) == 0
    out = capsys.readouterr().out
    assert "few-nowm-s0                    flagged: test: 100.0% stated, 0.0% in its episodes" in out
    assert f"more-nowm-s0                   flagged: its figures are not those its {FIGURES_DIGEST} was made from" in out
    assert main(["study", str(study_file), "--check"]) == 1
    report = build_report(study)
    why = {f["file"]: f["why"] for f in report["flagged"]}
    assert set(why) == {"few-nowm-s0.json", "more-nowm-s0.json"}
    assert {(p["regime"], p["arm"]) for p in report["pooled"]} == {("few", "wm"), ("more", "wm")}
    assert "few-nowm-s0.json: test: 100.0% stated" in study_mod.report_markdown(report)
    # the runner leaves the evidence alone (neither runs the cell nor overwrites its file)
    before = path.read_text()
    run_study(study, execute=lambda s, c: pytest.fail(f"ran {c.name}"))
    assert path.read_text() == before
    # a copy of another cell's file under this cell's name is flagged too, as is a file that is no cell result
    path.write_text((cells / "few-wm-s0.json").read_text())
    assert study.status(Cell("few", "nowm", 0)).why == "holds the result of cell few-wm-s0 of study toy_study"
    path.write_text("{not json")
    assert study.status(Cell("few", "nowm", 0)).why == "not a cell result"


def test_unsealed_cells_are_read_with_a_notice_and_sealed_by_a_command(study_file, tmp_path, capsys):
    study = Study(study_file)
    cells = _grid_files(study, tmp_path, sealed=False)
    before = {p.name: json.loads(p.read_text()) for p in cells.iterdir()}
    with pytest.warns(UserWarning, match=r"no digest of its figures .* --seal` adds it") as said:
        assert study.finished(Cell("few", "wm", 0)) is not None
        assert not study.pending()
    assert len(said) == 1, "one notice per study, not one per read"
    from worldagen_rl.cli import main

    with pytest.warns(UserWarning):
        assert main(["study", str(study_file), "--check"]) == 1  # CI wants them sealed
    # a file whose figures disagree with its episodes is not sealed (sealing would bless the edit)
    bad = json.loads((cells / "more-wm-s0.json").read_text())
    bad["figures"]["validation"]["success"] = 0.0
    (cells / "more-wm-s0.json").write_text(json.dumps(bad))
    capsys.readouterr()
    with pytest.warns(UserWarning):
        assert main(["study", str(study_file), "--seal"]) == 0
    assert "sealed 3 cell files" in capsys.readouterr().out
    for path in cells.iterdir():
        now = json.loads(path.read_text())
        if path.name == "more-wm-s0.json":
            assert FIGURES_DIGEST not in now
            continue
        assert now.pop(FIGURES_DIGEST) and now == before[path.name], "figures and all else untouched"
    assert Study(study_file).status(Cell("more", "wm", 0)).state == "flagged"


@pytest.mark.parametrize("path", STUDIES, ids=[p.name for p in STUDIES])
def test_every_committed_study_is_complete_and_sealed(path, capsys, recwarn, monkeypatch):
    # what .ci/run checks: every cell of a committed study done (or dropped, with why), none flagged,
    # every file with its figures' digest; before issue 32 the TTT defaults' change made all 18 of
    # wm_lift's cells pending
    from worldagen_rl.cli import main

    monkeypatch.chdir(ROOT)
    study = Study(path)
    if not study.results.is_dir():
        pytest.skip(f"{path.name}: no committed results")
    assert main(["study", str(path.relative_to(ROOT)), "--check"]) == 0, capsys.readouterr()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(study.cells) and all(line.split()[1] in ("done", "dropped:") for line in lines)
    assert not [w for w in recwarn.list if "digest" in str(w.message)]
    report = build_report(study)
    assert not report["flagged"] and not report["missing"]
    # the committed report is the one these files give
    assert json.loads((study.results / "report.json").read_text()) == report


def test_ci_checks_every_committed_study():
    assert 'study "$s" --check' in (ROOT / ".ci" / "run").read_text()


def test_a_study_logs_each_finished_cell_only_with_logger_keys(study_file, tmp_path):
    spec = json.loads(study_file.read_text())
    fake = lambda s, c: _fake_result(s, c, [True, False, True], sealed=False, train={"units_per_s": 5.0, "losses": {"loss_arm": 0.25}})
    run_study(Study(study_file), execute=fake)
    assert not (tmp_path / "runs" / "logs").exists(), "no logger keys: nothing logged"
    for p in (tmp_path / "results" / "cells").iterdir():
        p.unlink()
    spec["logger"] = {"backend": "csv"}
    study_file.write_text(json.dumps(spec))
    run_study(Study(study_file), execute=fake)
    scalars = tmp_path / "runs" / "logs" / "study" / "scalars"
    assert (scalars / "test" / "more" / "nowm" / "success.csv").read_text().strip() == "0,0.6667"
    low = SuccessRate.of([True, False]).low
    assert (scalars / "validation" / "few" / "wm" / "success_low.csv").read_text().strip() == f"0,{low}"
    assert (scalars / "train" / "few" / "wm" / "loss_arm.csv").read_text().strip() == "0,0.25"
    spec["logger"] = {"backend": "nonsense"}
    study_file.write_text(json.dumps(spec))
    with pytest.raises(RecipeError, match=r"toy_study.yaml: logger.backend"):
        Study(study_file)


@pytest.mark.parametrize("point, step", [("after_checkpoint", 2), ("in_eval", 0)])
@pytest.mark.timeout(600)
def test_a_cell_killed_then_rerun_records_the_whole_runs_losses_and_throughput(study_file, tmp_path, point, step):
    # kill -9 right after the last checkpoint (pretraining done, not returned) or during the evaluation,
    # then rerun: the rerun's pretraining has nothing left to train; before issue 32 the cell file then
    # recorded train.losses {} and units_per_s 0.0
    spec = json.loads(study_file.read_text())
    spec.update(regimes={"few": ["data.episodes=2"]}, arms={"wm": ["model.world_model=true"]},
                validation_episodes=1, test_episodes=0)
    study_file.write_text(json.dumps(spec))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(HERE / "_study_kill.py"), point, str(step), str(study_file)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=500)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    study = Study(study_file)
    cell = study.cells[0]
    assert study.status(cell).state == "pending"
    run_study(study, progress=False)
    result = json.loads(study.cell_file(cell).read_text())
    records = read_records(study.run_dir(cell) / "losses.jsonl")
    assert [r["step"] for r in records] == [1, 2]
    assert result["train"]["losses"] == {k: v for k, v in records[-1].items() if k.startswith("loss_")}
    assert set(result["train"]["losses"]) >= {"loss_arm", "loss_obs"}
    assert result["train"]["steps"] == 2 and result["train"]["units_per_s"] > 0
    # the killed call's start and the rerun's are both in the run's journal
    journal = read_records(study.run_dir(cell) / study_mod._JOURNAL)
    assert [e["step"] for e in journal] == [0, 2]


def test_a_cell_of_another_recipe_is_run_again_and_its_old_file_kept(study_file, tmp_path):
    study = Study(study_file)
    cells = _grid_files(study, tmp_path)
    old = json.loads((cells / "few-wm-s0.json").read_text())
    old["recipe"]["optim"]["lr"] = 0.5
    old["finished"] = "2026-01-02T03:04:05+00:00"
    (cells / "few-wm-s0.json").write_text(json.dumps(old))
    ran = []
    run_study(study, execute=lambda s, c: ran.append(c.name) or _fake_result(s, c, [True] * 3))
    assert ran == ["few-wm-s0"]
    assert json.loads((cells / "superseded" / "few-wm-s0-2026-01-02T030405+0000.json").read_text()) == old
    assert study.status(Cell("few", "wm", 0)).state == "done" and not build_report(study)["flagged"]
