"""gymnasium-robotics envs: specs, the VLA schema, seeding, gripper sign, kitchen chain."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools

import pytest
import torch
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.envs import env_info, make_env
from worldagen_rl.envs.gym_robotics import FETCH_TASKS, GripperSign
from worldagen_rl.keys import (
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_COUNT_KEY,
    SUBTASKS_DONE_KEY,
    SUCCESS_KEY,
    VECTOR_KEY,
    WRIST_IMAGE_KEY,
)

FETCH_NAMES = [f"gym/{task}" for task in FETCH_TASKS]
SIZE = 32


@pytest.fixture
def closing():
    envs = []
    yield envs.append
    for env in envs:
        if not env.is_closed:
            env.close()


@pytest.mark.parametrize("name", FETCH_NAMES)
def test_fetch_specs_and_schema(name, closing):
    # no termination on success: random actions can reach FetchReach's goal at once
    env = make_env(name, size=SIZE, seed=0, terminate_on_success=False)
    closing(env)
    info = env_info(name)
    check_env_specs(env)
    assert env.action_spec.shape == (info.action_dim,) == (4,)
    assert env.observation_spec[STATE_KEY].shape == (info.state_dim,) == (4,)
    td = env.rollout(4)
    validate_vla_tensordict(td)
    validate_vla_tensordict(td["next"], require_action=False)
    assert td[IMAGE_KEY].shape == (4, 3, SIZE, SIZE) and td[IMAGE_KEY].dtype == torch.uint8
    assert td[STATE_KEY].dtype == torch.float32
    assert td[VECTOR_KEY].dtype == torch.float32
    assert WRIST_IMAGE_KEY not in td.keys(True)
    assert td["next", SUCCESS_KEY].dtype == torch.bool and td["next", SUCCESS_KEY].shape == (4, 1)
    assert td[STEP_COUNT_KEY].squeeze(-1).tolist() == [0, 1, 2, 3]
    assert td[0][INSTRUCTION_KEY] == info.instruction


def test_fetch_state_is_gripper_position_and_gap(closing):
    env = make_env("gym/FetchPickAndPlace", size=SIZE, seed=0)
    closing(env)
    td = env.reset()
    sim = env.sim_env
    grip = sim._utils.get_site_xpos(sim.model, sim.data, "robot0:grip")
    fingers = sim._utils.robot_get_obs(sim.model, sim.data, sim._model_names.joint_names)[0][-2:]
    expected = torch.tensor([*grip, fingers.sum()], dtype=torch.float32)
    torch.testing.assert_close(td[STATE_KEY], expected)
    torch.testing.assert_close(td[VECTOR_KEY][-3:], torch.as_tensor(sim.goal, dtype=torch.float32))


def test_fetch_same_seed_same_first_observation(closing):
    a, b, c = (make_env("gym/FetchPush", size=SIZE, seed=s) for s in (3, 3, 4))
    for env in (a, b, c):
        closing(env)
    ta, tb, tc = a.reset(), b.reset(), c.reset()
    assert torch.equal(ta[VECTOR_KEY], tb[VECTOR_KEY])
    assert torch.equal(ta[IMAGE_KEY], tb[IMAGE_KEY])
    assert not torch.equal(ta[VECTOR_KEY], tc[VECTOR_KEY])


def test_fetch_truncates_at_50_and_resets_after_done(closing):
    env = make_env("gym/FetchReach", size=8, seed=0)
    closing(env)
    zero = lambda td: td.set("action", torch.zeros(4))  # noqa: E731
    td = env.rollout(60, policy=zero, break_when_any_done=True)
    assert td.shape[0] == 50
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert not td["next", "done"][:-1].any()
    again = env.reset()
    assert again[STEP_COUNT_KEY].item() == 0 and not again["done"].item()
    assert env.rollout(3, policy=zero).shape[0] == 3


def test_fetch_terminates_on_success(closing):
    env = make_env("gym/FetchReach", size=8, seed=0)
    closing(env)
    td = env.reset()
    sim = env.sim_env
    for _ in range(30):
        grip = sim._utils.get_site_xpos(sim.model, sim.data, "robot0:grip")
        delta = torch.as_tensor((sim.goal - grip) / 0.05, dtype=torch.float32).clamp(-1, 1)
        td["action"] = torch.cat([delta, torch.zeros(1)])
        td = env.step(td)
        if td["next", "done"].item():
            break
        td = td["next"]
    assert td["next", SUCCESS_KEY].item()
    assert td["next", "terminated"].item() and not td["next", "truncated"].item()

    keep_going = make_env("gym/FetchReach", size=8, seed=0, terminate_on_success=False)
    closing(keep_going)
    td = keep_going.reset()
    sim = keep_going.sim_env
    for _ in range(30):
        grip = sim._utils.get_site_xpos(sim.model, sim.data, "robot0:grip")
        delta = torch.as_tensor((sim.goal - grip) / 0.05, dtype=torch.float32).clamp(-1, 1)
        td["action"] = torch.cat([delta, torch.zeros(1)])
        td = keep_going.step(td)["next"]
    assert td[SUCCESS_KEY].item() and not td["done"].item()


def test_gripper_plus_one_closes_the_fingers(closing):
    env = make_env("gym/FetchPickAndPlace", size=8, seed=0)
    closing(env)
    td = env.reset()

    def gap_after(gripper, steps=6):
        nonlocal td
        for _ in range(steps):
            td["action"] = torch.tensor([0.0, 0.0, 0.0, gripper])
            td = env.step(td)["next"]
        return td[STATE_KEY][3].item()

    opened = gap_after(-1.0)
    closed = gap_after(+1.0)
    assert opened > 0.08, opened  # -1 opens: fingers about 5 cm apart each
    assert closed < 0.01, closed  # +1 closes


def test_gripper_sign_flips_only_the_gripper_dims_and_leaves_the_input_alone():
    from tensordict import TensorDict

    action = torch.tensor([0.5, -0.2, 0.1, 0.7, 0.0, 0.3, -0.4, 1.0, -1.0])
    td = TensorDict(action=action.clone())
    out = GripperSign(dims=(7, 8)).inv(td)
    torch.testing.assert_close(out["action"][:7], action[:7])
    torch.testing.assert_close(out["action"][7:], -action[7:])
    torch.testing.assert_close(td["action"], action)  # the policy's action is not changed in place
    twice = GripperSign(dims=(7, 8)).inv(out.clone())
    torch.testing.assert_close(twice["action"], action)


def test_fetch_paraphrases_drawn_at_reset(closing):
    info = env_info("gym/FetchPush")
    env = make_env("gym/FetchPush", size=8, seed=0, paraphrase=True)
    closing(env)
    seen = {env.reset()[INSTRUCTION_KEY] for _ in range(12)}
    assert seen <= {info.instruction, *info.paraphrases}
    assert len(seen) > 1


def test_fetch_wrist_camera_and_bad_cameras(closing):
    env = make_env("gym/FetchPush", cameras=["external_camera_0", "gripper_camera_rgb"], size=SIZE, seed=0)
    closing(env)
    td = env.reset()
    assert td[IMAGE_KEY].shape == td[WRIST_IMAGE_KEY].shape == (3, SIZE, SIZE)
    assert not torch.equal(td[IMAGE_KEY], td[WRIST_IMAGE_KEY])
    with pytest.raises(ValueError, match="'nope'.*external_camera_0"):
        make_env("gym/FetchPush", cameras=["nope"])
    with pytest.raises(ValueError, match="head_camera_rgb"):
        make_env("gym/FetchPush", cameras=["external_camera_0", "head_camera_rgb"])


def test_fetch_without_cameras_is_state_only(closing):
    env = make_env("gym/FetchPush", cameras=(), seed=0)
    closing(env)
    check_env_specs(env)
    td = env.rollout(3)
    assert IMAGE_KEY not in td.keys(True)
    validate_vla_tensordict(td)  # the state is the perception


def test_fast_render_settings_leave_the_model_as_it_was(closing):
    import mujoco

    env = make_env("gym/FetchPush", size=SIZE, seed=0)
    closing(env)
    vis = env.mj_model.vis
    before = (vis.quality.offsamples, vis.global_.offwidth, vis.global_.offheight)
    frame = env.reset()[IMAGE_KEY].float()
    cameras = next(t for t in env.transform if t.__class__.__name__ == "MujocoCameras")
    flags = cameras._renderer.scene.flags
    assert not flags[mujoco.mjtRndFlag.mjRND_SHADOW] and not flags[mujoco.mjtRndFlag.mjRND_REFLECTION]
    assert (vis.quality.offsamples, vis.global_.offwidth, vis.global_.offheight) == before
    assert frame.std() > 10  # not a blank frame

    slow = make_env("gym/FetchPush", size=SIZE, seed=0, fast_render=False)
    closing(slow)
    slow_frame = slow.reset()[IMAGE_KEY].float()
    slow_cameras = next(t for t in slow.transform if t.__class__.__name__ == "MujocoCameras")
    assert slow_cameras._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW]
    # same view: the table (lower half) is the same up to shadows and anti-aliasing
    lower = slice(SIZE // 2, None)
    assert (frame[:, lower] - slow_frame[:, lower]).abs().mean() < 8  # 4.8 measured; a mirrored view gives 12.6


def test_fetch_exposes_the_mujoco_model(closing):
    import mujoco

    env = make_env("gym/FetchSlide", size=8)
    closing(env)
    assert isinstance(env.mj_model, mujoco.MjModel)
    assert env.sim_env.model is env.mj_model
    assert env.sim_env.__class__.__name__ == "MujocoFetchSlideEnv"


def _fetch(seed):
    return make_env("gym/FetchPush", size=16, seed=seed)


def test_fetch_serial_env(closing):
    env = SerialEnv(2, [functools.partial(_fetch, 0), functools.partial(_fetch, 1)])
    closing(env)
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td[IMAGE_KEY].shape == (2, 3, 3, 16, 16)
    validate_vla_tensordict(td)


def test_fetch_parallel_env(closing):
    env = ParallelEnv(2, functools.partial(env_info("gym/FetchPush").factory, size=16, seed=0))
    closing(env)
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td[IMAGE_KEY].shape == (2, 3, 3, 16, 16)
    assert td[STATE_KEY].shape == (2, 3, 4)
    validate_vla_tensordict(td)


# ------------------------------------------------------------------ shifts


def test_fetch_shift_changes_the_model_and_the_pixels(closing):
    plain = make_env("gym/FetchPush", size=SIZE, seed=0)
    shifted = make_env("gym/FetchPush", size=SIZE, seed=0, shift={"mass": 3.0, "camera_pos": 0.1})
    closing(plain)
    closing(shifted)
    body = plain.mj_model.body("object0").id
    assert shifted.mj_model.body_mass[body] == pytest.approx(3 * plain.mj_model.body_mass[body])
    cam = plain.mj_model.camera("external_camera_0").id
    assert not torch.equal(
        torch.as_tensor(plain.mj_model.cam_pos[cam]), torch.as_tensor(shifted.mj_model.cam_pos[cam])
    )
    a, b = plain.reset(), shifted.reset()
    assert torch.equal(a[VECTOR_KEY], b[VECTOR_KEY])  # same layout: only the world changed
    assert not torch.equal(a[IMAGE_KEY], b[IMAGE_KEY])


def test_fetch_no_shift_is_identical_and_noise_is_a_transform(closing):
    a = make_env("gym/FetchPush", size=SIZE, seed=0, shift=None)
    b = make_env("gym/FetchPush", size=SIZE, seed=0, shift={})
    noisy = make_env("gym/FetchPush", size=SIZE, seed=0, shift="noise:0.1")
    for env in (a, b, noisy):
        closing(env)
    ta, tb, tn = a.reset(), b.reset(), noisy.reset()
    assert torch.equal(ta[IMAGE_KEY], tb[IMAGE_KEY])
    assert torch.equal(ta[VECTOR_KEY], tn[VECTOR_KEY])
    assert not torch.equal(ta[IMAGE_KEY], tn[IMAGE_KEY])
    assert type(noisy.transform[-1]).__name__ == "ObservationNoise"


def test_fetch_layout_shift_scales_the_object_range_and_refuses_impossible_ones(closing):
    env = make_env("gym/FetchPickAndPlace", size=8, seed=0, shift="layout:2")
    closing(env)
    assert env.sim_env.obj_range == pytest.approx(0.3)
    with pytest.raises(ValueError, match="layout"):
        make_env("gym/FetchPickAndPlace", size=8, shift="layout:0.5")
    with pytest.raises(ValueError, match="weight"):
        make_env("gym/FetchPush", size=8, shift="weight:2")


# ------------------------------------------------------------------ kitchen


def _complete(env, task):
    """Drives the kitchen's sim state to ``task``'s goal (no policy needed)."""
    import mujoco
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    sim = env.sim_env
    sim.data.qpos[OBS_ELEMENT_INDICES[task]] = OBS_ELEMENT_GOALS[task]
    sim.data.qvel[:] = 0
    mujoco.mj_forward(sim.model, sim.data)


def test_kitchen_specs_and_schema(closing):
    env = make_env("gym/FrankaKitchen", size=SIZE, seed=0)
    closing(env)
    info = env_info("gym/FrankaKitchen")
    check_env_specs(env)
    assert env.action_spec.shape == (info.action_dim,) == (9,)
    assert env.observation_spec[STATE_KEY].shape == (info.state_dim,) == (9,)
    td = env.rollout(3, break_when_any_done=False)
    validate_vla_tensordict(td)
    assert td[IMAGE_KEY].shape == (3, 3, SIZE, SIZE)
    assert td["next", SUBTASKS_DONE_KEY].dtype == torch.int64
    assert td[0][INSTRUCTION_KEY] == info.subtasks[0] == info.instruction


def test_kitchen_instruction_switches_when_a_subtask_is_done(closing):
    env = make_env("gym/FrankaKitchen", size=8, seed=0)
    closing(env)
    info = env_info("gym/FrankaKitchen")
    td = env.reset()
    assert td[SUBTASKS_DONE_KEY].item() == 0 and td[INSTRUCTION_KEY] == info.subtasks[0]
    zero = torch.zeros(9)

    # the second sub-task done out of turn does not advance the chain
    _complete(env, "kettle")
    td = env.step(td.set("action", zero))["next"]
    assert td[SUBTASKS_DONE_KEY].item() == 0 and td[INSTRUCTION_KEY] == info.subtasks[0]

    _complete(env, "microwave")
    td = env.step(td.set("action", zero))["next"]
    assert td[SUBTASKS_DONE_KEY].item() == 2  # microwave, then the kettle already done
    assert td[INSTRUCTION_KEY] == info.subtasks[2] and not td[SUCCESS_KEY].item()

    _complete(env, "light switch")
    _complete(env, "slide cabinet")
    td = env.step(td.set("action", zero))
    assert td["next", SUBTASKS_DONE_KEY].item() == 4
    assert td["next", SUCCESS_KEY].item() and td["next", "terminated"].item()
    assert td["next", INSTRUCTION_KEY] == info.subtasks[-1]

    again = env.reset()
    assert again[SUBTASKS_DONE_KEY].item() == 0 and again[INSTRUCTION_KEY] == info.subtasks[0]


def test_kitchen_gripper_plus_one_closes(closing):
    env = make_env("gym/FrankaKitchen", size=8, seed=0)
    closing(env)
    td = env.reset()

    def gap_after(value, steps=5):
        nonlocal td
        action = torch.zeros(9)
        action[7:] = value
        for _ in range(steps):
            td = env.step(td.set("action", action))["next"]
        return td[STATE_KEY][7:].sum().item()

    closed = gap_after(+1.0)
    opened = gap_after(-1.0)
    assert closed < 0.02 < 0.05 < opened, (closed, opened)


def test_kitchen_same_seed_same_first_observation_and_custom_chain(closing):
    a = make_env("gym/FrankaKitchen", size=8, seed=5)
    b = make_env("gym/FrankaKitchen", size=8, seed=5)
    chain = make_env("gym/FrankaKitchen", size=8, seed=6, subtasks=["light switch", "hinge cabinet"])
    for env in (a, b, chain):
        closing(env)
    ta, tb = a.reset(), b.reset()
    assert torch.equal(ta[STATE_KEY], tb[STATE_KEY]) and torch.equal(ta[VECTOR_KEY], tb[VECTOR_KEY])
    tc = chain.reset()
    assert not torch.equal(ta[STATE_KEY], tc[STATE_KEY])  # another seed, other observation noise
    assert tc[INSTRUCTION_KEY] == "turn on the light switch"
    with pytest.raises(ValueError, match="'fridge'"):
        make_env("gym/FrankaKitchen", subtasks=["fridge"])


def test_kitchen_bad_camera_and_camera_shift_on_a_free_camera():
    with pytest.raises(ValueError, match="'wrist'.*overview"):
        make_env("gym/FrankaKitchen", cameras=["wrist"])
    with pytest.raises(ValueError, match="'overview' and 'left_cap'.*one camera"):
        make_env("gym/FrankaKitchen", cameras=["overview", "left_cap"])
    with pytest.raises(ValueError, match="camera_pos"):
        make_env("gym/FrankaKitchen", size=8, shift="camera_pos:0.1")


def _kitchen(seed):
    return make_env("gym/FrankaKitchen", size=16, seed=seed)


@pytest.mark.slow
def test_kitchen_serial_and_parallel_env(closing):
    serial = SerialEnv(2, [functools.partial(_kitchen, 0), functools.partial(_kitchen, 1)])
    closing(serial)
    check_env_specs(serial)
    parallel = ParallelEnv(2, functools.partial(env_info("gym/FrankaKitchen").factory, size=16, seed=0))
    closing(parallel)
    check_env_specs(parallel)
    td = parallel.rollout(3, break_when_any_done=False)
    assert td[IMAGE_KEY].shape == (2, 3, 3, 16, 16)
    validate_vla_tensordict(td)
