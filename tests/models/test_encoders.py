"""The frozen ViT loads from ``encoder_path`` strictly: the file's tensors must be exactly the ViT's."""

import pytest
import torch
from safetensors.torch import save_file

from worldagen_rl.errors import CheckpointError, WorldAgenError
from worldagen_rl.models.encoders import ViTPatchEncoder

SIZES = dict(image_size=16, patch_size=8, width=16, depth=1, heads=2)


@pytest.fixture
def weights():
    """A timm ViT's own state dict (the real layout of a timm checkpoint)."""
    torch.manual_seed(0)
    return {k: v.clone() for k, v in ViTPatchEncoder(**SIZES).vit.state_dict().items()}


def test_a_matching_file_loads_every_tensor(tmp_path, weights):
    file = tmp_path / "vit.safetensors"
    save_file(weights, str(file))
    torch.manual_seed(1)  # another random init: every tensor must come from the file
    loaded = ViTPatchEncoder(**SIZES, path=file).vit.state_dict()
    assert loaded.keys() == weights.keys()
    assert all(torch.equal(loaded[k], weights[k]) for k in weights)


def test_a_pth_checkpoint_under_model_loads_too(tmp_path, weights):
    file = tmp_path / "vit.pth"
    torch.save({"model": weights}, file)
    loaded = ViTPatchEncoder(**SIZES, path=file).vit.state_dict()
    assert torch.equal(loaded["pos_embed"], weights["pos_embed"])


def _refused(path) -> str:
    with pytest.raises(CheckpointError) as info:
        ViTPatchEncoder(**SIZES, path=path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    assert isinstance(info.value, WorldAgenError)  # the CLI prints it as one line
    return message


def test_a_file_missing_a_tensor_is_refused_naming_it(tmp_path, weights):
    file = tmp_path / "vit.safetensors"
    save_file({k: v for k, v in weights.items() if k != "blocks.0.attn.qkv.weight"}, str(file))
    assert "1 missing (blocks.0.attn.qkv.weight)" in _refused(file)


def test_a_file_with_an_extra_tensor_is_refused_naming_it(tmp_path, weights):
    file = tmp_path / "vit.safetensors"
    save_file({**weights, "head.weight": torch.zeros(10, 16)}, str(file))
    assert "1 unexpected (head.weight)" in _refused(file)


def test_a_tensor_of_another_shape_is_refused_naming_it(tmp_path, weights):
    file = tmp_path / "vit.safetensors"
    save_file({**weights, "pos_embed": torch.zeros(1, 17, 16)}, str(file))
    assert "pos_embed [1, 17, 16] vs [1, 5, 16]" in _refused(file)


def test_a_missing_or_unreadable_file_is_one_line(tmp_path):
    assert "no such checkpoint file" in _refused(tmp_path / "nowhere.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    assert "unreadable checkpoint" in _refused(tmp_path / "junk.safetensors")
