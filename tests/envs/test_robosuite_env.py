"""RobosuiteEnv: specs, keys, seeding, resets, the PickPlace chain and construction errors."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.envs.registry import env_info, make_env
from worldagen_rl.envs.render import make_robosuite_context_current
from worldagen_rl.envs.robosuite_env import TASKS, WRIST_CAMERA, RobosuiteEnv, _axis_angle_xpos
from worldagen_rl.keys import (
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    SUBTASKS_DONE_KEY,
    SUCCESS_KEY,
    VECTOR_KEY,
    WRIST_IMAGE_KEY,
)

SIZE = 32


@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", size=SIZE, seed=0)
    yield env
    env.close()


def _step(env, td, action):
    td = td.clone()
    td.set("action", torch.as_tensor(action, dtype=torch.float32))
    return env.step(td)["next"]


def _move_free_body(env, joint: str, delta) -> None:
    sim = env.sim_env.sim
    start, _ = sim.model.get_joint_qpos_addr(joint)
    sim.data.qpos[start : start + 3] += np.asarray(delta)
    sim.data.qvel[:] = 0.0
    sim.forward()


def test_lift_keys_shapes_and_vla_schema(lift):
    td = lift.rollout(4)
    validate_vla_tensordict(td)
    assert td[IMAGE_KEY].shape == (4, 3, SIZE, SIZE) and td[IMAGE_KEY].dtype == torch.uint8
    assert td[WRIST_IMAGE_KEY].shape == (4, 3, SIZE, SIZE)
    assert td[STATE_KEY].shape == (4, 7) and td[STATE_KEY].dtype == torch.float32
    assert td[VECTOR_KEY].shape == (4, 10)
    assert td[SUCCESS_KEY].dtype == torch.bool and td[SUCCESS_KEY].shape == (4, 1)
    assert td[INSTRUCTION_KEY][0] == "lift the red cube"
    # the images carry the scene, not an empty buffer
    assert td[IMAGE_KEY].float().std() > 5 and td[WRIST_IMAGE_KEY].float().std() > 5
    assert not torch.equal(td[IMAGE_KEY][0], td[WRIST_IMAGE_KEY][0])


def test_lift_check_env_specs(lift):
    check_env_specs(lift)


def test_image_is_right_way_up(lift):
    """Moving the cube away from agentview (towards the robot, -x) moves it up the image."""

    def red_row() -> float:
        make_robosuite_context_current(lift.sim_env.sim)
        obs = lift.sim_env._get_observations(force_update=True)
        image = lift._image(obs, "agentview").numpy().astype(int)
        red = image[0] - np.maximum(image[1], image[2]) > 60
        assert red.sum() > 0, "the red cube is not in view"
        return float(np.nonzero(red)[0].mean())

    lift.reset()
    before = red_row()
    _move_free_body(lift, lift.sim_env.cube.joints[0], [-0.12, 0.0, 0.0])
    assert red_row() < before - 1.0


def test_state_orientation_has_no_sign_jump():
    # the gripper-down pose tilted a little either way: a w >= 0 convention jumps from +pi to -pi there
    a = _axis_angle_xpos(np.array([1.0, 0.0, 0.0, 0.01]))
    b = _axis_angle_xpos(np.array([1.0, 0.0, 0.0, -0.01]))
    assert np.linalg.norm(a - b) < 0.05
    assert np.allclose(_axis_angle_xpos(np.array([0.0, 0.0, 0.0, 1.0])), 0.0)
    # a 90 degree turn about z
    half = np.sqrt(0.5)
    assert np.allclose(_axis_angle_xpos(np.array([0.0, 0.0, half, half])), [0.0, 0.0, np.pi / 2])


def test_state_matches_robosuite_and_gripper_sign(lift):
    td = lift.reset()
    eef = lift.sim_env._get_observations(force_update=True)["robot0_eef_pos"]
    assert np.allclose(td[STATE_KEY][:3].numpy(), eef, atol=1e-5)
    close = np.zeros(7)
    close[-1] = 1.0
    for _ in range(15):
        td = _step(lift, td, close)
    assert td[STATE_KEY][-1] > 0.8  # +1 closed
    for _ in range(15):
        td = _step(lift, td, -close)
    assert td[STATE_KEY][-1] < -0.8  # -1 open


def test_same_seed_same_first_observation():
    a = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=3)
    b = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=3)
    try:
        ta, tb = a.reset(), b.reset()
        assert torch.equal(ta[IMAGE_KEY], tb[IMAGE_KEY])
        assert torch.equal(ta[STATE_KEY], tb[STATE_KEY])
        assert torch.equal(ta[VECTOR_KEY], tb[VECTOR_KEY])
        a.set_seed(5)
        b.set_seed(5)
        assert torch.equal(a.reset()[VECTOR_KEY], b.reset()[VECTOR_KEY])
        a.set_seed(6)
        b.set_seed(7)
        assert not torch.equal(a.reset()[VECTOR_KEY][:3], b.reset()[VECTOR_KEY][:3])
    finally:
        a.close()
        b.close()


def test_an_episode_depends_on_its_seed_alone_not_on_how_the_env_was_built():
    # robosuite draws Lift's cube size when it builds the model; collection workers are built
    # unseeded and seeded per episode, so before MODEL_SEED the same seed gave another cube per process
    a = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=3)
    b = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE)
    try:
        size = lambda env: env.sim_env.sim.model.geom_size[env.sim_env.sim.model.geom_name2id("cube_g0")]  # noqa: E731
        assert np.array_equal(size(a), size(b))
        a.set_seed(70000)
        b.set_seed(70000)
        ta, tb = a.reset(), b.reset()
        assert torch.equal(ta[VECTOR_KEY], tb[VECTOR_KEY]) and torch.equal(ta[IMAGE_KEY], tb[IMAGE_KEY])
    finally:
        a.close()
        b.close()


def test_truncates_at_horizon_and_resets_after_done():
    env = RobosuiteEnv("Lift", cameras=(), seed=0, horizon=3)
    try:
        assert IMAGE_KEY not in env.observation_spec.keys(True)
        td = env.rollout(10)
        assert td.shape == (3,)
        assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
        assert not td["next", "terminated"].any()
        td = env.reset()
        assert not td["done"].item()
        assert env.rollout(10).shape == (3,)
    finally:
        env.close()


def test_terminates_on_success_unless_told_not_to():
    for terminate in (True, False):
        env = RobosuiteEnv("Lift", cameras=(), seed=0, terminate_on_success=terminate)
        try:
            td = env.reset()
            assert not td[SUCCESS_KEY].item()
            _move_free_body(env, env.sim_env.cube.joints[0], [0.0, 0.0, 0.2])  # robosuite tests the height
            td = _step(env, td, np.zeros(7))
            assert td[SUCCESS_KEY].item() and td["reward"].item() == 1.0
            assert td["terminated"].item() is terminate and td["done"].item() is terminate
        finally:
            env.close()


def test_paraphrases_are_drawn_at_reset():
    env = RobosuiteEnv("Lift", cameras=(), seed=0, paraphrase=True)
    try:
        seen = {env.reset()[INSTRUCTION_KEY] for _ in range(24)}
        assert seen <= set(TASKS["Lift"].wordings()) and len(seen) >= 3
    finally:
        env.close()


@pytest.mark.parametrize("cameras", [("frontview", "agentview"), ("eye_in_hand",), ("sideview",)])
def test_bad_camera_is_a_value_error_naming_it(cameras):
    task = "PickPlace" if cameras == ("sideview",) else "Lift"  # the bins arena has no sideview
    with pytest.raises(ValueError, match=cameras[-1] if len(cameras) == 1 else "primary camera"):
        RobosuiteEnv(task, cameras=cameras, size=SIZE)


def test_bad_camera_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid cameras: agentview, frontview"):
        RobosuiteEnv("Lift", cameras=("nope",))


def test_unknown_task_and_bad_size():
    with pytest.raises(ValueError, match="'Lifts'"):
        RobosuiteEnv("Lifts")
    with pytest.raises(ValueError, match="size=0"):
        RobosuiteEnv("Lift", size=0)


# ---------------------------------------------------------------- every task
@pytest.mark.parametrize("task", sorted(TASKS))
def test_check_env_specs_every_task(task):
    env = RobosuiteEnv(task, size=SIZE, seed=0)
    try:
        check_env_specs(env)
        td = env.rollout(2)
        validate_vla_tensordict(td)
        assert td[INSTRUCTION_KEY][0] == TASKS[task].wordings()[0]
        assert td[VECTOR_KEY].shape[-1] > 0
        assert (SUBTASKS_DONE_KEY in td.keys()) is bool(TASKS[task].subtasks)
    finally:
        env.close()


@pytest.mark.parametrize("name", [f"robosuite/{task}" for task in sorted(TASKS)])
def test_registry_describes_every_task(name):
    info = env_info(name)
    assert info.action_dim == 7 and info.state_dim == 7
    assert info.default_cameras == ("agentview", WRIST_CAMERA)
    assert set(info.default_cameras) <= set(info.cameras)
    assert info.horizon == TASKS[name.split("/")[1]].horizon
    assert len(info.paraphrases) >= 2


def test_make_env_builds_with_the_factory_arguments():
    env = make_env("robosuite/Lift", cameras="agentview", size=24, seed=1)  # one name, not a sequence
    try:
        td = env.reset()
        assert td[IMAGE_KEY].shape == (3, 24, 24) and WRIST_IMAGE_KEY not in td.keys(True)
    finally:
        env.close()


# --------------------------------------------------------------- the chain
def _place_in_bin(env, name: str) -> None:
    sim_env = env.sim_env
    index = [o.name for o in sim_env.objects].index(name)
    target = sim_env.target_bin_placements[index].copy()
    sim = sim_env.sim
    start, _ = sim.model.get_joint_qpos_addr(sim_env.objects[index].joints[0])
    # keep the height the object rests at in its start bin: the two bins' floors are level
    sim.data.qpos[start : start + 2] = target[:2]
    sim.data.qvel[:] = 0.0
    sim.forward()


def test_chain_switches_instruction_and_counts_subtasks_in_order():
    env = RobosuiteEnv("PickPlace", cameras=(), seed=0)
    words = [instruction for _, instruction, _ in TASKS["PickPlace"].subtasks]
    try:
        td = env.reset()
        assert td[SUBTASKS_DONE_KEY].item() == 0 and td[INSTRUCTION_KEY] == words[0]
        # milk before the cereal box: placed, but out of order, so nothing is done yet
        _place_in_bin(env, "Milk")
        td = _step(env, td, np.zeros(7))
        assert td[SUBTASKS_DONE_KEY].item() == 0 and td[INSTRUCTION_KEY] == words[0]
        assert td["reward"].item() == 0.0
        # the cereal box completes sub-task 1, and the milk already in its bin completes sub-task 2
        _place_in_bin(env, "Cereal")
        td = _step(env, td, np.zeros(7))
        assert td[SUBTASKS_DONE_KEY].item() == 2 and td[INSTRUCTION_KEY] == words[2]
        assert td["reward"].item() == 2.0 and not td[SUCCESS_KEY].item()
        _place_in_bin(env, "Bread")
        td = _step(env, td, np.zeros(7))
        assert td[SUBTASKS_DONE_KEY].item() == 3 and td[INSTRUCTION_KEY] == words[3]
        assert not td["done"].item()
        _place_in_bin(env, "Can")
        td = _step(env, td, np.zeros(7))
        assert td[SUBTASKS_DONE_KEY].item() == 4 and td[SUCCESS_KEY].item()
        assert td["terminated"].item() and td["done"].item()
        td = env.reset()
        assert td[SUBTASKS_DONE_KEY].item() == 0 and td[INSTRUCTION_KEY] == words[0]
    finally:
        env.close()


def test_chain_paraphrases_follow_the_subtask():
    env = RobosuiteEnv("PickPlace", cameras=(), seed=1, paraphrase=True)
    try:
        td = env.reset()
        assert td[INSTRUCTION_KEY] in TASKS["PickPlace"].wordings(0)
        _place_in_bin(env, "Cereal")
        td = _step(env, td, np.zeros(7))
        assert td[INSTRUCTION_KEY] in TASKS["PickPlace"].wordings(1)
    finally:
        env.close()


# ------------------------------------------------------ batched envs
def _lift_32():
    return make_env("robosuite/Lift", size=SIZE, seed=0)


def _chain_32():
    return make_env("robosuite/PickPlace", cameras=("agentview",), size=SIZE, seed=0)


@pytest.mark.parametrize("make", [_lift_32, _chain_32], ids=["Lift", "PickPlace"])
def test_check_env_specs_serial_env(make):
    env = SerialEnv(2, make)
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(2)
        validate_vla_tensordict(td)
        assert td[IMAGE_KEY].shape == (2, 2, 3, SIZE, SIZE)
    finally:
        env.close()


# each worker process imports torch and robosuite afresh: about a minute per env on 2 busy cores
@pytest.mark.parametrize(
    "make", [_lift_32, pytest.param(_chain_32, marks=pytest.mark.slow)], ids=["Lift", "PickPlace"]
)
def test_check_env_specs_parallel_env(make):
    env = ParallelEnv(2, make)
    try:
        check_env_specs(env, seed=0)
        td = env.rollout(2)
        validate_vla_tensordict(td)
        assert td[IMAGE_KEY].shape == (2, 2, 3, SIZE, SIZE)
        instructions = td.reshape(-1)[INSTRUCTION_KEY]
        assert len(instructions) == 4 and set(instructions) <= {"lift the red cube", "put the cereal box in its bin"}
    finally:
        env.close()


def test_envs_in_one_process_render_their_own_scene():
    """robosuite renders into the current GL context: each env must make its own current."""
    a = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0)
    alone = a.reset()[IMAGE_KEY]
    b = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0, shift="light:0.2")
    c = RobosuiteEnv("Lift", cameras=("agentview",), size=SIZE, seed=0)
    c.close()  # leaves a freed context behind
    try:
        dark = b.reset()[IMAGE_KEY]
        a.set_seed(0)
        assert torch.equal(a.reset()[IMAGE_KEY], alone)
        assert dark.float().mean() < alone.float().mean() - 20
        b.set_seed(0)
        assert torch.equal(b.reset()[IMAGE_KEY], dark)
    finally:
        a.close()
        b.close()
