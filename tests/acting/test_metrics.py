"""Reported figures: success intervals and the paired test, kept exact in the data and rounded only where printed."""

import json

import pytest

from worldagen_rl.acting.metrics import SuccessRate, mcnemar_exact, wilson_interval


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
    from worldagen_rl.ttt.loop import paired_success, summarize

    results = [_scene("mass-a", [0] * 9, [1] * 9), _scene("mass-b", [1, 0, 0, 0, 0, 0, 0, 0, 0, 0], [1] * 10)]
    paired = paired_success(results)
    assert paired == {"pairs": 19, "won": 18, "lost": 0, "p": 2 / 2**18}
    assert summarize(results)["paired"]["p"] == 2 / 2**18
    assert paired_success([_scene("x", [1, 0], [1, 1])])["p"] == 1.0


def test_the_ttt_report_prints_a_small_p_in_scientific_notation(tmp_path, capsys):
    from worldagen_rl.ttt.loop import write_report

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
