"""SIGKILL of a TTT run at several points, then the same run again: finished scenes are kept, the rest resumes.

The killed process (``_ttt_kill.py``) runs the toy TTT loop and kills itself
inside the window named by the kill point. The rerun must keep every scene
that was finished (its result file byte for byte, and it is not measured
again), recompute the others, and end with the uninterrupted run's figures.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import _toy_ttt
from _close import close
from worldagen_rl.io import sha256_file
from worldagen_rl.recipe import RecipeError
from worldagen_rl.train.checkpoint import CheckpointError
from worldagen_rl.ttt.identity import read_scene
from worldagen_rl.ttt.loop import run_scenes
from worldagen_rl.ttt.report import write_report

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
TIMES = ("explore_s", "adapt_s")

#: kill point -> (scene count K, scenes finished after the kill)
KILL_POINTS = {
    "mid_adapt-1": ("mid_adapt", 1, 0),
    "after_adapter-2": ("after_adapter", 2, 1),
    "mid_result-2": ("mid_result", 2, 1),
    "after_scene-2": ("after_scene", 2, 2),
    "mid_report": ("mid_report", 0, 3),
}


def _figures(scene: dict) -> dict:
    """A scene's result without its wall times and folder (everything else must repeat exactly)."""
    out = {k: v for k, v in scene.items() if k not in TIMES}
    out["adapter_file"] = Path(scene["adapter_file"]).name  # the run folders differ
    # the file's own digest: its header's key order varies from one write to the next (checked against the file)
    out["adapter_sha256"] = scene["adapter_sha256"] is not None
    out["adaptation"] = {k: v for k, v in scene["adaptation"].items() if k not in TIMES}
    return out


def _run(out: Path, scenes=_toy_ttt.SCENES):
    torch.set_num_threads(1)
    parts = _toy_ttt.make_parts()
    results = run_scenes(parts, _toy_ttt.settings(scenes=scenes), out, progress=False)
    return parts, write_report(results, out)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    _, payload = _run(tmp_path_factory.mktemp("ttt_reference"))
    return [_figures(s) for s in payload["scenes"]]


#: the fast suite kills at three points; the slow one at all five
FAST = ("mid_adapt-1", "mid_result-2", "mid_report")


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in KILL_POINTS])
@pytest.mark.timeout(600)
def test_sigkill_then_rerun_keeps_finished_scenes(name, reference, tmp_path):
    point, k, finished = KILL_POINTS[name]
    out = tmp_path / "ttt"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(HERE / "_ttt_kill.py"), point, str(k), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]

    scenes = sorted((out / "scenes").glob("*.json")) if (out / "scenes").is_dir() else []
    assert len(scenes) == finished
    kept = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in scenes}
    for p in scenes:  # what survived is complete and is the uninterrupted run's
        assert any(close(_figures(json.loads(p.read_bytes())["result"]), want) for want in reference), p.name
    if finished:
        partial = json.loads((out / "ttt_partial.json").read_text())  # never torn; written after the scene file
        assert len(partial["scenes"]) in (finished - 1, finished)

    parts, payload = _run(out)
    assert close([_figures(s) for s in payload["scenes"]], reference)
    assert len(parts.evaluate.calls) == 2 * (3 - finished), "a finished scene is not measured again"
    for file, (data, mtime) in kept.items():
        assert (out / "scenes" / file).read_bytes() == data and (out / "scenes" / file).stat().st_mtime_ns == mtime
    assert json.loads((out / "ttt.json").read_text()) == json.loads(json.dumps(payload))
    assert not (out / "ttt_partial.json").exists()
    assert [p.name for p in out.rglob(".*.tmp*")] == []
    for scene in payload["scenes"]:
        assert Path(scene["adapter_file"]).is_file() and (out / f"frames_{scene['scene']}.png").is_file()
        assert sha256_file(scene["adapter_file"]) == scene["adapter_sha256"]


def test_a_finished_run_run_again_recomputes_nothing(tmp_path):
    _run(tmp_path, scenes=_toy_ttt.SCENES[:1])
    before = (tmp_path / "ttt.json").read_text()
    parts, payload = _run(tmp_path, scenes=_toy_ttt.SCENES[:1])
    assert parts.evaluate.calls == []
    assert [_figures(s) for s in payload["scenes"]] == [_figures(s) for s in json.loads(before)["scenes"]]


