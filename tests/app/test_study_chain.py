"""Chained studies (``train_chunk``, ``eval_shard_episodes``) on the toy env: one run cut into cells gives the
figures of the uncut run; a killed chain resumes at its next cell; runners wait for the cells before."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from worldagen_rl.app import study as study_mod
from worldagen_rl.app.study import Study, build_report, run_chain_cell, run_study
from worldagen_rl.acting.metrics import SuccessRate
from worldagen_rl.envs import registry
from worldagen_rl.io import sha256_file
from worldagen_rl.recipe import RecipeError
from worldagen_rl.train.pretrain import pretrain, read_records

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(HERE.parent / "data")]
from _study_kill import toy_info  # noqa: E402
from test_study import TINY  # noqa: E402

#: 4 steps, a checkpoint every 2: two train cells of 2 steps each where train_chunk is 2
STEPS = [*[k for k in TINY if not k.startswith(("train.steps", "train.checkpoint_every"))],
         "train.steps=4", "train.checkpoint_every=2"]


def _loose_toy(*, size=16, seed=None, **kwargs):
    """The toy env where an episode succeeds by the parity of where it ends (on a 0.1 grid): about half the
    episodes succeed, each by its scene and every action the policy took, so that a shard playing another
    episode than the uncut evaluation shows in the figures."""
    from _toy_env import ToyReachEnv

    class Loose(ToyReachEnv):
        def _obs(self):
            td, _ = super()._obs()
            success = bool((self.pos * 10).floor().sum() % 2 == 0)
            td.set("success", torch.tensor([success]))
            return td, success

    env = Loose(size=size, horizon=40, terminate_on_success=False)  # demonstrations as long as the toy's
    if seed is not None:
        env.set_seed(seed)
    return env


@pytest.fixture
def toy_env(monkeypatch):
    info = toy_info()
    monkeypatch.setitem(registry._REGISTRY, "toy/Reach", dataclasses.replace(info, factory=_loose_toy))


def _study(tmp_path, name, **keys):
    spec = {
        "study": "toy_chain", "overrides": ["env.name=toy/Reach", *STEPS],
        "regimes": {"few": ["data.episodes=2"]},
        "arms": {"wm": ["model.world_model=true"], "nowm": ["model.world_model=false"]},
        "seeds": [0], "validation_episodes": 2, "test_episodes": 3,
        "results": str(tmp_path / name / "results"), "runs": str(tmp_path / name / "runs"), **keys,
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(json.dumps(spec))
    return path


class Killed(Exception):
    """Stands for the process being killed in the middle of a cell."""


@pytest.mark.timeout(900)
def test_a_killed_chunked_sharded_study_resumes_and_gives_the_uncut_runs_figures(tmp_path, toy_env):
    whole = Study(_study(tmp_path, "whole"))
    report = run_study(whole, progress=False)
    chained = Study(_study(tmp_path, "cut", train_chunk=2, eval_shard_episodes=2))
    names = [c.name for c in chained.chain]
    assert names == ["few-collect-t0",
                     "few-wm-s0-train2", "few-wm-s0-train4", "few-wm-s0-validation", "few-wm-s0-test-0-2",
                     "few-wm-s0-test-2-3",
                     "few-nowm-s0-train2", "few-nowm-s0-train4", "few-nowm-s0-validation", "few-nowm-s0-test-0-2",
                     "few-nowm-s0-test-2-3"]
    ran = []

    def killed_in_the_second_chunk(s, cell):
        ran.append(cell.name)
        if cell.name == "few-wm-s0-train4":  # one step past the chunk's start, no checkpoint, then die
            pretrain(s.chain_recipe(cell), progress=False, stop_after=1)
            raise Killed
        return run_chain_cell(s, cell, progress=False)

    with pytest.raises(Killed):
        run_study(chained, execute=killed_in_the_second_chunk)
    assert ran == names[:3]
    assert [chained.status(c).state for c in chained.chain[:3]] == ["done", "done", "pending"]
    ran.clear()
    cut = run_study(Study(chained.path), execute=lambda s, c: ran.append(c.name) or run_chain_cell(s, c, progress=False))
    assert ran == names[2:], "the rerun starts at the killed cell"

    # the cut run trained the same stream: the same losses at every step and the same final weights, bit for bit
    run_whole, run_cut = (s.run_dir(s.cells[0]) for s in (whole, chained))
    assert read_records(run_cut / "losses.jsonl") == read_records(run_whole / "losses.jsonl")
    for step in (2, 4):
        file = f"checkpoints/step-{step:06d}/model.safetensors"
        assert sha256_file(run_cut / file) == sha256_file(run_whole / file)
    train4 = json.loads(chained.cell_file(chained.chain[2]).read_text())
    assert train4["figures"]["from_step"] == 2 and train4["weights_sha256"] == sha256_file(
        run_whole / "checkpoints/step-000004/model.safetensors")
    test = json.loads(chained.cell_file(chained.chain[5]).read_text())
    assert test["shard"] == {"split": "test", "first": 2, "last": 3, "of": 3}
    assert [s for s, _ in test["figures"]["test"]["per_episode"]] == [500_002]
    for key in ("seconds", "peak_memory_mb", "load_before", "load_after", "host", "command", "code",
                "recipe_sha256", "recipe", "weights_sha256", "figures_sha256"):
        assert key in test, key
    assert set(test["recipe"]) == set(study_mod.CELL_READS) and "eval" not in train4["recipe"]

    # the shards pooled: the uncut run's episodes (seed and outcome, in its order), figures, intervals and pairs
    # on (training seed, scene)
    for cell in whole.cells:
        uncut = json.loads(whole.cell_file(cell).read_text())["figures"]
        pooled = study_mod._pooled_run(chained, cell, {c: chained.status(c) for c in chained.chain})["figures"]
        for split in ("validation", "test"):
            assert pooled[split]["per_episode"] == uncut[split]["per_episode"], (cell.name, split)
    outcomes = {ok for cell in whole.cells for split in ("validation", "test")
                for _, ok in json.loads(whole.cell_file(cell).read_text())["figures"][split]["per_episode"]}
    assert outcomes == {True, False}, "outcomes differ by episode: a shard playing others' episodes would show"
    assert cut == report == build_report(Study(chained.path))
    assert all(p["test"]["pairs"] == 3 for p in cut["paired"])
    ran.clear()
    run_study(Study(chained.path), execute=lambda s, c: ran.append(c.name))
    assert ran == [], "a finished chain runs nothing"

    # a machine that starts empty (no stores, no checkpoints) with one shard left: the cell collects the store
    # again and trains the run again from step 0 before it plays, to the weights its train cell recorded
    shutil.rmtree(chained.runs)
    chained.cell_file(chained.chain[5]).unlink()
    assert Study(chained.path).status(chained.chain[5]).state == "pending"
    run_study(Study(chained.path), progress=False)
    again = json.loads(chained.cell_file(chained.chain[5]).read_text())
    assert again["weights_sha256"] == train4["weights_sha256"] and again["figures"] == test["figures"]
    assert build_report(Study(chained.path)) == report


@pytest.mark.timeout(600)
def test_a_chain_killed_by_sigkill_in_a_train_cell_resumes_it(tmp_path, monkeypatch):
    # kill -9 with the checkpoint of the chunk's end renamed into place but ``last`` not yet moved to it:
    # the rerun trains that chunk from ``last`` again, and the evaluation measures that chunk's weights
    monkeypatch.setitem(registry._REGISTRY, "toy/Reach", toy_info())  # the toy the killed process plays
    path = _study(tmp_path, "sigkill", arms={"wm": ["model.world_model=true"]}, train_chunk=2,
                  validation_episodes=1, test_episodes=0)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(HERE / "_study_kill.py"), "before_pointer", "4", str(path)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=500)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    study = Study(path)
    assert [study.status(c).state for c in study.chain] == ["done", "done", "pending", "pending"]
    killed = sha256_file(study.run_dir(study.cells[0]) / "checkpoints" / "step-000004" / "model.safetensors")
    run_study(study, progress=False)
    train4 = json.loads(study.cell_file(study.chain[2]).read_text())
    assert train4["figures"]["from_step"] == 2
    # steps 3 and 4 trained again in this process from the killed one's step 2: the same weights, bit for bit
    assert train4["weights_sha256"] == killed
    assert [r["step"] for r in read_records(study.run_dir(study.cells[0]) / "losses.jsonl")] == [1, 2, 3, 4]
    assert json.loads(study.cell_file(study.chain[3]).read_text())["weights_sha256"] == train4["weights_sha256"]
    assert all(study.status(c).state == "done" for c in study.chain)


def _fake(study, cell, outcomes=(True, False, True), weights="w" * 64):
    """A chain cell's result as run_chain_cell writes it, without running anything."""
    result = {"study": study.spec.study, "cell": {"kind": cell.kind, "name": cell.name, "regime": cell.regime},
              "code": {"commit": "abc", "tree": "t1", "dirty": False}, "recipe": study.reads(cell)}
    if cell.kind == "collect":
        result["figures"] = {"episodes_in_store": 2, "attempts": 2}
    elif cell.kind == "train":
        result.update(figures={"steps": cell.end, "from_step": cell.end - 2}, weights_sha256=weights)
    else:
        first = 100_000 if cell.split == "validation" else 500_000
        episodes = [[first + k, outcomes[k]] for k in range(cell.first, cell.last)]
        rate = SuccessRate.of(ok for _, ok in episodes)
        result.update(shard=study.shard(cell), weights_sha256=weights, figures={cell.split: {
            "success": rate.rate, "low": rate.low, "high": rate.high, "episodes": rate.episodes,
            "first_seed": episodes[0][0], "per_episode": episodes}})
    return result


