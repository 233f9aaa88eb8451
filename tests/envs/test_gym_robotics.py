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
    env = make_env(name, size=SIZE, seed=0)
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


def test_gripper_sign_transform_is_an_involution():
    t = GripperSign(dims=(-1,))
    action = torch.tensor([[0.5, -0.2, 0.1, 0.7]])
    flipped = t._inv_apply_transform(action)
    assert flipped[0, -1].item() == pytest.approx(-0.7)
    torch.testing.assert_close(flipped[..., :3], action[..., :3])
    torch.testing.assert_close(t._inv_apply_transform(flipped), action)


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
    td = env.rollout(3)
    assert td[IMAGE_KEY].shape == (2, 3, 3, 16, 16)
    validate_vla_tensordict(td)


def test_fetch_parallel_env(closing):
    env = ParallelEnv(2, functools.partial(env_info("gym/FetchPush").factory, size=16, seed=0))
    closing(env)
    check_env_specs(env)
    td = env.rollout(3)
    assert td[IMAGE_KEY].shape == (2, 3, 3, 16, 16)
    assert td[STATE_KEY].shape == (2, 3, 4)
    validate_vla_tensordict(td)
