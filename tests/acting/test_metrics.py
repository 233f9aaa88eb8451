"""Reported figures: success intervals and the paired test, kept exact in the data and rounded only where printed."""

import json

import pytest

from worldagen_rl.acting.metrics import (
    SuccessRate,
    UnmatchedEpisodesError,
    episode_rows,
    mcnemar_exact,
    paired_comparison,
    wilson_interval,
)


def _side(outcomes, loss=0.1):
    return {"success": sum(outcomes) / len(outcomes), "episodes": len(outcomes), "world_model_loss": loss,
            "per_episode": [{"seed": i, "success": bool(v)} for i, v in enumerate(outcomes)]}


def _scene(name, before, after):
    return {"scene": name, "mode": "lora", "shift": {"mass": 2.0}, "before": _side(before), "after": _side(after),
            "explore_s": 1.0, "adapt_s": 2.0}


@pytest.mark.parametrize("won, lost", [(18, 0), (0, 22), (30, 2)])
def test_mcnemar_p_is_exact_however_small(won, lost):
    from math import comb

    n, k = won + lost, min(won, lost)
    assert mcnemar_exact(won, lost) == min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2**n)
    assert 0 < mcnemar_exact(won, lost) < 5e-5


def test_paired_success_keeps_p_unrounded():
    """18 episodes won and none lost: p = 2 / 2**18 = 7.6e-06, which 4 decimals turned into 0."""
    from worldagen_rl.ttt.report import paired_success, summarize

    results = [_scene("mass-a", [0] * 9, [1] * 9), _scene("mass-b", [1, 0, 0, 0, 0, 0, 0, 0, 0, 0], [1] * 10)]
    paired = paired_success(results)
    assert paired == {"pairs": 19, "won": 18, "lost": 0, "p": 2 / 2**18}
    assert summarize(results)["paired"]["p"] == 2 / 2**18
    assert paired_success([_scene("x", [1, 0], [1, 1])])["p"] == 1.0


def test_the_ttt_report_prints_a_small_p_in_scientific_notation(tmp_path, capsys):
    from worldagen_rl.ttt.report import write_report

    results = [_scene("mass-a", [0] * 18, [1] * 18)]
    payload = write_report(results, tmp_path)
    assert payload["overall"]["paired"]["p"] == 2 / 2**18
    assert json.loads((tmp_path / "ttt.json").read_text())["overall"]["paired"]["p"] == 2 / 2**18
    table = (tmp_path / "ttt.md").read_text()
    assert "+18/-0 (p=7.63e-06)" in table and "p=0)" not in table and "p=0.0)" not in table


def test_success_rate_and_interval():
    rate = SuccessRate.of([True] * 3 + [False])
    assert (rate.successes, rate.episodes, rate.rate) == (3, 4, 0.75)
    lo, hi = wilson_interval(3, 4)
    assert (rate.low, rate.high) == (round(lo, 3), round(hi, 3))


# -- one paired comparison, on the per-episode rows eval.json holds ----------------------------------------------------
def _eval_rows(task_outcomes):
    """eval.json's task rows: ``{task: [(seed, success), ...]}``."""
    return [{"task": task, "per_episode": [{"seed": s, "success": ok, "length": 5} for s, ok in episodes]}
            for task, episodes in task_outcomes.items()]


def test_paired_comparison_matches_episodes_by_task_and_seed_whatever_their_order():
    a = episode_rows(_eval_rows({"Lift": [(0, True), (1, True), (2, False), (3, True)], "Stack": [(0, True)]}))
    b = episode_rows(_eval_rows({"Stack": [(0, False)], "Lift": [(3, True), (2, False), (1, False), (0, False)]}))
    c = paired_comparison(a, b)
    # Lift 0 and 1 and Stack 0 only a solved; Lift 2 (neither) and 3 (both) are ties; Stack 0 is not Lift 0
    assert (c.pairs, c.won, c.lost, c.ties) == (5, 3, 0, 2)
    assert c.p == mcnemar_exact(3, 0) == 0.25
    assert (c.a, c.b) == (SuccessRate.of([1, 1, 0, 1, 1]), SuccessRate.of([0, 0, 0, 1, 0]))
    assert c.counts() == {"pairs": 5, "won": 3, "lost": 0, "p": 0.25}
    reverse = paired_comparison(b, a)
    assert (reverse.won, reverse.lost, reverse.p) == (0, 3, c.p)


def test_paired_comparison_refuses_episodes_that_do_not_match_and_names_them():
    a = episode_rows(_eval_rows({"Lift": [(0, True), (1, True), (7, False)]}))
    b = episode_rows(_eval_rows({"Lift": [(0, True), (1, False), (8, True), (9, True)]}))
    with pytest.raises(UnmatchedEpisodesError) as err:
        paired_comparison(a, b)
    message = str(err.value)
    assert err.value.exit_code == 2 and "\n" not in message
    assert "1 of the first has no match in the second (task=Lift seed=7)" in message
    assert "2 of the second have no match in the first (task=Lift seed=8, task=Lift seed=9)" in message
    # the same seeds of another task are other episodes
    with pytest.raises(UnmatchedEpisodesError, match="task=Stack seed=0"):
        paired_comparison(episode_rows(_eval_rows({"Lift": [(0, True)]})),
                          episode_rows(_eval_rows({"Stack": [(0, True)]})))


def test_paired_comparison_refuses_an_episode_held_twice():
    twice = [{"seed": 3, "success": True}, {"seed": 3, "success": False}]
    with pytest.raises(UnmatchedEpisodesError, match="the second arm holds 1 episode.s. twice .seed=3."):
        paired_comparison([{"seed": 3, "success": True}], twice, key="seed")


def test_paired_comparison_of_no_episodes_is_no_evidence():
    c = paired_comparison([], [])
    assert (c.pairs, c.won, c.lost, c.ties, c.p) == (0, 0, 0, 0, 1.0)


def test_ttt_refuses_a_scene_whose_episodes_after_are_not_those_before():
    from worldagen_rl.ttt.report import paired_success

    shorter = {**_scene("mass-b", [1, 0, 0], [1, 1, 1]), "after": _side([1, 1])}
    with pytest.raises(UnmatchedEpisodesError, match="scene=mass-b seed=2"):
        paired_success([_scene("mass-a", [0, 1], [1, 1]), shorter])
    # two scenes of one seed play the same seeds: each is matched within its own scene
    assert paired_success([_scene("mass-a", [0, 0], [1, 1]), _scene("light-a", [1, 1], [0, 1])])["won"] == 2


def test_the_study_pairs_the_seeds_both_arms_have_and_refuses_cells_of_other_scenes():
    from worldagen_rl.app.study import _paired

    def cell(seed, outcomes, split="test"):
        return {"cell": {"seed": seed}, "figures": {split: {"per_episode": outcomes}}}

    a = [cell(0, [[100, True], [101, True]]), cell(1, [[100, True], [101, False]])]
    b = [cell(0, [[100, False], [101, True]])]  # seed 1 of b not run yet: a's seed 1 is left out, not refused
    assert _paired(a, b, "test") == {"pairs": 2, "won": 1, "lost": 0, "p": 1.0}
    assert _paired(a, b, "validation") == {"pairs": 0, "won": 0, "lost": 0, "p": None}
    with pytest.raises(UnmatchedEpisodesError, match="training seed=0 scene=102"):
        _paired(a, [cell(0, [[100, False], [102, True]])], "test")