def test_runners_sharing_a_chain_never_start_a_cell_before_the_cells_it_depends_on(tmp_path, toy_env, monkeypatch):
    monkeypatch.setattr(study_mod, "POLL_SECONDS", 0.02)
    path = _study(tmp_path, "jobs", train_chunk=2, eval_shard_episodes=1)
    started, finished, lock = [], set(), threading.Lock()

    def execute(s, cell):
        with lock:
            assert all(d.name in finished for d in s.depends(cell)), f"{cell.name} before {s.depends(cell)}"
            started.append(cell.name)
        time.sleep(0.05)
        result = _fake(s, cell)
        with lock:  # the runner writes the file just after this returns: done once it is there
            finished.add(cell.name)
        return result

    errors = []

    def runner():  # two runners, each with its own Study, as two processes have
        try:
            run_study(Study(path), execute=execute)
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=runner) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    study = Study(path)
    assert sorted(started) == sorted(c.name for c in study.chain), "each cell once"
    assert all(study.status(c).state == "done" for c in study.chain)


def test_cells_lists_the_chain_and_what_each_waits_for(tmp_path, toy_env, capsys):
    from worldagen_rl.cli import main

    path = _study(tmp_path, "list", train_chunk=2)
    study = Study(path)
    cells = study.results / "cells"
    cells.mkdir(parents=True)
    first = study.chain[0]
    (cells / f"{first.name}.json").write_text(json.dumps(study_mod.seal(_fake(study, first))))
    capsys.readouterr()
    assert main(["study", str(path), "--cells"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == [c.name for c in study.chain]
    assert lines[0].split()[1] == "done"
    assert "pending: ready to run" in lines[1] and "pending: after few-wm-s0-train2" in lines[2]
    assert "pending: after few-wm-s0-train4" in lines[3]
    assert main(["study", str(path), "--check"]) == 1


def test_a_chain_cell_of_another_recipe_is_superseded_and_other_weights_are_flagged(tmp_path, toy_env):
    path = _study(tmp_path, "stale", train_chunk=2)
    study = Study(path)
    cells = study.results / "cells"
    cells.mkdir(parents=True)
    for cell in study.chain:
        (cells / f"{cell.name}.json").write_text(json.dumps(study_mod.seal(_fake(study, cell))))
    assert all(study.status(c).state == "done" for c in study.chain)
    # an evaluation of weights its run's last train cell did not train: flagged, never pooled
    test = next(c for c in study.chain if c.name == "few-nowm-s0-test")
    (cells / f"{test.name}.json").write_text(json.dumps(study_mod.seal(_fake(study, test, weights="v" * 64))))
    assert study.status(test).why == "measured weights vvvvvvvvvvvv, not those few-nowm-s0-train4 trained (wwwwwwwwwwww)"
    report = build_report(study)
    assert [f["file"] for f in report["flagged"]] == ["few-nowm-s0-test.json"]
    assert [(c["cell"], "test" in c) for c in report["cells"]] == [("few-wm-s0", True), ("few-nowm-s0", False)]
    assert report["missing"] == ["few-nowm-s0-test"] and report["paired"][0]["test"]["pairs"] == 0
    # a train cell of another learning rate: run again, its old file kept
    train = next(c for c in study.chain if c.name == "few-wm-s0-train2")
    old = _fake(study, train)
    old["recipe"]["optim"]["lr"] = 0.5
    old["finished"] = "2026-01-02T03:04:05+00:00"
    (cells / f"{train.name}.json").write_text(json.dumps(study_mod.seal(old)))
    assert study.status(train).why.startswith("its file holds another recipe's result (optim.lr: 0.5 in the cell")
    ran = []
    run_study(study, execute=lambda s, c: ran.append(c.name) or _fake(s, c))
    assert ran == ["few-wm-s0-train2"]  # the flagged evaluation is left as it is
    assert (cells / "superseded" / "few-wm-s0-train2-2026-01-02T030405+0000.json").is_file()


def test_bad_chain_keys_are_one_line(tmp_path, toy_env):
    with pytest.raises(RecipeError, match=r"train_chunk: 3 is not a multiple of cell few-wm-s0's train.checkpoint_every"):
        Study(_study(tmp_path, "odd", train_chunk=3))
    with pytest.raises(RecipeError, match="test_episodes: 3, but cell few-wm-s0's eval.init_states names 2 initial"):
        Study(_study(tmp_path, "states", train_chunk=2, overrides=["env.name=toy/Reach", *STEPS,
                                                                    "eval.init_states=[0,1]"]))
    with pytest.raises(RecipeError, match="eval_shard_episodes: expected a number >= 0"):
        Study(_study(tmp_path, "neg", eval_shard_episodes=-1))
    with pytest.raises(RecipeError, match="--backend ray runs a study's grid cells whole"):
        from worldagen_rl.app.study import main

        main([str(_study(tmp_path, "ray", train_chunk=2)), "--backend", "ray"])


def test_commit_puts_each_chain_cell_in_its_own_commit(tmp_path, toy_env, monkeypatch):
    repo = tmp_path / "repo"
    repo.mkdir()
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, check=True, capture_output=True, text=True).stdout
    git("init", "-q")
    git("config", "user.email", "t@t"), git("config", "user.name", "t")
    (repo / "x").write_text("x")
    git("add", "x"), git("commit", "-qm", "first")
    path = _study(repo, "c", train_chunk=2, eval_shard_episodes=2)
    study = Study(path)
    run_study(study, commit=True, execute=lambda s, c: study_mod.seal(_fake(s, c)) | {"seconds": 1.0})
    subjects = git("log", "--format=%s").splitlines()[::-1][1:]
    assert len(subjects) == len(study.chain)
    assert subjects[0] == "study toy_chain: cell few-collect-t0: 2 demonstrations in the store (2 attempts) (1 s)"
    assert subjects[1] == "study toy_chain: cell few-wm-s0-train2: steps 0-2, weights wwwwwwwwwwww (1 s)"
    assert subjects[4] == "study toy_chain: cell few-wm-s0-test-0-2: test 50% of 2 (1 s)"
    assert git("show", "--name-only", "--format=", "HEAD").split() == ["c/results/cells/few-nowm-s0-test-2-3.json"]
