"""``worldagen collect``'s job (:func:`~worldagen_rl.app.jobs.run_collect`) on the tiny env of ``tests/data``: the
shift it applies and records, a run out of attempts, one with nothing to do, some tasks of several."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from _toy_env import make_toy_env  # noqa: E402
from worldagen_rl.app.jobs import run_collect  # noqa: E402
from worldagen_rl.data.store import StoreError, TrajectoryStore  # noqa: E402
from worldagen_rl.recipe import RecipeError, load_recipe  # noqa: E402

AFTER = 3  # stop_after_success, as in tests/data/test_collect.py


def _recipe(tmp_path, *extra):
    return load_recipe(None, [f"data.store={tmp_path}/demos", "env.name=toy/Reach", "env.size=8",
                              "data.workers=1", f"data.stop_after_success={AFTER}", "env.horizon=40", *extra])


def _shift_recording_factory(seen):
    def factory(name, *, shift=None, **kwargs):
        seen.append(shift)
        return make_toy_env(name, terminate_on_success=False, **kwargs)

    return factory


def test_run_collect_applies_the_shift_and_records_it(tmp_path):
    seen = []
    run_collect(_recipe(tmp_path, "data.episodes=1", "env.shift.mass=2.0"), progress=False,
                env_factory=_shift_recording_factory(seen))
    assert seen and seen[0].values == {"mass": 2.0}
    store = TrajectoryStore.open(tmp_path / "demos")
    assert store.info["extra"]["collect"]["shift"] == {"mass": 2.0}
    # a resumed collection in another scene would mix two worlds in one store
    with pytest.raises(StoreError, match=r"collected with shift=\{'mass': 2\.0\}, this run asks shift=\{\}"):
        run_collect(_recipe(tmp_path, "data.episodes=2"), progress=False, env_factory=_shift_recording_factory([]))


def test_run_collect_that_runs_out_of_attempts_fails_in_one_line(tmp_path):
    def failing(name, **kwargs):
        return make_toy_env(name, terminate_on_success=False, fail_seeds=list(range(3, 100)), **kwargs)

    with pytest.raises(RecipeError) as err:
        run_collect(_recipe(tmp_path, "data.episodes=4"), progress=False, env_factory=failing)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"recipe: data.episodes: {tmp_path}/demos holds 3 of the 4 toy/Reach episodes asked for: "
                              "this run's 14 attempts added 3 (11 failed, 0 unstable)")
    # the three kept episodes are described by the recipe that collected them
    assert (tmp_path / "demos" / "collect_recipe.json").is_file()


def test_run_collect_with_nothing_to_do_leaves_the_recipe_as_it_was(tmp_path):
    factory = _shift_recording_factory([])
    run_collect(_recipe(tmp_path, "data.episodes=2"), progress=False, env_factory=factory)
    saved = (tmp_path / "demos" / "collect_recipe.json").read_text()
    assert json.loads(saved)["data"]["episodes"] == 2
    with pytest.warns(UserWarning, match=r"holds 2 episodes of toy/Reach, more than the data.episodes=1 asked for"):
        reports = run_collect(_recipe(tmp_path, "data.episodes=1"), progress=False, env_factory=factory)
    assert reports[0].kept == 0
    assert (tmp_path / "demos" / "collect_recipe.json").read_text() == saved


def test_run_collect_of_some_tasks_fills_their_stores_as_a_whole_run_does(tmp_path):
    # the LIBERO quickstart collects one task per cell (benchmarks/libero_quickstart.py)
    factory = _shift_recording_factory([])
    tasks = ["env.tasks=[toy/A,toy/B]", "data.episodes=2", "data.batch_size=4"]
    (only_b,) = run_collect(_recipe(tmp_path / "cells", *tasks), progress=False, env_factory=factory, tasks=[1])
    assert only_b.env_name == "toy/B" and not (tmp_path / "cells" / "demos" / "toy_A").exists()
    whole = run_collect(_recipe(tmp_path / "whole", *tasks), progress=False, env_factory=factory)
    seeds = [[a["seed"] for a in TrajectoryStore.open(tmp_path / d / "demos" / "toy_B").attempts] for d in ("cells", "whole")]
    assert seeds[0] == seeds[1] and min(seeds[0]) == 1_000_000  # task 1 keeps its seeds: data.seed + 1,000,000
    rest = run_collect(_recipe(tmp_path / "cells", *tasks), progress=False, env_factory=factory)
    assert [r.kept for r in rest] == [2, 0] and [r.kept for r in whole] == [2, 2]
