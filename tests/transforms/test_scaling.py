"""Action scaling (gripper unscaled) and state normalisation: env, Serial env, replay buffer, inverse, store stats."""

from __future__ import annotations


import pytest
import torch
from _step_env import StepEncodingEnv, step_window
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.keys import STATE_KEY, STEP_COUNT_KEY
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.scaling import StateNormalization, action_scaling, load_stats
from worldagen_rl.transforms.units import TrajectoryUnits

STATS = {
    "action": {"min": torch.tensor([-2.0, 0.0, -1.0]), "max": torch.tensor([2.0, 10.0, 1.0])},
    "observation/state": {
        "min": torch.tensor([0.0, 0.0, 0.0]),
        "max": torch.tensor([40.0, 4.0, 1.0]),
        "mean": torch.tensor([10.0, 1.0, 0.5]),
        "std": torch.tensor([5.0, 2.0, 0.25]),
    },
}


def _env(**kw):
    return StepEncodingEnv(max_steps=12, state_dim=3, action_dim=3, action_low=-2.0, action_high=10.0, **kw)


class NormalisedPolicy(torch.nn.Module):
    """Acts in the scaled space: arm = [t / 10 - 1, 1 - t / 10] clipped, gripper alternates."""

    def forward(self, tensordict):
        t = tensordict.get(STEP_COUNT_KEY).float()
        action = torch.cat([(t / 10 - 1).clamp(-1, 1), (1 - t / 10).clamp(-1, 1), torch.where(t % 2 == 0, 1.0, -1.0)], -1)
        tensordict.set("action", action)
        return tensordict


