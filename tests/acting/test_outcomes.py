"""Evaluation results of either toolkit read into one outcome record, and two of them compared on the same scenes.

LeRobot's layouts are built here as its code writes them (read in lerobot 0.3.3's ``lerobot/scripts/eval.py``,
``eval_policy``'s ``info``, and lerobot 0.4.4's ``lerobot/scripts/lerobot_eval.py``, ``eval_policy_all``'s return,
both dumped by ``eval_main`` to ``eval_info.json``).
"""

import json
from pathlib import Path

import pytest

from worldagen_rl.acting.metrics import SuccessRate, mcnemar_exact
from worldagen_rl.acting.outcomes import ALPHA, compare_results, read_outcomes
from worldagen_rl.errors import DataFormatError, UnmatchedEpisodesError

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


def ours(outcomes, task="robosuite/Lift", first=100000, shift=None, split="validation"):
    """Our eval.json (acting/evaluate.py's rows, EvalResult.summary's per_episode), with measured_with."""
    rate = SuccessRate.of(outcomes)
    measured = {"env.name": task, "env.size": 64, "env.horizon": None, "eval.episodes": len(outcomes),
                **({f"env.shift.{k}": v for k, v in shift.items()} if shift else {"env.shift": {}})}
    return [{"task": task, "success": rate.rate, "success_low": rate.low, "success_high": rate.high,
             "episodes": rate.episodes, "chain_length": 0.0, "episode_length": 50.0, "world_model_error": None,
             "unstable": 0, "seconds": 1.0, "split": split, "first_seed": first, "measured_with": measured,
             "per_episode": [{"seed": first + k, "success": bool(ok), "length": 50, "subtasks_done": int(ok),
                              "unstable": False} for k, ok in enumerate(outcomes)]}]


def lerobot_per_episode(outcomes, start_seed=100000):
    """lerobot 0.3.3 lerobot/scripts/eval.py: eval_policy's info (one env), as eval_main dumps it."""
    return {"per_episode": [{"episode_ix": i, "sum_reward": float(ok), "max_reward": float(ok), "success": bool(ok),
                             "seed": start_seed + i} for i, ok in enumerate(outcomes)],
            "aggregated": {"avg_sum_reward": 0.5, "avg_max_reward": 0.5, "pc_success": 50.0, "eval_s": 1.0,
                           "eval_ep_s": 0.1}}


def lerobot_per_task(tasks):
    """lerobot 0.4.4 lerobot/scripts/lerobot_eval.py: eval_policy_all's return ({(group, id): successes})."""
    per_task = [{"task_group": group, "task_id": task_id,
                 "metrics": {"sum_rewards": [float(ok) for ok in oks], "max_rewards": [float(ok) for ok in oks],
                             "successes": [bool(ok) for ok in oks], "video_paths": []}}
                for (group, task_id), oks in tasks.items()]
    groups = {g for g, _ in tasks}
    return {"per_task": per_task,
            "per_group": {g: {"avg_sum_reward": 0.0, "avg_max_reward": 0.0, "pc_success": 0.0, "n_episodes": 0,
                              "video_paths": []} for g in groups},
            "overall": {"avg_sum_reward": 0.0, "avg_max_reward": 0.0, "pc_success": 0.0, "n_episodes": 0,
                        "eval_s": 1.0, "eval_ep_s": 0.1, "video_paths": []}}


