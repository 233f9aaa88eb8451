"""A tiny WorldAgen policy and the acting env of evaluation, for the render-only-what-is-read tests."""

from __future__ import annotations

import torch

from worldagen_rl.keys import CAMERA_KEYS
from worldagen_rl.models import WorldAgen
from worldagen_rl.models.config import tiny
from worldagen_rl.policy import WorldAgenPolicy
from worldagen_rl.recipe import load_recipe
from worldagen_rl.acting.rollout import rollout_episodes
from worldagen_rl.acting.policy_env import make_policy_env
from worldagen_rl.transforms.units import observation_indices

SMALL = dict(depth=1, width=32, heads=2, kv_heads=2, head_dim=16, mlp_width=64, encoder_width=32, decoder_width=32)


def tiny_policy(*, cameras=("image", "wrist_image"), state_dim=7, action_dim=7, m=3, seed=0) -> WorldAgenPolicy:
    """An untrained policy of 32 px frames (its actions depend on every frame it reads)."""
    torch.manual_seed(seed)
    config = tiny(image_size=32, instruction_dim=4, cameras=tuple(cameras), state_dim=state_dim,
                  action_dim=action_dim, m=m, units=3, **SMALL)

    def stat(dim):
        return {"min": -torch.ones(dim), "max": torch.ones(dim), "mean": torch.zeros(dim), "std": torch.ones(dim)}

    return WorldAgenPolicy(WorldAgen(config).eval(), stats={"observation/state": stat(state_dim), "action": stat(action_dim)},
                           vocabulary=["lift the red cube", "open the door"])


def recipe(task: str, horizon: int, *extra: str):
    return load_recipe(None, [f"env.name={task}", "env.size=32", f"env.horizon={horizon}", "eval.workers=1",
                              "eval.world_step=true", *extra])


def play(cfg, policy, task: str, seeds, *, render_all: bool):
    """The episodes ``seeds`` acted by the policy in evaluation's env: (episode results, their rollouts)."""
    env, actor = make_policy_env(cfg, policy, task, seed=seeds[0], render_all=render_all)
    try:
        with torch.no_grad():
            # one batch of the episodes' steps (they run to the horizon): no step of a further episode
            episodes, _, rollouts = rollout_episodes(env, actor, len(seeds), seeds=seeds, keep_rollouts=len(seeds),
                                                     frames_per_batch=cfg.env.horizon * len(seeds), progress=False)
    finally:
        env.close()
    return episodes, rollouts


def assert_same_acting(policy, full, lazy) -> tuple[int, int]:
    """Identical actions, rewards, success and world errors, and frames at the steps the policy reads.

    Returns ``(steps, stale)``: the steps played and those whose frame, not read, the lazy run did not render.
    """
    (full_eps, full_rollouts), (lazy_eps, lazy_rollouts) = full, lazy
    assert [(e.seed, e.success, e.length) for e in full_eps] == [(e.seed, e.success, e.length) for e in lazy_eps]
    c = policy.config
    grid = set(observation_indices(torch.arange(1000), c.n, c.m, c.causal).flatten().tolist())
    steps = stale = 0
    for a, b in zip(full_rollouts, lazy_rollouts):
        assert torch.equal(a["action"], b["action"])
        for key in ("reward", "success", "done", "terminated", "truncated"):
            assert torch.equal(a["next", key], b["next", key]), key
        errors_a, errors_b = a["world", "error"], b["world", "error"]
        assert torch.equal(errors_a.isnan(), errors_b.isnan())
        assert torch.equal(errors_a.nan_to_num(), errors_b.nan_to_num())
        read = torch.tensor([int(t) in grid for t in a["step_count"].flatten().tolist()])
        for camera in policy.cameras:
            key = CAMERA_KEYS[camera]
            assert torch.equal(a[key][read], b[key][read]), key
        key = CAMERA_KEYS[policy.cameras[0]]
        stale += int(sum(not torch.equal(x, y) for x, y in zip(a[key][~read], b[key][~read])))
        steps += a.shape[0]
    return steps, stale
