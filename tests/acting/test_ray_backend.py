"""``eval.backend=ray`` against a real local Ray cluster (2 CPUs): the episodes, figures and faults of a local run."""

import json
import sys
from pathlib import Path

import pytest

from worldagen_rl.acting import ray_backend  # noqa: E402
from worldagen_rl.acting.evaluate import run_eval  # noqa: E402
from worldagen_rl.acting.policy_env import load_policy  # noqa: E402
from worldagen_rl.acting.ray_backend import PolicyFiles, RayEpisodes, connect  # noqa: E402
from worldagen_rl.errors import CheckpointError, PolicyFolderError  # noqa: E402
from worldagen_rl.recipe import RecipeError, load_recipe, with_values  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _ray_toy  # noqa: E402

TINY = [
    "env.name=toy/Reach", "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=16", "data.batch_size=4", "data.workers=1", "data.episodes=2", "train.steps=2",
    "train.threads=1", "logger.backend=", "env.horizon=12", "data.stop_after_success=12", "model.m=2", "model.units=2",
    "eval.episodes=5", "eval.videos=1", "eval.workers=1",
]


NO_RAY = _ray_toy.NO_RAY


cluster = pytest.fixture(scope="module")(_ray_toy.cluster)


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory):
    yield from _ray_toy.trained_run(tmp_path_factory, TINY)


def _without_timing(result, drop=("seconds", "workers", "policy")):
    rows = json.loads(json.dumps(result["tasks"]))
    for row in rows:
        for key in drop:
            row.pop(key, None)
    return rows


def _eval(cfg, out, *overrides):
    return run_eval(with_values(cfg, [f"out_dir={out}", f"eval.policy={cfg.out_dir}", *overrides]), progress=False)


@pytest.mark.slow
def test_ray_plays_the_episodes_of_the_local_run(policy_run, cluster, tmp_path):
    local = _eval(policy_run, tmp_path / "local", "logger.backend=csv")
    on_ray = _eval(policy_run, tmp_path / "ray", "eval.backend=ray", "ray.shard_episodes=2", "logger.backend=csv")
    row = on_ray["tasks"][0]
    assert [e["seed"] for e in row["per_episode"]] == list(range(100_000, 100_005))
    # the same per-episode list, world-model error (of the first episodes' rollouts) and figures
    assert _without_timing(on_ray) == _without_timing(local)
    assert local["tasks"][0]["world_model_error"] is not None
    # every shard says where it ran: 3 shards of 2, 2 and 1 seeds
    assert [w["seeds"] for w in row["workers"]] == [[100_000, 100_001], [100_002, 100_003], [100_004, 100_004]]
    assert all(w["host"] and w["processor"] and w["pid"] for w in row["workers"])
    assert "workers" not in local["tasks"][0]  # a local result keeps its keys
    saved = json.loads((tmp_path / "ray" / "eval" / "eval.json").read_text())
    assert saved[0]["workers"] == row["workers"] and list((tmp_path / "ray" / "eval" / "videos").rglob("*.mp4"))
    # the logger got the same keys at the same steps, with the same values
    logged = {name: {p.relative_to(tmp_path / name / "logs"): p.read_text() for p in (tmp_path / name / "logs").rglob("*.csv")}
              for name in ("local", "ray")}
    assert logged["local"] and logged["ray"] == logged["local"]
    # a finished evaluation is kept whichever backend asks again: the backend is no part of what it measured
    assert _eval(policy_run, tmp_path / "ray")["tasks"] == saved


@pytest.mark.slow
def test_a_worker_killed_mid_shard_is_retried_and_nothing_is_lost_or_counted_twice(policy_run, tmp_path, cluster):
    local = _eval(policy_run, tmp_path / "local")
    (cluster / "armed").write_text("")  # the worker playing seed 100003 (the second of shard 2) dies at step 2
    on_ray = _eval(policy_run, tmp_path / "ray", "eval.backend=ray", "ray.shard_episodes=2")
    assert not (cluster / "armed").exists() and list(cluster.glob("fired-*")), "no worker died"
    assert _without_timing(on_ray) == _without_timing(local)
    assert len(on_ray["tasks"][0]["per_episode"]) == 5
    # with no retries left, the death is a one-line error, never a shorter list
    (cluster / "armed").write_text("")
    with pytest.raises(RuntimeError, match=r"playing seeds 100002\.\.100003 died 1 times \(ray.max_retries=0"):
        _eval(policy_run, tmp_path / "no_retry", "eval.backend=ray", "ray.shard_episodes=2", "ray.max_retries=0")
    assert not (tmp_path / "no_retry" / "eval" / "eval.json").exists()


def test_the_workers_load_the_policy_by_content_and_check_its_digests(policy_run, tmp_path):
    policy = load_policy(policy_run)
    files = PolicyFiles.of(policy)
    assert {"model.safetensors", "manifest.json", "config.json"} <= set(files.files)
    assert not any(name.startswith("training_state") for name in files.files)  # the run's, not the policy's
    loaded = files.load(tmp_path / "w")
    assert loaded.weights_digest == policy.weights_digest and loaded.folder == tmp_path / "w"
    with pytest.raises(CheckpointError, match="on the driver"):
        PolicyFiles(files.files, "0" * 64).load(tmp_path / "forged")
    bent = dict(files.files, **{"stats.json": files.files["stats.json"].replace(b"0", b"1", 1)})
    with pytest.raises(PolicyFolderError, match="stats.json"):  # the manifest is checked on the worker too
        PolicyFiles(bent, files.weights_digest).load(tmp_path / "bent")


@pytest.mark.slow
def test_a_wrapped_actor_is_refused_on_ray(policy_run, cluster):
    policy = load_policy(policy_run)
    with pytest.raises(RecipeError, match="online TTT"):
        RayEpisodes(policy_run, policy)(policy_run, policy, "toy/Reach", [1], wrap=lambda actor: actor)


def test_without_ray_the_backend_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(ray_backend, "ray", None)
    with pytest.raises(RecipeError, match=r"eval.backend: ray needs the ray package.*pip install"):
        connect(load_recipe(None, ["eval.backend=ray"]).ray.address)


def test_a_bad_backend_is_one_line_naming_the_key_and_the_choices(tmp_path, capsys):
    with pytest.raises(RecipeError, match=r"eval.backend: expected one of \['local', 'ray'\], got 'dask'"):
        load_recipe(None, ["eval.backend=dask"])
    from worldagen_rl.cli import main

    assert main(["eval", "eval.backend=dask", f"out_dir={tmp_path}"]) == 2
    # a verb whose episodes Ray does not play refuses it before any work, naming the key
    assert main(["ttt-ablations", "eval.backend=ray", f"out_dir={tmp_path}"]) == 2
    said = capsys.readouterr()
    assert ("eval.backend: ray plays the episodes of eval, quickstart, ttt and detect; ttt-ablations runs locally"
            in said.out + said.err)