def write(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


OK = [True, False, True, True, False, True, False, False]


def test_ours_and_lerobots_two_layouts_read_into_the_same_records(tmp_path):
    mine = read_outcomes(write(tmp_path / "eval.json", ours(OK)))
    theirs = read_outcomes(write(tmp_path / "old" / "eval_info.json", lerobot_per_episode(OK)))
    newer = read_outcomes(write(tmp_path / "new" / "eval_info.json", lerobot_per_task({("pusht", 0): OK})))
    assert (mine.layout, theirs.layout, newer.layout) == (
        "eval.json", "lerobot eval_info.json (per_episode)", "lerobot eval_info.json (per_task)")
    assert [(o.episode, o.seed, o.success) for o in mine.outcomes] == [(k, 100000 + k, ok) for k, ok in enumerate(OK)]
    assert [(o.episode, o.seed, o.success) for o in theirs.outcomes] == [(o.episode, o.seed, o.success)
                                                                        for o in mine.outcomes]
    # 0.4's per_task keeps no seeds: episode k is known by its index alone
    assert [(o.env, o.task, o.episode, o.seed, o.success) for o in newer.outcomes] == [
        ("pusht", "0", k, None, ok) for k, ok in enumerate(OK)]
    assert {o.env for o in mine.outcomes} == {"robosuite/Lift"} and {o.env for o in theirs.outcomes} == {""}
    # the same episodes, whoever wrote them: every pair a tie on the seed
    c = compare_results(mine, theirs, key=["seed"])
    assert (c.pooled.pairs, c.pooled.won, c.pooled.lost, c.pooled.ties) == (8, 0, 0, 8)


def test_episodes_are_indexed_in_seed_order_whatever_order_they_were_written_in(tmp_path):
    rows = ours(OK)
    rows[0]["per_episode"].reverse()
    outcomes = read_outcomes(write(tmp_path / "eval.json", rows)).outcomes
    assert [(o.episode, o.seed) for o in outcomes] == [(k, 100000 + k) for k in range(len(OK))]


def test_libero_tasks_of_lerobot_are_compared_per_task_by_episode_and_pooled(tmp_path):
    a = {("libero_spatial", 0): [True] * 10, ("libero_spatial", 1): [True] * 9 + [False]}
    b = {("libero_spatial", 0): [False] * 10, ("libero_spatial", 1): [True] * 10}
    ra = read_outcomes(write(tmp_path / "a" / "eval_info.json", lerobot_per_task(a)))
    rb = read_outcomes(write(tmp_path / "b" / "eval_info.json", lerobot_per_task(b)))
    assert [o.init_state for o in ra.outcomes][:3] == [0, 1, 2]  # LIBERO's episode k starts from initial state k
    c = compare_results(ra, rb)
    assert c.key == ("env", "task", "episode")
    assert [(name, t.won, t.lost, t.ties) for name, t in c.tasks] == [("libero_spatial/0", 10, 0, 0),
                                                                       ("libero_spatial/1", 0, 1, 9)]
    assert (c.pooled.pairs, c.pooled.won, c.pooled.lost) == (20, 10, 1)
    assert c.pooled.p == mcnemar_exact(10, 1) and c.measurable
    table = c.table()
    assert "all (pooled)" in table and "libero_spatial/1" in table and "A better" in table
    assert "by episode index" in c.report()  # says what an index-matched pairing assumes
    # the initial-state index is a key of its own
    assert compare_results(ra, rb, key=["env", "task", "init_state"]).pooled.counts() == c.pooled.counts()


def test_other_scenes_are_refused_naming_the_unmatched_episodes(tmp_path):
    a = read_outcomes(write(tmp_path / "a.json", ours(OK)))
    later = read_outcomes(write(tmp_path / "b.json", ours(OK, first=100004)))
    with pytest.raises(UnmatchedEpisodesError, match=r"4 of the first have no match.*seed=100000.*"
                                                     r"4 of the second have no match.*seed=100008"):
        compare_results(a, later)
    other_env = read_outcomes(write(tmp_path / "c.json", ours(OK, task="robosuite/Stack")))
    with pytest.raises(UnmatchedEpisodesError, match="env=robosuite/Lift seed=100000"):
        compare_results(a, other_env)


def test_the_same_seeds_under_another_shift_are_other_scenes(tmp_path):
    a = read_outcomes(write(tmp_path / "a.json", ours(OK)))
    shifted = read_outcomes(write(tmp_path / "b.json", ours(OK, shift={"mass": 2.0})))
    with pytest.raises(UnmatchedEpisodesError, match=r"other scenes: env\.shift\.mass is None in A and 2\.0 in B"):
        compare_results(a, shifted)
    again = read_outcomes(write(tmp_path / "c.json", ours(OK, shift={"mass": 2.0})))
    assert compare_results(shifted, again).pooled.ties == len(OK)


def test_a_key_a_side_does_not_record_is_refused(tmp_path):
    a = read_outcomes(write(tmp_path / "a" / "eval_info.json", lerobot_per_task({("pusht", 0): OK})))
    with pytest.raises(DataFormatError, match="records no seed"):
        compare_results(a, a, key=["seed"])
    with pytest.raises(DataFormatError, match="--key: colour: expected fields among env, task, seed"):
        compare_results(a, a, key=["colour"])


def test_the_table_json_and_verdict_give_the_figures(tmp_path):
    # A solves 6 scenes B fails and fails 1 B solves: 6/1, p = 0.125, not measurable
    a_ok = [True] * 7 + [False] * 3
    b_ok = [False] * 6 + [True] + [True, False, False]
    a = read_outcomes(write(tmp_path / "a.json", ours(a_ok)))
    b = read_outcomes(write(tmp_path / "b.json", ours(b_ok)))
    c = compare_results(a, b)
    assert (c.pooled.won, c.pooled.lost, c.pooled.ties) == (6, 1, 3)
    assert c.pooled.p == pytest.approx(0.125) and not c.measurable
    assert c.verdict().startswith("no measurable difference") and f">= {ALPHA}" in c.verdict()
    table = c.table()
    assert str(SuccessRate.of(a_ok)) in table and str(SuccessRate.of(b_ok)) in table
    assert "| 10 | 6 / 1 / 3 | 0.125 | not measurable |" in table
    assert "all (pooled)" not in table  # one task: its row is the pooled one
    out = tmp_path / "figures.json"
    c.write(out)
    written = json.loads(out.read_text())
    assert written == json.loads(json.dumps(c.as_dict()))
    assert written["pooled"]["a"] == SuccessRate.of(a_ok).as_dict() and written["pooled"]["measurable"] is False
    assert written["tasks"][0]["task"] == "robosuite/Lift" and written["key"] == ["env", "seed"]
    # the other way round: B won 1 and lost 6
    assert compare_results(b, a).pooled.counts() == {"pairs": 10, "won": 1, "lost": 6, "p": c.pooled.p}


def test_a_folder_is_read_through_the_eval_json_it_holds(tmp_path):
    write(tmp_path / "run" / "eval" / "eval.json", ours(OK))
    for folder in (tmp_path / "run", tmp_path / "run" / "eval"):
        result = read_outcomes(folder)
        assert result.path == tmp_path / "run" / "eval" / "eval.json" and len(result.outcomes) == len(OK)
    with pytest.raises(DataFormatError, match="a folder without an evaluation result"):
        read_outcomes(tmp_path)


@pytest.mark.parametrize("text, said", [
    ("{not json", "not JSON, so neither our eval.json"),
    (json.dumps({"success": 0.9}), "neither our eval.json"),
    (json.dumps([{"task": "robosuite/Lift", "per_episode": [{"seed": 1}]}]), "a field missing"),
])
def test_a_file_of_neither_layout_is_one_line(tmp_path, text, said):
    path = tmp_path / "x.json"
    path.write_text(text)
    with pytest.raises(DataFormatError, match=said) as err:
        read_outcomes(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(DataFormatError, match="no such evaluation result"):
        read_outcomes(tmp_path / "missing.json")


def test_a_study_cell_is_read_by_split(tmp_path):
    cell = {"cell": {"name": "x"}, "recipe": {"env": {"name": "robosuite/Lift", "tasks": [], "shift": {}}},
            "figures": {"validation": {"first_seed": 100000, "per_episode": [[100000, True], [100001, False]]},
                        "test": {"first_seed": 500000, "per_episode": [[500000, False]]}}}
    path = write(tmp_path / "cell.json", cell)
    with pytest.raises(DataFormatError, match="pick one with --split"):
        read_outcomes(path)
    assert [(o.env, o.seed, o.success) for o in read_outcomes(path, "validation").outcomes] == [
        ("robosuite/Lift", 100000, True), ("robosuite/Lift", 100001, False)]
    with pytest.raises(DataFormatError, match="holds the validation scenes, not test"):
        read_outcomes(write(tmp_path / "eval.json", ours(OK)), "test")


def test_committed_evaluations_compare_as_their_reports_say():
    # the quickstart with labelled context actions against the executed ones, on the same 50 validation scenes
    # (docs/results/wm_ablation_lift/README.md: 70% and 88%)
    folder = RESULTS / "wm_ablation_lift"
    c = compare_results(read_outcomes(folder / "quickstart_fresh_eval.json"),
                        read_outcomes(folder / "quickstart_fresh_context_executed_eval.json"))
    assert (c.pooled.a.rate, c.pooled.b.rate, c.pooled.won, c.pooled.lost) == (0.7, 0.88, 3, 12)
    assert c.verdict().startswith("B is better")
    # a study's two arms at one training seed: what its report (built by the study, not by compare) says
    report = json.loads((RESULTS / "wm_lift" / "report.json").read_text())
    paired = next(p for p in report["paired"] if p["regime"] == "lift_25")["per_seed"]["0"]
    cells = RESULTS / "wm_lift" / "cells"
    c = compare_results(read_outcomes(cells / "lift_25-wm-s0.json", "test"),
                        read_outcomes(cells / "lift_25-nowm-s0.json", "test"))
    assert c.pooled.counts() == paired


def test_the_docs_example_is_what_compare_prints():
    folder = RESULTS / "wm_ablation_lift"
    report = compare_results(read_outcomes(folder / "quickstart_fresh_eval.json"),
                             read_outcomes(folder / "quickstart_fresh_context_executed_eval.json")).report()
    doc = (RESULTS.parent / "compare.md").read_text()
    shown = [line for line in report.splitlines()[2:] if line]  # past the A: and B: lines (their paths)
    assert shown and all(line in doc for line in shown)
