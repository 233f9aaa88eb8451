"""RelabelInstruction and EncodeInstruction: env, Serial env, replay buffer, units, Compose, cache."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepActionPolicy, StepEncodingEnv, step_window
from tensordict import NonTensorStack, TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.keys import NO_LANGUAGE
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.instruction import EncodeInstruction, RelabelInstruction
from worldagen_rl.transforms.units import TrajectoryUnits


class CountingEncoder:
    """A deterministic text encoder [len, 3] that counts the strings it was asked to encode."""

    def __init__(self) -> None:
        self.seen: list[str] = []

    def __call__(self, texts):
        self.seen.extend(texts)
        return torch.stack([torch.tensor([float(len(t)), float(sum(map(ord, t)) % 97), 1.0]) for t in texts])


def expected(text):
    return torch.tensor([float(len(text)), float(sum(map(ord, text)) % 97), 1.0])


def _flat(strings):
    out = []
    for s in strings:
        out.extend(_flat(s) if isinstance(s, list) else [s])
    return out


def test_relabel_in_env_and_serial_env():
    env = TransformedEnv(StepEncodingEnv(max_steps=6, switch_every=2), RelabelInstruction())
    check_env_specs(env)
    rollout = env.rollout(6, StepActionPolicy())
    assert set(_flat(rollout.get("language_instruction").tolist())) == {NO_LANGUAGE}
    assert set(_flat(rollout.get(("next", "language_instruction")).tolist())) == {NO_LANGUAGE}
    clean = StepEncodingEnv(max_steps=6, switch_every=2).rollout(6, StepActionPolicy())
    assert len(set(_flat(clean.get("language_instruction").tolist()))) == 3
    serial = TransformedEnv(SerialEnv(2, partial(StepEncodingEnv, max_steps=4, switch_every=1)), RelabelInstruction("explore"))
    check_env_specs(serial)
    r = serial.rollout(5, StepActionPolicy(), break_when_any_done=False)
    assert set(_flat(r.get("language_instruction").tolist())) == {"explore"}


def test_relabel_replay_buffer_units_and_compose():
    rb = ReplayBuffer(storage=LazyTensorStorage(100), transform=RelabelInstruction(), batch_size=4)
    window = step_window(1, 12, switch_every=3)[0]
    rb.extend(window)
    assert set(_flat(rb.sample().get("language_instruction").tolist())) == {NO_LANGUAGE}
    assert len(set(_flat(rb.storage[:].get("language_instruction").tolist()))) == 4  # stored as-is
    # relabel then cut, or cut then relabel the units: the same units
    before = Compose(RelabelInstruction(), TrajectoryUnits(1, 3, 2))(step_window(2, 9, switch_every=2))
    after = Compose(TrajectoryUnits(1, 3, 2), RelabelInstruction(in_keys=[("unit", "language_instruction")]))(
        step_window(2, 9, switch_every=2)
    )
    assert before.get(("unit", "language_instruction")).tolist() == [[NO_LANGUAGE] * 2] * 2
    assert after.get(("unit", "language_instruction")).tolist() == [[NO_LANGUAGE] * 2] * 2
    with pytest.raises(TypeError, match="str"):
        RelabelInstruction(text=3)


def test_encode_caches_each_distinct_string():
    encoder = CountingEncoder()
    encode = EncodeInstruction(encoder)
    td = TensorDict(batch_size=[4])
    td["language_instruction"] = NonTensorStack("a", "bb", "a", "a")
    out = encode(td)
    assert out["instruction_embedding"].shape == (4, 3)
    assert (out["instruction_embedding"][1] == expected("bb")).all()
    td2 = TensorDict(batch_size=[2])
    td2["language_instruction"] = NonTensorStack("bb", "ccc")
    encode(td2)
    assert encoder.seen == ["a", "bb", "ccc"]
    assert set(encode.cache) == {"a", "bb", "ccc"}


def test_encode_in_env_serial_and_units():
    encoder = CountingEncoder()
    env = TransformedEnv(StepEncodingEnv(max_steps=8, switch_every=3), EncodeInstruction(encoder))
    check_env_specs(env)
    rollout = env.rollout(8, StepActionPolicy())
    emb = rollout["instruction_embedding"]
    assert emb.shape == (8, 3)
    for t in range(8):
        assert (emb[t] == expected(f"task {t // 3}")).all()
    assert len(encoder.seen) == len(set(encoder.seen))
    serial = TransformedEnv(SerialEnv(2, partial(StepEncodingEnv, max_steps=4)), EncodeInstruction(CountingEncoder()))
    check_env_specs(serial)
    assert serial.rollout(3, StepActionPolicy())["instruction_embedding"].shape == (2, 3, 3)
    # encoded before the history: the units carry the embedding of their first step
    hist = TransformedEnv(
        StepEncodingEnv(max_steps=9, switch_every=2),
        Compose(EncodeInstruction(CountingEncoder()), UnitHistory(1, 3, 1)),
    )
    check_env_specs(hist)
    r = hist.rollout(9, StepActionPolicy())
    assert r["unit", "instruction_embedding"].shape == (9, 2, 3)
    assert (r["unit", "instruction_embedding"][4, 1] == expected("task 2")).all()  # unit 2 starts at step 4
    # or on the units themselves
    units = TrajectoryUnits(1, 3, 2)(step_window(1, 7, switch_every=2))
    enc = EncodeInstruction(CountingEncoder(), ("unit", "language_instruction"), ("unit", "instruction_embedding"))
    out = enc(units)
    assert out["unit", "instruction_embedding"].shape == (1, 2, 3)
    assert (out["unit", "instruction_embedding"][0, 1] == expected("task 0")).all()


def test_encode_replay_buffer_windows():
    rb = ReplayBuffer(storage=LazyTensorStorage(100), transform=EncodeInstruction(CountingEncoder()), batch_size=6)
    rb.extend(step_window(1, 12, switch_every=4)[0])
    sample = rb.sample()
    assert sample["instruction_embedding"].shape == (6, 3)
    assert "instruction_embedding" not in rb.storage[:].keys()
    windows = step_window(3, 8, switch_every=4)
    out = Compose(RelabelInstruction(), EncodeInstruction(CountingEncoder()))(windows)
    assert out["instruction_embedding"].shape == (3, 8, 3)
    assert (out["instruction_embedding"] == expected(NO_LANGUAGE)).all()


def test_encode_errors():
    with pytest.raises(TypeError, match="callable"):
        EncodeInstruction("minilm")
    bad = EncodeInstruction(lambda texts: torch.zeros(len(texts) + 1, 4))
    td = TensorDict(batch_size=[1])
    td["language_instruction"] = NonTensorStack("x")
    with pytest.raises(ValueError, match=r"shape \(2, 4\) for 1 strings"):
        bad(td)
    with pytest.raises(ValueError, match="E=4, embed_dim=8"):
        EncodeInstruction(lambda texts: torch.zeros(len(texts), 4), embed_dim=8)(td)
    with pytest.raises(KeyError, match="goal_text"):
        TransformedEnv(StepEncodingEnv(), EncodeInstruction(CountingEncoder(), in_key="goal_text")).observation_spec
