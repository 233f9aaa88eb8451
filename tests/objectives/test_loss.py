"""WorldAgenLoss: terms, weights, padding, keys."""

import pytest
import torch
from torchrl.objectives import LossModule

from worldagen_rl.models import WorldAgen, tiny
from worldagen_rl.models.heads import patchify
from worldagen_rl.objectives import WorldAgenLoss


@pytest.fixture
def model():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    return WorldAgen(tiny(depth=2, image_size=32, decoder_width=32)).eval()


def _batch(model):
    td = model.dummy_input(batch=2)
    return model(td)


def test_terms_are_the_authors_losses(model):
    td = _batch(model)
    loss = WorldAgenLoss(model)
    assert isinstance(loss, LossModule)
    out = loss(td)
    assert sorted(out.keys()) == ["loss_arm", "loss_gripper", "loss_obs", "total_loss"]
    pred, act = td["unit", "pred", "action"], td["unit", "action"]
    arm = torch.nn.functional.smooth_l1_loss(pred[..., :-1], act[..., :-1])
    grip = torch.nn.functional.binary_cross_entropy_with_logits(td["unit", "pred", "gripper_logit"], (act[..., -1] > 0).float())
    obs = torch.stack([
        (td["unit", "pred", cam] - patchify(td["unit", "target", cam].float() / 255, 16)).square().mean()
        for cam in model.config.cameras
    ]).mean()
    torch.testing.assert_close(out["loss_arm"], arm)
    torch.testing.assert_close(out["loss_gripper"], 0.01 * grip)
    torch.testing.assert_close(out["loss_obs"], 0.1 * obs)
    torch.testing.assert_close(out["total_loss"], (arm + 0.01 * grip + 0.1 * obs).detach())
    assert not out["total_loss"].requires_grad and out["loss_obs"].requires_grad


def test_weights_and_patch_norm(model):
    td = _batch(model)
    base = WorldAgenLoss(model)(td)
    out = WorldAgenLoss(model, arm_weight=2.0, gripper_weight=0.0, obs_weight=1.0)(td)
    torch.testing.assert_close(out["loss_arm"], 2 * base["loss_arm"])
    assert out["loss_gripper"] == 0
    torch.testing.assert_close(out["loss_obs"], 10 * base["loss_obs"])
    normed = WorldAgenLoss(model, obs_norm="patch")
    targets = normed.obs_targets(td["unit", "target", "image"])
    assert torch.allclose(targets.mean(-1), torch.zeros(()), atol=1e-4)
    assert not torch.allclose(normed(td)["loss_obs"], base["loss_obs"])
    with pytest.raises(ValueError, match="obs_norm"):
        WorldAgenLoss(model, obs_norm="l1")


def test_padding_is_not_counted(model):
    td = _batch(model)
    loss = WorldAgenLoss(model)
    td["unit", "action_is_pad"][:, 0, 1:] = True
    td["unit", "target_is_pad"][:, 2] = True
    a = loss(td.clone())
    td2 = td.clone()
    td2["unit", "action"][:, 0, 1:] = 5.0  # padded: must not count
    td2["unit", "target", "image"][:, 2] = 0
    b = loss(td2)
    for k in ("loss_arm", "loss_gripper", "loss_obs"):
        torch.testing.assert_close(a[k], b[k])
    td3 = td.clone()
    td3["unit", "action"][:, 0, 0] = 5.0  # not padded: counts
    assert loss(td3)["loss_arm"] > a["loss_arm"]


def test_gradients_reach_the_model(model):
    out = WorldAgenLoss(model)(model.dummy_input(batch=2))
    sum(out[k] for k in out.keys() if k.startswith("loss_")).backward()
    assert model.backbone.blocks[0].self_attn.q_proj.weight.grad.abs().sum() > 0
    assert model.world_head.out.weight.grad.abs().sum() > 0


def test_set_keys(model):
    td = _batch(model)
    td["unit", "expert"] = td["unit", "action"].clone()
    loss = WorldAgenLoss(model)
    loss.set_keys(action=("unit", "expert"))
    assert ("unit", "expert") in loss.in_keys
    torch.testing.assert_close(loss(td)["loss_arm"], WorldAgenLoss(model)(td)["loss_arm"])
    with pytest.raises(KeyError, match="missing"):
        loss(td.exclude(("unit", "expert")))
