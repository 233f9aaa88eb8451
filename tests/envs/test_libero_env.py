"""The LIBERO adapter against a stand-in simulator under TorchRL's real LiberoWrapper.

LIBERO itself cannot be installed beside robosuite 1.5.2, so the stand-in
plays the part of ``libero.libero.envs.OffScreenRenderEnv`` as TorchRL 0.14.1's
``torchrl/envs/libs/libero.py`` uses it: ``reset()`` and ``set_init_state()``
return robosuite's observation dict, ``step(action)`` returns ``(obs, reward,
done, info)``, plus ``check_success()``, ``seed()``, ``env.action_spec`` and
the observation entries ``agentview_image``, ``robot0_eye_in_hand_image``
(H x W x 3 uint8, rendered upside down), ``robot0_eef_pos`` (3),
``robot0_eef_quat`` (4, xyzw) and ``robot0_gripper_qpos`` (2). TorchRL's own
``LiberoWrapper`` then writes LiberoEnv's keys and 9-d state, and our adapter
is tested on what it writes.
"""

import math

import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.libs.libero import LiberoWrapper
from torchrl.envs.utils import check_env_specs

from worldagen_rl.envs.libero_env import MAX_STEPS, libero_available, make_libero_env, protocol
from worldagen_rl.envs.registry import env_info, make_env

H = W = 16


class _RobosuiteCore:
    action_spec = (-np.ones(7), np.ones(7))
    done = False
    horizon = None
    timestep = 0


class FakeOffScreenRenderEnv:
    """Closes its gripper by 0.004 m per step of action[-1] > 0; succeeds once fully closed."""

    language_instruction = "put the black bowl on the plate"

    def __init__(self):
        self.env = _RobosuiteCore()
        self.init_calls = []
        self.actions = []
        self.fingers = 0.04
        self.yaw = 0.0

    def _obs(self):
        image = np.zeros((H, W, 3), np.uint8)
        image[-1, -1] = (255, 0, 0)  # bottom-right of the raw (upside-down) render
        image[0, 0, 1] = len(self.init_calls) % 256
        return {
            "agentview_image": image,
            "robot0_eye_in_hand_image": np.full((H, W, 3), 7, np.uint8),
            "robot0_eef_pos": np.array([0.1, -0.2, 1.0]),
            "robot0_eef_quat": np.array([0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)]),
            "robot0_gripper_qpos": np.array([self.fingers, -self.fingers]),
        }

    def reset(self):
        self.fingers, self.yaw = 0.04, 0.0
        return self._obs()

    def set_init_state(self, state):
        self.init_calls.append(int(np.asarray(state).reshape(-1)[0]))
        self.yaw = 0.3
        return self._obs()

    def step(self, action):
        self.actions.append(np.asarray(action))
        if action[-1] > 0:
            self.fingers = max(0.0, self.fingers - 0.004)
        return self._obs(), 0.0, False, {}

    def check_success(self):
        return self.fingers == 0.0

    def seed(self, seed):
        pass


def _base(**kwargs):
    sim = FakeOffScreenRenderEnv()
    wrapper = LiberoWrapper(
        sim, init_states=np.arange(50)[:, None].astype(np.float64), init_state_mode="cycle",
        wrist_camera="robot0_eye_in_hand", max_episode_steps=kwargs.pop("max_episode_steps", MAX_STEPS["libero_spatial"]),
        settle_steps=10, **kwargs,
    )
    return wrapper, sim


def test_keys_shapes_and_state_mapping():
    base, sim = _base()
    assert base.observation_spec["observation", "state"].shape == (9,)  # LiberoEnv's own state
    env = make_libero_env("libero_spatial", 0, base_env=base)
    check_env_specs(env)
    sim.actions.clear()
    td = env.reset()
    assert td["observation", "image"].shape == (3, H, W) and td["observation", "image"].dtype == torch.uint8
    assert td["observation", "wrist_image"].shape == (3, H, W)
    assert td["language_instruction"] == "put the black bowl on the plate"
    state = td["observation", "state"]
    assert state.shape == (7,) and state.dtype == torch.float32
    torch.testing.assert_close(state[:3], torch.tensor([0.1, -0.2, 1.0]))
    # the initial state turned the hand by 0.3 rad about z: axis-angle (0, 0, 0.3)
    torch.testing.assert_close(state[3:6], torch.tensor([0.0, 0.0, 0.3]), atol=1e-6, rtol=0)
    assert state[6].item() == -1.0  # fingers fully open
    # right way up: the raw render's bottom-right pixel is now top-left
    assert td["observation", "image"][:, 0, 0].tolist() == [255, 0, 0]
    # settle: 10 no-op steps with the gripper open after setting the initial state
    assert len(sim.actions) == 10 and all(a[-1] == -1 and not a[:6].any() for a in sim.actions)


