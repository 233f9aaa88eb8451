"""The actor as a TorchRL policy: env -> EncodeInstruction -> UnitHistory -> UnitChunkExecutor(actor)."""

import sys
from pathlib import Path

import torch
from _models_util import small_config
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv

sys.path.insert(0, str(Path(__file__).parents[1] / "transforms"))
from _step_env import StepEncodingEnv  # noqa: E402

from worldagen_rl.models import LearnedTextEncoder, WorldAgen  # noqa: E402
from worldagen_rl.transforms.history import UnitHistory  # noqa: E402
from worldagen_rl.transforms.instruction import EncodeInstruction  # noqa: E402
from worldagen_rl.transforms.multistep import UnitChunkExecutor  # noqa: E402


def _env(text, history, max_steps=30):
    return TransformedEnv(
        StepEncodingEnv(max_steps=max_steps, size=32, vector=False),
        Compose(InitTracker(), EncodeInstruction(text), UnitHistory(n=1, m=5, history=history)),
    )


def test_rollout_executes_the_unit_clock_and_the_cache_serves_every_unit():
    torch.manual_seed(0)
    text = LearnedTextEncoder([f"task {i}" for i in range(4)])
    model = WorldAgen(small_config(units=3, instruction_dim=text.dim)).eval()
    actor = model.actor()
    reference = model.actor(cache=False)
    calls = []

    def record(module, args, output):
        calls.append(output["vla_action", "chunk"].clone())
        with torch.no_grad():
            again = reference(args[0].clone())["vla_action", "chunk"]
        assert torch.allclose(again, output["vla_action", "chunk"], atol=1e-5)

    actor.register_forward_hook(record)
    policy = UnitChunkExecutor(actor, n=1, m=5)
    env = SerialEnv(2, lambda: _env(text, history=2))
    rollout = env.rollout(17, policy=policy, break_when_any_done=False)
    # re-plans at steps 0 (unit 0: 1 action), 1, 6, 11, 16
    assert len(calls) == 5
    actions = rollout["action"]
    assert torch.equal(actions[:, 0], calls[0][:, 0])
    assert torch.equal(actions[:, 1:6], calls[1])
    assert torch.equal(actions[:, 16], calls[4][:, 0])
    # units 1 and 2 grow the cache; from unit 3 the 3-unit context slides
    assert actor.stats["cached"] == 2 * 3 and actor.stats["uncached"] == 2 * 2
