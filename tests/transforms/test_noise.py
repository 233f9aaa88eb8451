"""ObservationNoise: units of the std, re-quantisation, errors, and the TorchRL transform contract."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from _step_env import StepActionPolicy, StepEncodingEnv
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from worldagen_rl.keys import IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from worldagen_rl.envs.noise import ObservationNoise


def _images(value=128, batch=64, size=16):
    return TensorDict(
        {IMAGE_KEY: torch.full((batch, 3, size, size), value, dtype=torch.uint8),
         STATE_KEY: torch.zeros(batch, 7)},
        batch_size=[batch],
    )


@pytest.mark.parametrize("std", [0.02, 0.1, 0.2])
def test_image_std_is_in_unit_intensity(std):
    out = ObservationNoise(std, in_keys=[IMAGE_KEY], seed=0)(_images())
    image = out[IMAGE_KEY]
    assert image.dtype == torch.uint8
    measured = (image.float() / 255 - 128 / 255).std().item()
    # quantisation adds ~1/(255 sqrt(12)); 48k samples: well within 5 %
    assert abs(measured - std) < 0.05 * std + 2e-3
    # the state was not named: untouched
    assert (out[STATE_KEY] == 0).all()


def test_image_is_clipped_and_requantised():
    out = ObservationNoise(0.5, in_keys=[IMAGE_KEY], seed=0)(_images(value=250))
    image = out[IMAGE_KEY]
    assert image.max() == 255 and image.min() < 200
    # values land on the uint8 grid and the clip keeps a mass at 255
    assert (image == 255).float().mean() > 0.3


def test_state_std_is_in_its_own_units():
    out = ObservationNoise(0.3, in_keys=[STATE_KEY], seed=0)(_images(batch=4096))
    assert abs(out[STATE_KEY].std().item() - 0.3) < 0.01
    assert (out[IMAGE_KEY] == 128).all()


def test_per_key_std_and_seed_reproducible():
    t1 = ObservationNoise([0.1, 1.0], in_keys=[IMAGE_KEY, STATE_KEY], seed=3)
    t2 = ObservationNoise([0.1, 1.0], in_keys=[IMAGE_KEY, STATE_KEY], seed=3)
    a, b = t1(_images()), t2(_images())
    assert (a[IMAGE_KEY] == b[IMAGE_KEY]).all() and (a[STATE_KEY] == b[STATE_KEY]).all()
    assert a[STATE_KEY].std() > 0.9
    c = ObservationNoise([0.1, 1.0], in_keys=[IMAGE_KEY, STATE_KEY], seed=4)(_images())
    assert not (a[STATE_KEY] == c[STATE_KEY]).all()


def test_zero_std_is_identity():
    td = _images()
    out = ObservationNoise(0.0, in_keys=[IMAGE_KEY, STATE_KEY])(td.clone())
    assert (out == td).all()


def test_bad_std_names_it():
    with pytest.raises(ValueError, match=r"std=1.5.*\('observation', 'image'\).*\[0, 1\]"):
        ObservationNoise(1.5, in_keys=[IMAGE_KEY])(_images())
    with pytest.raises(ValueError, match="std=-0.1"):
        ObservationNoise(-0.1)
    with pytest.raises(ValueError, match="2 std values for 1 in_keys"):
        ObservationNoise([0.1, 0.2], in_keys=[IMAGE_KEY])
    # an out-of-range image std is refused as soon as it meets the env's specs
    with pytest.raises(ValueError, match="std=2.0"):
        TransformedEnv(StepEncodingEnv(), ObservationNoise(2.0)).observation_spec
    with pytest.raises(KeyError, match="depth"):
        ObservationNoise(0.1, in_keys=[("observation", "depth")])(_images())
    with pytest.raises(TypeError, match="step_count"):
        ObservationNoise(0.1, in_keys=["step_count"])(TensorDict(step_count=torch.zeros(2, 1, dtype=torch.long)))


def test_default_keys_are_the_cameras_present():
    t = ObservationNoise(0.2, seed=0)
    out = t(_images())  # no wrist camera here: skipped
    assert (out[IMAGE_KEY] != 128).any() and (out[STATE_KEY] == 0).all()
    assert WRIST_IMAGE_KEY in t.in_keys


def _noisy_env(**kw):
    return TransformedEnv(
        StepEncodingEnv(max_steps=6, **kw),
        ObservationNoise([0.1, 0.05], in_keys=[IMAGE_KEY, STATE_KEY], seed=0),
    )


def test_env_contract_single_and_serial():
    env = _noisy_env(state_low=-1.0)
    check_env_specs(env)
    # a bounded float key is advertised unbounded (noise can leave its bounds)
    assert env.observation_spec[STATE_KEY].__class__.__name__.startswith("Unbounded")
    rollout = env.rollout(5, StepActionPolicy())
    clean = StepEncodingEnv(max_steps=6).rollout(5, StepActionPolicy())
    assert (rollout[IMAGE_KEY] != clean[IMAGE_KEY]).any()
    # noise on the reset observation too
    assert (rollout[0][IMAGE_KEY] != clean[0][IMAGE_KEY]).any()
    assert (rollout["next", STATE_KEY] - clean["next", STATE_KEY]).std() > 0.02
    serial = SerialEnv(2, _noisy_env)
    check_env_specs(serial)
    serial.close()
    outer = TransformedEnv(SerialEnv(2, partial(StepEncodingEnv, max_steps=6)), ObservationNoise(0.1, seed=1))
    check_env_specs(outer)
    r = outer.rollout(3, StepActionPolicy())
    assert r[IMAGE_KEY].shape[:2] == (2, 3)


def test_replay_buffer_and_compose():
    rb = ReplayBuffer(storage=LazyTensorStorage(100), transform=ObservationNoise(0.1, in_keys=[IMAGE_KEY], seed=0), batch_size=8)
    rb.extend(_images(batch=32))
    sample = rb.sample()
    assert (sample[IMAGE_KEY] != 128).any()
    # stored data untouched (the inverse is the identity)
    assert (rb.storage[:][IMAGE_KEY] == 128).all()
    both = Compose(ObservationNoise(0.1, in_keys=[IMAGE_KEY], seed=0), ObservationNoise(1.0, in_keys=[STATE_KEY], seed=0))
    out = both(_images())
    assert (out[IMAGE_KEY] != 128).any() and out[STATE_KEY].std() > 0.5