def test_success_terminates_and_gripper_closes():
    env = make_libero_env("libero_goal", 0, base_env=_base()[0])
    td = env.reset()
    close = td.clone()
    close["action"] = torch.tensor([0, 0, 0, 0, 0, 0, 1.0])
    for step in range(1, 11):
        out = env.step(close)["next"]
        close = out.clone()
        close["action"] = torch.tensor([0, 0, 0, 0, 0, 0, 1.0])
        if out["done"].item():
            break
    assert step == 10 and out["success"].item() and out["terminated"].item() and not out["truncated"].item()
    assert out["reward"].item() == 1.0
    assert out["observation", "state"][6].item() == 1.0  # fully closed


def test_protocol_truncates_and_cycles_the_fixed_initial_states():
    assert {s: protocol(s).max_steps for s in MAX_STEPS} == {
        "libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400,
    }
    assert protocol("libero_object").episodes_per_task == 50
    base, sim = _base(max_episode_steps=protocol("libero_object").max_steps)
    env = make_libero_env("libero_object", 0, base_env=base)
    keep_open = torch.tensor([0.1, 0, 0, 0, 0, 0, -1.0])
    rollout = env.rollout(1000, policy=lambda td: td.set("action", keep_open.clone()), break_when_any_done=True)
    assert rollout.shape[0] == 280
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()
    for _ in range(52):
        env.reset()
    # episode k starts from fixed initial state k % 50 (the rollout's reset was episode 0)
    assert sim.init_calls == [k % 50 for k in range(53)]


def test_serial_env_and_registry():
    env = SerialEnv(2, lambda: make_libero_env("libero_10", 3, base_env=_base()[0]))
    check_env_specs(env)
    assert env.reset()["observation", "state"].shape == (2, 7)
    env.close()
    info = env_info("libero/libero_10")
    assert info.horizon == 520 and info.state_dim == 7
    registered = make_env("libero/libero_10", task_id=3, base_env=_base()[0])
    assert registered.reset()["observation", "state"].shape == (7,)
    # a model shift needs the simulator built here; a hand-given base env can take observation noise only
    with pytest.raises(ValueError, match="no built-in shift"):
        make_env("libero/libero_10", shift="mass:2.0", base_env=_base()[0])
    noisy = make_env("libero/libero_10", shift="noise:0.2", seed=0, base_env=_base()[0])
    assert type(noisy.transform[-1]).__name__ == "ObservationNoise"
    assert noisy.reset()["observation", "wrist_image"].float().std() > 0  # the stand-in's wrist frame is flat 7s
    # LIBERO-PRO suites are registered under their suite's step limit
    assert env_info("libero/libero_object_swap").horizon == 280


def test_errors_are_clear():
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_100'"):
        make_libero_env("libero_100", 0, base_env=_base()[0])
    # LIBERO is never installed beside robosuite 1.5.2, so building the real one names the way out
    # (in the LIBERO venv it builds: tests/envs/test_libero_sim.py)
    if not libero_available():
        with pytest.raises(ImportError, match="docs/libero.md"):
            make_libero_env("libero_10", 0)


def _make_adapted():
    return make_libero_env("libero_10", 1, base_env=_base()[0])


@pytest.mark.slow
def test_parallel_env():
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(2, _make_adapted)
    try:
        check_env_specs(env)
        rollout = env.rollout(5)
        assert rollout["next", "observation", "state"].shape == (2, 5, 7)
    finally:
        env.close()


def test_transform_in_a_replay_buffer_and_compose():
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from worldagen_rl.envs.libero_env import LiberoStateTransform

    # a stored LiberoEnv rollout (9-d states) read back through the transform
    states = torch.zeros(6, 9)
    states[:, 6] = 1.0
    states[:, 7:] = torch.tensor([0.04, -0.04])
    rb = ReplayBuffer(storage=LazyTensorStorage(6), transform=LiberoStateTransform(), batch_size=3)
    rb.extend(TensorDict({("observation", "state"): states}, [6]))
    sample = rb.sample()
    assert sample["observation", "state"].shape == (3, 7)
    assert (sample["observation", "state"][:, 6] == -1).all()
    env = TransformedEnv(_base()[0], Compose(LiberoStateTransform(), StepCounter()))
    check_env_specs(env)
    assert env.rollout(3)["next", "observation", "state"].shape == (3, 7)
    with pytest.raises(ValueError, match="expected LiberoEnv's 9-d state"):
        LiberoStateTransform()(TensorDict({("observation", "state"): torch.zeros(2, 7)}, [2]))