def test_arm_to_unit_range_gripper_untouched():
    scale = action_scaling(STATS, in_keys_inv=[])
    td = TensorDict(action=torch.tensor([[-2.0, 0.0, 1.0], [2.0, 10.0, -1.0], [0.0, 5.0, 0.3]]), batch_size=[3])
    out = scale(td)["action"]
    assert torch.allclose(out, torch.tensor([[-1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [0.0, 0.0, 0.3]]))
    raw = action_scaling(STATS, gripper=False, in_keys_inv=[])(TensorDict(action=torch.tensor([[0.0, 5.0, 0.5]]), batch_size=[1]))
    assert torch.allclose(raw["action"], torch.tensor([[0.0, 0.0, 0.5]]))  # with gripper=False all dims scale


def test_env_inverse_maps_policy_actions_to_the_env():
    env = TransformedEnv(_env(), action_scaling(STATS))
    check_env_specs(env)
    base = env.base_env
    base.received.clear()
    rollout = env.rollout(6, NormalisedPolicy())
    sent = torch.stack(base.received)
    # what the policy wrote (scaled) -> what the env got (env units), gripper passed through
    a = rollout["action"]
    assert torch.allclose(sent[:, 0], a[:, 0] * 2.0)
    assert torch.allclose(sent[:, 1], a[:, 1] * 5.0 + 5.0)
    assert torch.allclose(sent[:, 2], a[:, 2])
    # and the forward direction inverts it
    fwd = action_scaling(STATS, in_keys_inv=[])(TensorDict(action=sent, batch_size=[6]))
    assert torch.allclose(fwd["action"], a, atol=1e-6)
    serial = TransformedEnv(SerialEnv(2, _env), action_scaling(STATS))
    check_env_specs(serial)


def test_replay_buffer_forward_only_leaves_storage_raw():
    rb = ReplayBuffer(storage=LazyTensorStorage(50), transform=action_scaling(STATS, in_keys_inv=[]), batch_size=5)
    raw = TensorDict(action=torch.tensor([[2.0, 10.0, -1.0]]).expand(10, 3).clone(), batch_size=[10])
    rb.extend(raw)
    assert torch.allclose(rb.sample()["action"], torch.tensor([[1.0, 1.0, -1.0]]).expand(5, 3))
    assert (rb.storage[:]["action"] == raw["action"]).all()


def test_action_scaling_errors():
    with pytest.raises(KeyError, match="no statistics for 'action'"):
        action_scaling({"observation/state": STATS["observation/state"]})
    with pytest.raises(KeyError, match="lack min/max"):
        action_scaling({"action": {"mean": torch.zeros(3), "std": torch.ones(3)}})
    with pytest.raises(ValueError, match=r"max < min in dimensions \[1\]"):
        action_scaling({"action": {"min": torch.tensor([0.0, 1.0]), "max": torch.tensor([1.0, 0.0])}})


@pytest.mark.parametrize("mode", ["meanstd", "minmax"])
def test_state_normalization_roundtrip_and_env(mode):
    norm = StateNormalization.from_stats(STATS, mode=mode)
    x = torch.randn(20, 3) * 10
    assert torch.allclose(norm.denormalize(norm.normalize(x)), x, atol=1e-5)
    check_env_specs(TransformedEnv(_env(), StateNormalization.from_stats(STATS, mode=mode)))
    env = TransformedEnv(_env(), StateNormalization.from_stats(STATS, mode=mode))  # fresh: episode 0
    r = env.rollout(5, NormalisedPolicy())
    raw = _env().rollout(5, NormalisedPolicy())
    assert torch.allclose(r[STATE_KEY], norm.normalize(raw[STATE_KEY]))  # reset obs included
    assert torch.allclose(r["next", STATE_KEY], norm.normalize(raw["next", STATE_KEY]))
    serial = TransformedEnv(SerialEnv(2, _env), StateNormalization.from_stats(STATS, mode=mode))
    check_env_specs(serial)


def test_state_normalization_inverse_path_and_errors():
    inv = StateNormalization.from_stats(STATS, in_keys_inv=[STATE_KEY])
    td = TensorDict({STATE_KEY: torch.zeros(2, 3)}, batch_size=[2])
    assert torch.allclose(inv.inv(td)[STATE_KEY], STATS["observation/state"]["mean"].expand(2, 3))
    with pytest.raises(ValueError, match="scale must be > 0"):
        StateNormalization(torch.zeros(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="mode='zscore'"):
        StateNormalization.from_stats(STATS, mode="zscore")
    # constant dimensions get a floored scale instead of a division by zero
    flat = {"observation/state": {"mean": torch.zeros(2), "std": torch.zeros(2)}}
    assert (StateNormalization.from_stats(flat).scale > 0).all()


def test_scaled_online_history_equals_scaled_offline_units():
    # the same transforms on both sides: online (env) and offline (stored raw steps)
    scale_env, norm = action_scaling(STATS), StateNormalization.from_stats(STATS)
    env = TransformedEnv(_env(), Compose(scale_env, norm, UnitHistory(1, 3, 2)))
    env.base_env.received.clear()
    rollout = env.rollout(12, NormalisedPolicy())
    raw = _env().rollout(12, NormalisedPolicy())  # same states (deterministic env)
    window = TensorDict(
        {
            "observation": raw["observation"].clone(),
            "action": torch.stack(env.base_env.received),  # env units, as the store holds them
        },
        batch_size=[12],
    )
    offline = Compose(action_scaling(STATS, in_keys_inv=[]), StateNormalization.from_stats(STATS), TrajectoryUnits(1, 3, 3))(
        window
    )
    # at step 6 the history holds units 0 (step 0), 1 (steps 1-3) and the current unit 2 (4-6)
    view = rollout[6]["unit"]
    assert torch.allclose(view["observation", "state"], offline["unit", "observation", "state"], atol=1e-6)
    assert torch.allclose(view["action"][:2], offline["unit", "action"][:2], atol=1e-6)
    assert (view["action"][2] == 0).all()
    assert view["action"][:2, :, :2].abs().max() <= 1.0  # the history holds scaled actions


def test_stats_from_a_store(tmp_path):
    from worldagen_rl.data.store import TrajectoryStore

    store = TrajectoryStore.create(tmp_path / "demos", env="toy/Step", cameras=["image"], image_size=2)
    episode = step_window(1, 10, action_dim=3, state_dim=3)[0].exclude("episode", "step_count", ("observation", "wrist_image"))
    episode["action"][:, 2] = torch.linspace(-1, 1, 10)
    store.add_episode(episode, seed=0, success=True)
    stats = load_stats(tmp_path / "demos", "action")
    assert torch.allclose(stats["max"], episode["action"].amax(0))
    from_path = action_scaling(tmp_path / "demos", in_keys_inv=[])
    from_store = action_scaling(store, in_keys_inv=[])
    assert torch.equal(from_path.loc, from_store.loc) and torch.equal(from_path.scale, from_store.scale)
    assert from_store.scale[-1] == 1 and from_store.loc[-1] == 0
    norm = StateNormalization.from_stats(store)
    assert torch.allclose(norm.loc, episode["observation", "state"].mean(0), atol=1e-5)
    store.close()
