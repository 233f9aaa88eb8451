"""Rendering only what is read, on the real simulators: the same acting, fewer renders; every frame where kept.

Evaluation's env (``make_policy_env(render_all=False)``) renders only the
frames the policy reads (one step in ``m``); videos, demonstration collection
and TTT exploration render every step. LIBERO's counterpart runs in its venv
(``tests/envs/test_libero_render.py``).
"""

from __future__ import annotations

import pytest
import torch
from _render_util import assert_same_acting, play, recipe, tiny_policy

import worldagen_rl.envs.gym_robotics as gym_robotics
import worldagen_rl.envs.robosuite_env as robosuite_env
from worldagen_rl.data.collect import collect_demos
from worldagen_rl.keys import IMAGE_KEY
from worldagen_rl.acting.rollout import play_episodes
from worldagen_rl.ttt import parts as ttt_parts_module
from worldagen_rl.ttt.parts import ttt_parts


@pytest.fixture
def requests(monkeypatch):
    """Every render request the simulators' steps receive (``True``: render), in order."""
    seen: list[bool] = []
    for module in (robosuite_env, gym_robotics):
        original = module.render_requested

        def record(tensordict, original=original):
            seen.append(original(tensordict))
            return seen[-1]

        monkeypatch.setattr(module, "render_requested", record)
    return seen


def test_lift_acts_the_same_rendering_only_what_the_policy_reads(requests):
    policy, cfg, seeds = tiny_policy(m=3), recipe("robosuite/Lift", 16), [7, 8]
    full = play(cfg, policy, "robosuite/Lift", seeds, render_all=True)
    assert all(requests) and len(requests) == 32
    requests.clear()
    lazy = play(cfg, policy, "robosuite/Lift", seeds, render_all=False)
    steps, stale = assert_same_acting(policy, full, lazy)
    # one step in m = 3 renders: the frames of steps 1, 4, 7, ... (step 0 is the reset's)
    assert requests == [t % 3 == 0 for _ in seeds for t in range(16)]
    assert steps == 32 and stale >= 10


def test_fetch_acts_the_same_rendering_only_what_the_policy_reads(requests):
    task = "gym/FetchPickAndPlace"
    policy = tiny_policy(cameras=("image", "wrist_image"), state_dim=4, action_dim=4, m=3)
    cfg = recipe(task, 18, "env.cameras=[external_camera_0,gripper_camera_rgb]")
    full = play(cfg, policy, task, [3, 4], render_all=True)
    requests.clear()
    lazy = play(cfg, policy, task, [3, 4], render_all=False)
    steps, stale = assert_same_acting(policy, full, lazy)
    assert requests == [t % 3 == 0 for _ in range(2) for t in range(18)] and steps == 36 and stale >= 10


def test_recording_videos_renders_every_step(requests):
    policy, cfg = tiny_policy(m=3), recipe("robosuite/Lift", 9)
    _, rollouts = play(cfg, policy, "robosuite/Lift", [5], render_all=True)
    requests.clear()
    _, frames, _ = play_episodes(cfg, policy, "robosuite/Lift", [5], keep_frames=1, progress=False)
    assert len(requests) >= 9 and all(requests)  # the collector's batch runs on into the next episode
    # the video is every frame of the episode as rendering every step gives it
    assert torch.equal(torch.from_numpy(frames[0]), rollouts[0][IMAGE_KEY].permute(0, 2, 3, 1))
    requests.clear()
    play_episodes(cfg, policy, "robosuite/Lift", [5], progress=False)  # no video: the frames are skipped
    assert requests[:9] == [t % 3 == 0 for t in range(9)]


def test_collecting_demonstrations_renders_every_step(requests, tmp_path):
    report = collect_demos("robosuite/Lift", tmp_path / "demos", 1, size=32, max_steps=12, keep_failed=True,
                           progress=False)
    assert report is not None and len(requests) >= 12 and all(requests)


def test_ttt_exploration_renders_every_step(requests, monkeypatch, tmp_path):
    policy = tiny_policy(m=3)
    policy.folder = tmp_path / "policy"  # where TTT's adapters would go
    monkeypatch.setattr(ttt_parts_module, "load_policy", lambda cfg, checkpoint=None: policy)
    cfg = recipe("robosuite/Lift", 12, f"out_dir={tmp_path}")
    env, actor = ttt_parts(cfg).explore_env("robosuite/Lift", None, 0, 1)
    try:
        with torch.no_grad():
            env.rollout(9, actor, break_when_any_done=False)
    finally:
        env.close()
    assert len(requests) == 9 and all(requests)
