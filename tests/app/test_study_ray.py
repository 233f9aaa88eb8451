"""``worldagen study ... --backend ray`` against a real local Ray cluster: 2 toy cells, the driver killed and rerun."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from worldagen_rl.envs import registry
from worldagen_rl.recipe import RecipeError
from worldagen_rl.app.study import Study, run_study, run_study_on_ray

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "acting"))
import _ray_toy  # noqa: E402
from test_study import TINY  # noqa: E402


@pytest.fixture
def cluster(tmp_path):
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    _ray_toy.ray_init(tmp_path / "arming")
    yield ray
    ray.shutdown()


@pytest.fixture
def toy_env(monkeypatch):
    monkeypatch.setitem(registry._REGISTRY, "toy/Reach", _ray_toy.toy_entry())


def study_file(tmp_path, name):
    text = {
        "study": "toy_ray", "overrides": ["env.name=toy/Reach", *TINY],
        "regimes": {"few": ["data.episodes=2"]}, "arms": {"wm": ["model.world_model=true"], "nowm": ["model.world_model=false"]},
        "seeds": [0], "validation_episodes": 2, "test_episodes": 3,
        "results": str(tmp_path / name / "results"), "runs": str(tmp_path / name / "runs"),
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(json.dumps(text))
    return path


@pytest.mark.slow
def test_a_study_on_ray_killed_and_rerun_resumes_and_plays_the_local_episodes(tmp_path, toy_env, cluster):
    (tmp_path / "arming").mkdir(exist_ok=True)
    path = study_file(tmp_path, "ray")
    address = cluster.get_runtime_context().gcs_address
    killed = subprocess.run([sys.executable, str(HERE / "_study_ray_kill.py"), str(path), address, str(tmp_path / "arming")],
                            capture_output=True, text=True, timeout=600, cwd=HERE.parents[1],
                            env={**os.environ, "MUJOCO_GL": "egl"})
    assert killed.returncode == -9, killed.stdout[-3000:] + killed.stderr[-3000:]
    cells = tmp_path / "ray" / "results" / "cells"
    written = {p.name: p.read_bytes() for p in cells.glob("*.json")}
    assert len(written) == 1, "the driver died after writing one cell file"
    study = Study(path)
    assert len(study.pending()) == 1

    report = run_study_on_ray(study, progress=False)  # the rerun: the finished cell is skipped
    assert {p.name: p.read_bytes() for p in cells.glob("*.json") if p.name in written} == written
    assert not study.pending() and not report["flagged"] and len(list(cells.glob("*.json"))) == 2
    # the two arms of the regime read one store, collected once by one task before either cell started
    assert len(list((tmp_path / "ray" / "runs" / "stores").iterdir())) == 1
    # the driver wrote every cell file; each says which worker ran the cell
    results = {c.name: json.loads(study.cell_file(c).read_text()) for c in study.cells}
    assert all(r["worker"]["host"] and r["worker"]["processor"] and r["worker"]["pid"] != os.getpid()
               for r in results.values())

    local = Study(study_file(tmp_path, "local"))
    run_study(local, progress=False)
    for cell in local.cells:
        here = json.loads(local.cell_file(cell).read_text())
        for split in ("validation", "test"):
            assert results[cell.name]["figures"][split]["per_episode"] == here["figures"][split]["per_episode"]
        assert "worker" not in here  # a local cell file keeps its keys
    assert run_study_on_ray(Study(path), progress=False) == report  # nothing left: no cell sent


def test_ray_and_jobs_do_not_mix(tmp_path, toy_env):
    from worldagen_rl.cli import main

    assert main(["study", str(study_file(tmp_path, "s")), "--backend", "ray", "--jobs", "2"]) == 2
    with pytest.raises(RecipeError, match="--jobs"):
        from worldagen_rl.app.study import main as study_main

        study_main([str(study_file(tmp_path, "s")), "--backend", "ray", "--jobs", "2"])
