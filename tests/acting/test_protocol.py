"""Where episodes start: a benchmark's official initial states on the test split, seeded draws everywhere else."""

import pytest

from worldagen_rl.acting.protocol import episode_starts
from worldagen_rl.acting.rollout import EpisodeResult, EvalResult
from worldagen_rl.envs.registry import env_info, list_envs, start_kwargs, suite_task
from worldagen_rl.errors import RecipeError
from worldagen_rl.recipe import eval_seed, load_recipe

TASK = "libero/libero_object/3"


def test_a_suites_tasks_resolve_by_name_and_stay_out_of_the_listing():
    info = env_info(TASK)
    assert (info.name, info.task_count, info.official_states, info.horizon) == (TASK, 0, 50, 280)
    assert info.factory.keywords == {"task_id": 3}
    assert suite_task(TASK) == ("libero/libero_object", 3) and suite_task("libero/libero_90/89") == ("libero/libero_90", 89)
    for name in ("libero/libero_object/10", "libero/libero_object/-1", "robosuite/Lift/0"):
        assert suite_task(name) is None
        with pytest.raises(ValueError, match="unknown env"):
            env_info(name)
    assert TASK not in [i.name for i in list_envs()]


def test_the_test_split_plays_the_named_official_states_one_per_seed():
    cfg = load_recipe(None, ["eval.split=test", "eval.init_states=[7, 2, 40]"])
    first = eval_seed(cfg) + 1000 * 4
    starts = episode_starts(cfg.eval, TASK, first)
    assert starts.seeds == [first, first + 1, first + 2]  # eval.episodes gives way to the named states
    assert starts.init_states == [7, 2, 40]
    assert starts.env_kwargs == {"init_state_mode": "seeded", "seed_states": {first: 7, first + 1: 2, first + 2: 40}}
    assert [starts.state_of(s) for s in (first + 2, first + 3, None)] == [40, None, None]
    # by default the first eval.episodes official states
    default = episode_starts(load_recipe(None, ["eval.split=test", "eval.episodes=5"]).eval, TASK, first)
    assert default.init_states == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("overrides", [[], ["eval.seed=123"], ["eval.split=test", "eval.seed=123"]])
def test_validation_and_custom_seeds_play_seeded_placements(overrides):
    cfg = load_recipe(None, ["eval.episodes=3", *overrides])
    starts = episode_starts(cfg.eval, TASK, 100_000)
    assert starts.seeds == [100_000, 100_001, 100_002] and starts.init_states is None
    assert starts.env_kwargs == {"init_state_mode": "placement"}


def test_an_env_without_official_states_draws_every_scene_from_its_seed():
    cfg = load_recipe(None, ["eval.split=test", "eval.episodes=2", "eval.init_states=[3]"])
    starts = episode_starts(cfg.eval, "robosuite/Lift", 500_000)
    assert (starts.seeds, starts.env_kwargs, starts.init_states) == ([500_000, 500_001], {}, None)
    assert start_kwargs("robosuite/Lift") == {} and start_kwargs(TASK) == {"init_state_mode": "placement"}


@pytest.mark.parametrize("overrides, named", [(["eval.init_states=[3, 50]"], "eval.init_states=[3, 50]"),
                                              (["eval.episodes=51"], "eval.episodes=51")])
def test_more_states_than_the_benchmark_fixes_are_refused_in_one_line(overrides, named):
    cfg = load_recipe(None, ["eval.split=test", *overrides])
    with pytest.raises(RecipeError) as err:
        episode_starts(cfg.eval, TASK, 500_000)
    assert str(err.value).startswith(f"recipe: {named}: {TASK}'s benchmark fixes 50 initial states")
    assert "\n" not in str(err.value)


def test_bad_init_states_are_refused_by_the_recipe():
    for bad in ("[1, 1]", "[-2]"):
        with pytest.raises(RecipeError, match="eval.init_states: expected distinct"):
            load_recipe(None, [f"eval.init_states={bad}"])
    with pytest.raises(RecipeError, match=r"eval.init_states\[0\]: Value 'True' of type 'bool'"):
        load_recipe(None, ["eval.init_states=[true]"])


def test_episode_rows_name_their_official_state_only_where_there_is_one():
    rows = EvalResult(TASK, [EpisodeResult(True, 9, seed=5, init_state=12), EpisodeResult(False, 3, seed=6)]).summary()
    assert rows["per_episode"][0]["init_state"] == 12 and "init_state" not in rows["per_episode"][1]


def test_demonstrations_of_a_benchmark_task_start_from_placements():
    from worldagen_rl.data.collect import _env_kwargs, _Settings  # the collection's env, before any is built

    settings = _Settings(TASK, 1, workers=1, seed=0, action_noise=0.0, missed_grasps=0.0, keep_failed=False,
                         stop_after_success=0, size=32, cameras=None, shift={})
    assert _env_kwargs(settings, None, registered=True)["init_state_mode"] == "placement"
