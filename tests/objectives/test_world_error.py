"""The one world-model error measure: eval's pixel MSE and TTT's loss_obs are one number in two units."""

import pytest
import torch

from worldagen_rl.models import WorldAgen, tiny
from worldagen_rl.objectives import WorldAgenLoss
from worldagen_rl.objectives.loss import observation_loss
from worldagen_rl.objectives.world_error import LOSS_OBS, PIXEL_MSE, WorldModelError, error_unit, world_model_error


@pytest.fixture
def windows_and_loss():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = WorldAgen(tiny(depth=1, image_size=32, decoder_width=32, obs_weight=0.25)).eval()
    return model.dummy_input(batch=3), WorldAgenLoss(model)


def test_the_pixel_mse_is_loss_obs_divided_by_its_weight_and_each_names_its_unit(windows_and_loss):
    windows, loss = windows_and_loss
    pixel = world_model_error(loss, windows)
    weighted = world_model_error(loss, windows, weighted=True)
    assert pixel.unit == PIXEL_MSE and weighted.unit == "loss_obs (0.25 x pixel MSE)"
    # the very numbers eval (scale=obs_weight) and TTT (as the loss returns it) computed before the measure
    assert weighted.value == observation_loss(loss, windows)
    assert pixel.value == observation_loss(loss, windows, scale=0.25)
    assert weighted.value == pytest.approx(0.25 * pixel.value, rel=1e-6)


def test_nothing_measured_still_names_the_unit_and_a_module_without_a_weight_is_loss_obs_only(windows_and_loss):
    _, loss = windows_and_loss
    assert world_model_error(loss, None) == WorldModelError(None, PIXEL_MSE)

    class Bare(torch.nn.Module):  # returns loss_obs, says nothing of its weight
        def forward(self, td):
            return loss(td)

    windows, _ = windows_and_loss
    assert world_model_error(Bare(), windows, weighted=True).unit == LOSS_OBS
    with pytest.raises(ValueError, match="no obs_weight"):
        world_model_error(Bare(), windows)


def test_patch_normalised_targets_are_another_unit():
    assert error_unit(obs_norm="patch") == "patch-normalised pixel MSE"
    assert error_unit(weight=0.1, obs_norm="patch") == "loss_obs (0.1 x patch-normalised pixel MSE)"
    assert WorldModelError(0.5, PIXEL_MSE).header("threshold") == "threshold (pixel MSE)"
