"""The policy in an env: which policy folder a recipe acts with, and the checks that refuse one it does not fit."""

import json

import pytest
import torch

from worldagen_rl.recipe import load_recipe


# -- which policy, on which env: load_policy's identity checks --------------------------------------------------------
def _policy_folder(root, recipe_env="robosuite/Lift", tasks=(), dims=7, seed=0):
    from worldagen_rl.models import WorldAgen
    from worldagen_rl.models.config import tiny
    from worldagen_rl.policy import WorldAgenPolicy

    torch.manual_seed(seed)
    config = tiny(image_size=32, instruction_dim=4, depth=1, width=32, heads=2, kv_heads=2, head_dim=16,
                  mlp_width=64, encoder_width=32, decoder_width=32, action_dim=dims, state_dim=dims)
    stats = {k: {"min": -torch.ones(dims), "max": torch.ones(dims), "mean": torch.zeros(dims), "std": torch.ones(dims)}
             for k in ("observation/state", "action")}
    recipe = {"env": {"name": recipe_env, "tasks": list(tasks)}}
    return WorldAgenPolicy(WorldAgen(config).eval(), stats=stats, vocabulary=["a", "b"], recipe=recipe).save_pretrained(root)


def _recipe(folder, *extra):
    return load_recipe(None, [f"eval.policy={folder}", "env.size=32", f"out_dir={folder.parent}/out", *extra])


def test_a_fetchreach_policy_on_fetchpush_is_refused_unless_asked(tmp_path):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.acting.policy_env import check_trained_envs, load_policy

    folder = _policy_folder(tmp_path / "reach", "gym/FetchReach", dims=4)
    with pytest.raises(RecipeError) as err:
        load_policy(_recipe(folder, "env.name=gym/FetchPush"))
    message = str(err.value)
    assert message.startswith("recipe: env.name: gym/FetchPush, but the policy") and "\n" not in message
    assert "trained on gym/FetchReach" in message and "eval.allow_other_env=true" in message
    allowed = _recipe(folder, "env.name=gym/FetchPush", "eval.allow_other_env=true")
    policy = load_policy(allowed)
    assert check_trained_envs(allowed, policy, folder) == {
        "trained_on": ["gym/FetchReach"], "allow_other_env": True, "other_envs": ["gym/FetchPush"]}
    # a shift of the trained env is that env
    shifted = _recipe(folder, "env.name=gym/FetchReach", "env.shift={mass: 2.0}")
    assert check_trained_envs(shifted, load_policy(shifted), folder)["other_envs"] == []


def test_a_multi_task_policy_takes_its_tasks_and_names_the_one_it_was_not_trained_on(tmp_path):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.acting.policy_env import load_policy

    folder = _policy_folder(tmp_path / "multi", tasks=["robosuite/Lift", "robosuite/Stack"])
    assert json.loads((folder / "trained_on.json").read_text()) == {"envs": ["robosuite/Lift", "robosuite/Stack"]}
    assert load_policy(_recipe(folder, "env.tasks=[robosuite/Stack,robosuite/Lift]")).trained_on == [
        "robosuite/Lift", "robosuite/Stack"]
    with pytest.raises(RecipeError, match=r"env.tasks\[1\]: robosuite/Door, but the policy .* trained on "
                                          r"robosuite/Lift, robosuite/Stack"):
        load_policy(_recipe(folder, "env.tasks=[robosuite/Lift,robosuite/Door]"))


def test_a_libero_pro_perturbation_of_a_trained_suite_is_not_another_env():
    from worldagen_rl.recipe import RecipeError, with_values
    from worldagen_rl.acting.policy_env import check_trained_envs, trained_env_of

    trained = ["libero/libero_goal", "libero/libero_10"]
    assert trained_env_of("libero/libero_goal_swap", trained) == "libero/libero_goal"
    assert trained_env_of("libero/libero_10_lan", trained) == "libero/libero_10"
    assert trained_env_of("libero/libero_100", trained) is None  # another suite, not a perturbation
    assert trained_env_of("libero/libero_spatial_swap", trained) is None

    class Policy:
        trained_on = trained

    def cfg(name, allow=False):
        return with_values(load_recipe(None), {"env": {"name": name}, "eval": {"allow_other_env": allow}})

    assert check_trained_envs(cfg("libero/libero_goal_object"), Policy(), "P")["other_envs"] == []
    with pytest.raises(RecipeError, match="env.name: libero/libero_spatial_swap, but the policy P"):
        check_trained_envs(cfg("libero/libero_spatial_swap"), Policy(), "P")
    Policy.trained_on = None  # not recorded (a folder from before trained_on.json, no recipe): nothing refused
    assert check_trained_envs(cfg("gym/FetchPush"), Policy(), "P")["trained_on"] is None


def test_ttt_gets_the_same_check_before_any_work(tmp_path):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.ttt.parts import ttt_parts

    folder = _policy_folder(tmp_path / "lift")
    with pytest.raises(RecipeError, match="env.name: robosuite/Stack, but the policy"):
        ttt_parts(_recipe(folder, "env.name=robosuite/Stack", "ttt.scenes=[{mass: 2.0}]"))
    assert not (tmp_path / "out").exists()


def test_worldagen_ttt_refused_for_another_env_leaves_no_folder_behind(tmp_path):
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.ttt.loop import run_ttt

    folder = _policy_folder(tmp_path / "lift")
    with pytest.raises(RecipeError, match="env.name: robosuite/Stack, but the policy"):
        run_ttt(_recipe(folder, "env.name=robosuite/Stack", "ttt.scenes=[{mass: 2.0}]"), progress=False)
    assert not (tmp_path / "out").exists()


def test_eval_adapter_names_a_scene_and_an_ambiguous_one_is_one_line(tmp_path):
    from worldagen_rl.policy import WorldAgenPolicy
    from worldagen_rl.recipe import RecipeError
    from worldagen_rl.acting.policy_env import load_policy
    from worldagen_rl.models.adapters import AdapterManager

    folder = _policy_folder(tmp_path / "lift")
    policy = WorldAgenPolicy.from_pretrained(folder)
    manager = AdapterManager(policy.model, rank=4)
    manager.add("s", seed=0)
    for name in ("mass2--0123456789ab", "mass2--ba9876543210", "light--aaaaaaaaaaaa"):
        manager.save("s", folder / "adapters" / f"{name}.safetensors", base_digest=policy.weights_digest, peft=False)
    loaded = load_policy(_recipe(folder, "eval.adapter=light"))
    assert loaded.adapter_path == folder / "adapters" / "light--aaaaaaaaaaaa.safetensors"
    assert load_policy(_recipe(folder, "eval.adapter=mass2--ba9876543210")).adapter_path.stem == "mass2--ba9876543210"
    with pytest.raises(RecipeError) as err:
        load_policy(_recipe(folder, "eval.adapter=mass2"))
    message = str(err.value)
    assert message.startswith("recipe: eval.adapter: ") and "\n" not in message
    assert "mass2--0123456789ab, mass2--ba9876543210" in message and "give the full name" in message