def test_damaged_or_foreign_scene_results_are_refused_by_name(tmp_path):
    parts = _toy_ttt.make_parts()
    settings = _toy_ttt.settings(scenes=[{"mass": 2.0}])
    (result,) = run_scenes(parts, settings, tmp_path, progress=False)
    file = tmp_path / "scenes" / f"{result['scene']}.json"
    assert read_scene(file, settings) == result

    with pytest.raises(RecipeError, match=rf"{file.name}: finished with ttt.lr=0.005, this run asks ttt.lr=0.001"):
        run_scenes(parts, _toy_ttt.settings(scenes=[{"mass": 2.0}], lr=1e-3), tmp_path, progress=False)
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"{file.name}: not a TTT scene result"):
        run_scenes(parts, settings, tmp_path, progress=False)
    assert file.read_bytes() == data[: len(data) // 2], "nothing is overwritten"
    assert len(parts.evaluate.calls) == 2


def test_a_result_written_before_a_setting_existed_reads_as_its_default(tmp_path):
    parts = _toy_ttt.make_parts()
    settings = _toy_ttt.settings(scenes=[{"mass": 2.0}])
    (result,) = run_scenes(parts, settings, tmp_path, progress=False)
    file = tmp_path / "scenes" / f"{result['scene']}.json"
    saved = json.loads(file.read_text())
    del saved["settings"]["evaluate"]  # as an older run wrote it
    file.write_text(json.dumps(saved))
    assert read_scene(file, settings) == result
    with pytest.raises(RecipeError, match="ttt.evaluate=True, this run asks ttt.evaluate=False"):
        read_scene(file, _toy_ttt.settings(scenes=[{"mass": 2.0}], evaluate=False))


def test_a_run_that_never_explores_keeps_its_scenes_whatever_the_exploration_was(tmp_path):
    parts = _toy_ttt.make_parts()
    never = _toy_ttt.settings(scenes=[{"mass": 2.0}], trigger="never")
    (result,) = run_scenes(parts, never, tmp_path / "never", progress=False)
    file = tmp_path / "never" / "scenes" / f"{result['scene']}.json"
    assert read_scene(file, _toy_ttt.settings(scenes=[{"mass": 2.0}], trigger="never", explore="policy")) == result
    (adapted,) = run_scenes(parts, _toy_ttt.settings(scenes=[{"mass": 2.0}]), tmp_path / "always", progress=False)
    file = tmp_path / "always" / "scenes" / f"{adapted['scene']}.json"
    with pytest.raises(RecipeError, match="ttt.explore='random', this run asks ttt.explore='policy'"):
        read_scene(file, _toy_ttt.settings(scenes=[{"mass": 2.0}], explore="policy"))
    # online adapts on the episodes themselves and reads no exploration either
    saved = json.loads(file.read_text())
    saved["settings"]["online"] = True  # as an online run over random exploration's settings wrote it
    file.write_text(json.dumps(saved))
    assert read_scene(file, _toy_ttt.settings(scenes=[{"mass": 2.0}], explore="policy", online=True)) == adapted


def test_a_non_finite_loss_stops_the_run_naming_it_and_the_rerun_resumes(tmp_path, monkeypatch, reference):
    from worldagen_rl.objectives.loss import WorldAgenLoss
    from worldagen_rl.errors import NonFiniteLossError

    real_forward = WorldAgenLoss.forward
    calls = []

    def poisoned(self, td):  # loss_obs turns NaN from the second scene's adaptation on
        out = real_forward(self, td)
        if torch.is_grad_enabled():
            calls.append(1)
            if len(calls) >= 2:
                out["loss_obs"] = out["loss_obs"] * float("nan")
        return out

    monkeypatch.setattr(WorldAgenLoss, "forward", poisoned)
    parts = _toy_ttt.make_parts()
    weights = {k: v.clone() for k, v in parts.model.state_dict().items()}
    with pytest.raises(NonFiniteLossError) as info:
        run_scenes(parts, _toy_ttt.settings(scenes=_toy_ttt.SCENES[:2]), tmp_path, progress=False)
    second = reference[1]["scene"]
    assert str(info.value) == (f"ttt {second}: TTT step 1: non-finite loss_obs (nan); no step taken; the model is "
                               f"left as pretrained and the 1 finished scenes are kept in {tmp_path / 'scenes'}")
    assert all(torch.equal(v, weights[k]) for k, v in parts.model.state_dict().items())
    assert [p.stem for p in (tmp_path / "scenes").glob("*.json")] == [reference[0]["scene"]]
    assert not list((tmp_path / "adapters").glob(f"{second}--*")) and not list((tmp_path / "adapters").glob(".*"))

    monkeypatch.setattr(WorldAgenLoss, "forward", real_forward)
    parts, payload = _run(tmp_path, scenes=_toy_ttt.SCENES[:2])
    assert len(parts.evaluate.calls) == 2 and close([_figures(s) for s in payload["scenes"]], reference[:2])


#: the committed TTT folders and the README commands that made them (each a resume of its committed files):
#: (results folder, the recipe's overrides of that folder's runs); ttt_lift_1000 explored at random, the default then
COMMITTED = {
    "ttt_lift": [],
    "ttt_lift_1000": ["ttt.explore=random"],
}


def _committed_runs(extra):
    """``(settings, scenes folder, scene names)`` of every run the README commands make: the ablations' trigger and
    online variants, random exploration, the unshifted scenes, and auto over random exploration."""
    from worldagen_rl.envs.shifts import make_shift
    from worldagen_rl.recipe import load_recipe, task_names
    from worldagen_rl.ttt.ablations import ABLATIONS, variant_overrides
    from worldagen_rl.ttt.settings import TTTSettings, scene_name

    recipe = ROOT / "recipes" / "lift" / "ttt_quickstart.yaml"
    base = load_recipe(recipe, ["eval.policy=POLICY", "out_dir=OUT", *extra])
    runs = [variant_overrides(base, group, name) for group in ("trigger", "online") for name in ABLATIONS[group]]
    runs += [["ttt.explore=random", "out_dir=OUT/ttt_ablations/explore/random"],
             ["ttt.scenes=[{}]", "ttt.trigger=auto", "out_dir=OUT/ttt_ablations/unshifted"],
             # auto over random exploration (README section 4)
             ["ttt.explore=random", "ttt.trigger=auto", "out_dir=OUT/ttt_ablations/random_exploration/auto"],
             ["ttt.explore=random", "ttt.scenes=[{}]", "ttt.trigger=auto",
              "out_dir=OUT/ttt_ablations/random_exploration/unshifted"]]
    for overrides in runs:
        cfg = load_recipe(recipe, ["eval.policy=POLICY", *extra, *overrides])
        settings = TTTSettings.from_recipe(cfg)
        names = []
        for task in task_names(cfg):
            for index, spec in enumerate(settings.scenes):
                for seed in settings.seeds:
                    scene = make_shift(dict(spec), seed=seed)
                    names.append(scene_name(task, index, scene.values if scene is not None else {}, seed))
        yield settings, cfg.out_dir.removeprefix("OUT/"), names


@pytest.mark.parametrize("folder", sorted(COMMITTED))
def test_committed_scene_files_without_digests_are_finished_for_their_recipe(folder):
    """A rerun of the README's commands against the committed files plays nothing: every committed scene file is
    read as finished for its run's settings (with a one-line notice: it predates the policy's digest)."""
    root = ROOT / "docs" / "results" / folder / "test"
    found = set()
    for settings, out, names in _committed_runs(COMMITTED[folder]):
        scenes = root / out / "ttt" / "scenes"
        for name in names:
            file = scenes / f"{name}.json"
            if not file.is_file():
                continue  # not committed for this policy (ttt_lift_1000 has no random-exploration run)
            with pytest.warns(UserWarning, match="before they recorded their policy") as said:
                result = read_scene(file, settings, policy="0" * 64, recipe={"eval.episodes": 1})
            assert result is not None and result["scene"] == name and len(said) == 1
            assert "\n" not in str(said[0].message)
            found.add(file)
    assert found == set(root.rglob("scenes/*.json")) and len(found) >= 30  # 96 and 37
