"""The full model: shapes, input errors, checkpoints, configs, overfitting."""

import pytest
import torch
from _models_util import small_config

from worldagen_rl.keys import unit_key
from worldagen_rl.models import WorldAgen, WorldAgenConfig, paper, preset, tiny
from worldagen_rl.objectives import WorldAgenLoss


def test_output_shapes(model):
    c = model.config
    out = model(model.dummy_input(batch=3))
    assert out["unit", "pred", "action"].shape == (3, c.units, c.m, c.action_dim)
    assert out["unit", "pred", "gripper_logit"].shape == (3, c.units, c.m)
    for cam in c.cameras:
        assert out["unit", "pred", cam].shape == (3, c.units, c.n, c.patches, c.patch_dim)
    assert out["unit", "pred", "action"][..., :-1].abs().max() <= 1


def test_extra_batch_dims_and_fewer_units(model):
    td = model.dummy_input(batch=4, units=2)
    flat = model(td.clone())["unit", "pred", "action"]
    nested = td.reshape(2, 2)
    out = model(nested)["unit", "pred", "action"]
    assert out.shape[:3] == (2, 2, 2)
    assert torch.allclose(out.reshape(flat.shape), flat, atol=1e-6)


def test_no_world_model_removes_the_queries():
    model = WorldAgen(small_config(world_model=False))
    assert model.layout.size == 1 + 1 + 5 + 8 + 5
    out = model(model.dummy_input(batch=2))
    assert unit_key("pred", "image") not in out.keys(True)
    assert "loss_obs" not in WorldAgenLoss(model)(model.dummy_input(batch=2)).keys()


@pytest.mark.parametrize(
    "key, change, message",
    [
        (("unit", "observation", "image"), lambda v: v[..., :16, :16], r"expected shape \[2, 3, 1, 3, 32, 32\] \(uint8\), got \[2, 3, 1, 3, 16, 16\]"),
        (("unit", "observation", "image"), lambda v: v.float(), r"\(uint8\), got .* \(float32\)"),
        (("unit", "action"), lambda v: v[..., :6], r"unit', 'action'\): expected shape \[\*B, N, 5, 7\] \(float\), got \[2, 3, 5, 6\]"),
        (("unit", "observation", "state"), lambda v: v.to(torch.int64), r"state'\): expected shape .*\(float\), got \[2, 3, 1, 7\] \(int64\)"),
        (("unit", "is_first"), lambda v: v.float(), r"is_first'\): expected shape \[2, 3\] \(bool\)"),
    ],
)
def test_bad_input_names_key_and_shapes(model, key, change, message):
    td = model.dummy_input(batch=2)
    value = change(td.get(key))
    td = td.exclude(key)
    td["unit"].batch_size = []
    td.set(key, value)
    with pytest.raises(ValueError, match=message):
        model(td)


def test_context_reads_the_executed_actions_and_the_loss_targets_the_labels(model):
    td = model.dummy_input(batch=2)
    loss = WorldAgenLoss(model)
    plain = model(td.clone())["unit", "pred", "action"]
    same = td.clone()
    same["unit", "executed_action"] = td["unit", "action"].clone()
    assert torch.equal(model(same)["unit", "pred", "action"], plain)
    # unit 0's A slots: read by the later units only
    first = same.clone()
    first["unit", "executed_action"][:, 0] = -first["unit", "executed_action"][:, 0]
    out = model(first)["unit", "pred", "action"]
    assert torch.equal(out[:, 0], plain[:, 0]) and not torch.allclose(out[:, 1:], plain[:, 1:])
    # the last unit's A slots are read by no one: its labels are only the targets
    last = same.clone()
    last["unit", "executed_action"][:, -1] = 0.3
    assert torch.equal(model(last)["unit", "pred", "action"], plain)
    moved = same.clone()
    moved["unit", "action"][:, -1] = -moved["unit", "action"][:, -1]
    assert torch.equal(model(moved.clone())["unit", "pred", "action"], plain)
    assert loss(moved)["loss_arm"] != loss(same.clone())["loss_arm"]
    bad = td.clone()
    bad["unit", "executed_action"] = td["unit", "action"][..., :6].clone()
    with pytest.raises(ValueError, match=r"executed_action'\): expected shape \[2, 3, 5, 7\]"):
        model(bad)


def test_missing_key_is_named(model):
    td = model.dummy_input(batch=2).exclude(("unit", "instruction_embedding"))
    with pytest.raises(KeyError, match="instruction_embedding"):
        model(td)


def test_too_many_units(model):
    model2 = WorldAgen(small_config(units=2))
    with pytest.raises(ValueError, match="at most units=2"):
        model2(model.dummy_input(batch=1, units=3))


def test_a_plain_dict_says_a_tensordict_was_expected(model):
    with pytest.raises(TypeError, match="WorldAgen: expected a TensorDict of 'unit' inputs, got a dict"):
        model(model.dummy_input(batch=1).to_dict())


@pytest.mark.parametrize("batch, units", [(0, 3), (2, 0)])
def test_an_empty_batch_is_a_clear_error(model, batch, units):
    td = model.dummy_input(batch=batch, units=units)
    with pytest.raises(ValueError, match=r"WorldAgen: an empty batch \(leading shape \[.*\]\)"):
        model(td.clone())
    with pytest.raises(ValueError, match="WorldAgen: an empty batch"):
        WorldAgenLoss(model)(td.clone())


@pytest.mark.parametrize("damage", ["truncated", "missing", "other model"])
def test_load_of_a_damaged_folder_names_the_file(tmp_path, model, damage):
    from worldagen_rl.errors import CheckpointError

    model.save(tmp_path / "ckpt")
    file = tmp_path / "ckpt" / "model.safetensors"
    if damage == "truncated":
        file.write_bytes(file.read_bytes()[:1000])
        match = "model.safetensors: unreadable safetensors file, truncated or corrupt"
    elif damage == "missing":
        file.unlink()
        match = "model.safetensors: no such checkpoint file"
    else:  # weights of a wider model under this config
        WorldAgen(small_config(width=64, mlp_width=128)).save(tmp_path / "wide")
        (tmp_path / "wide" / "config.json").write_text((tmp_path / "ckpt" / "config.json").read_text())
        file = tmp_path / "wide" / "model.safetensors"
        match = r"model.safetensors: does not match the model: \d+ of another shape, file vs model \(.* vs .*more\)"
    with pytest.raises(CheckpointError, match=match) as err:
        WorldAgen.load(file.parent)
    assert str(file) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_save_load_identical(tmp_path, backbone):
    torch.manual_seed(1)
    model = WorldAgen(small_config(backbone=backbone)).eval()
    td = model.dummy_input(batch=2)
    model.save(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "model.safetensors").exists()
    again = WorldAgen.load(tmp_path / "ckpt").eval()
    assert again.config == model.config
    a, b = model(td.clone()), again(td.clone())
    for key in model.out_keys:
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("backbone", "llama", "WorldAgenConfig.backbone"),
        ("n", 7, "WorldAgenConfig.n: must be <= m"),
        ("kv_heads", 3, "WorldAgenConfig.kv_heads"),
        ("patch_size", 10, "WorldAgenConfig.patch_size"),
        ("mask", "leaky", "WorldAgenConfig.mask"),
        ("obs_weight", -1.0, "WorldAgenConfig.obs_weight"),
        ("depth", 0, "WorldAgenConfig.depth"),
        ("encoder_patch_size", 6, "WorldAgenConfig.encoder_patch_size"),
        ("encoder_kernel", 5, "WorldAgenConfig.encoder_kernel"),
    ],
)
def test_config_checks_itself(field, value, message):
    with pytest.raises(ValueError, match=message):
        tiny(**{field: value})


def test_config_round_trip(tmp_path):
    cfg = paper(text_encoder="minilm", instruction_dim=384)
    cfg.save(tmp_path / "c.json")
    assert WorldAgenConfig.load(tmp_path / "c.json") == cfg
    with pytest.raises(ValueError, match="unknown field"):
        WorldAgenConfig.from_dict({"widht": 3})
    assert preset("tiny") == tiny()


def test_gpt2_needs_plain_heads():
    with pytest.raises(ValueError, match="gpt2"):
        tiny(backbone="gpt2", kv_heads=2)


def test_overlapping_conv_stem_mixes_neighbouring_patches():
    from worldagen_rl.models.encoders import ConvStem

    torch.manual_seed(0)
    image = torch.zeros(1, 1, 3, 32, 32)
    moved = image.clone()
    moved[..., :, [8, 15]] = 1.0  # the edge columns of the second patch column (stride 8)
    for kernel, leaks in ((2, False), (3, True), (4, True)):
        stem = ConvStem(width=16, stride=8, kernel=kernel)
        for i, layer in enumerate(stem.net):  # GroupNorm's statistics span the image: keep the convolutions' reach
            if isinstance(layer, torch.nn.GroupNorm):
                stem.net[i] = torch.nn.Identity()
        a, b = stem(image), stem(moved)
        assert a.shape == (1, 1, 16, 16)
        change = (a - b).abs().view(4, 4, 16).amax(dim=(0, 2))  # per patch column
        assert change[1] > 0
        assert bool(change[[0, 2, 3]].amax() > 0) == leaks, kernel  # a neighbour sees them only with overlap


def test_tiny_preset_size():
    model = WorldAgen(tiny())
    assert 0.8e6 < model.num_parameters() < 2e6


def test_frozen_vit_encoder_from_a_local_checkpoint(tmp_path):
    from safetensors.torch import save_file

    cfg = small_config(image_encoder="vit", encoder_width=32, encoder_depth=1, encoder_heads=2, encoder_patch_size=16)
    donor = WorldAgen(cfg)
    weights = {k: v.contiguous() for k, v in donor.image_encoder.vit.vit.state_dict().items()}
    save_file(weights, str(tmp_path / "vit.safetensors"))
    model = WorldAgen(small_config(image_encoder="vit", encoder_width=32, encoder_depth=1, encoder_heads=2,
                                   encoder_patch_size=16, encoder_path=str(tmp_path / "vit.safetensors")))
    assert model.config.freeze_encoder
    vit = model.image_encoder.vit.vit
    assert torch.equal(vit.patch_embed.proj.weight, donor.image_encoder.vit.vit.patch_embed.proj.weight)
    assert not any(p.requires_grad for p in vit.parameters())
    assert model.num_parameters(trainable=True) < model.num_parameters()
    model.train()
    assert not vit.training


def _smooth_targets(td, cameras, g):
    for cam in cameras:
        shape = td["unit", "target", cam].shape
        blocks = torch.randint(0, 256, (*shape[:-2], 4, 4), generator=g, dtype=torch.uint8)
        td["unit", "target", cam] = blocks.repeat_interleave(shape[-1] // 4, -1).repeat_interleave(shape[-2] // 4, -2)


@pytest.mark.slow
def test_tiny_overfits_16_units():
    torch.manual_seed(0)
    model = WorldAgen(tiny())
    loss = WorldAgenLoss(model)
    td = model.dummy_input(batch=8, units=2, seed=3)  # 16 units
    g = torch.Generator().manual_seed(1)
    _smooth_targets(td, model.config.cameras, g)
    action = torch.rand(8, 2, 5, 7, generator=g) * 1.8 - 0.9
    action[..., -1] = torch.sign(action[..., -1])
    td["unit", "action"] = action
    opt = torch.optim.AdamW(model.parameters(), 2e-3, weight_decay=0.0)
    for _ in range(1500):
        out = loss(td.clone())
        total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()
        terms = {k: float(out[k]) for k in out.keys() if k.startswith("loss_")}
        if max(terms.values()) < 1e-3:
            with torch.no_grad():
                pred = model(td.clone())["unit", "pred", "action"]
            if (pred[..., :-1] - action[..., :-1]).abs().max() < 0.02:
                break
    assert max(terms.values()) < 1e-3, terms
    assert (pred[..., :-1] - action[..., :-1]).abs().max() < 0.02
    assert ((pred[..., -1] > 0) == (action[..., -1] > 0)).all()


def test_agent_only_forward_matches_the_full_forward(model):
    x = model.read(model.dummy_input(batch=2))
    full, agent = model.run(x), model.run(x, world=False)
    assert set(agent) == {"action", "gripper_logit"}
    for key in agent:
        torch.testing.assert_close(agent[key], full[key], atol=1e-5, rtol=0)


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_backbone_from_a_local_pretrained_folder(tmp_path, backbone):
    donor = WorldAgen(small_config(backbone=backbone))
    donor.backbone.model.save_pretrained(tmp_path / "bb")
    model = WorldAgen(small_config(backbone=backbone, backbone_path=str(tmp_path / "bb")))
    for (name, a), (_, b) in zip(donor.backbone.named_parameters(), model.backbone.named_parameters()):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="do not match"):
        WorldAgen(small_config(backbone=backbone, depth=3, backbone_path=str(tmp_path / "bb")))


def test_precomputed_features_replace_the_pixels_of_a_frozen_encoder():
    torch.manual_seed(0)
    cfg = small_config(image_encoder="vit", encoder_width=32, encoder_depth=1, encoder_heads=2,
                       encoder_patch_size=16, freeze_encoder=True)
    model = WorldAgen(cfg).eval()
    td = model.dummy_input(batch=2)
    feats = model.image_features({cam: td["unit", "observation", cam] for cam in cfg.cameras})
    assert feats["image"].shape == (2, 3, 1, 4, 32)
    from_pixels = model(td.clone())
    cached = td.clone()
    for cam in cfg.cameras:
        cached["unit", "features", cam] = feats[cam]
        del cached["unit", "observation", cam]
    from_features = model(cached)
    for key in model.out_keys:
        torch.testing.assert_close(from_features[key], from_pixels[key], atol=0, rtol=0)
    trainable = WorldAgen(small_config())
    bad = trainable.dummy_input(batch=1)
    bad["unit", "features", "image"] = torch.zeros(1, 3, 1, 16, 128)
    with pytest.raises(ValueError, match="frozen"):
        trainable(bad)


def test_robot_without_gripper():
    model = WorldAgen(small_config(gripper=False, action_dim=9, state_dim=9))
    td = model.dummy_input(batch=2)
    out = model(td)
    assert out["unit", "pred", "action"].shape[-1] == 9
    assert unit_key("pred", "gripper_logit") not in out.keys(True)
    assert "loss_gripper" not in WorldAgenLoss(model)(model.dummy_input(batch=2)).keys()
    assert model.actor()(model.dummy_input(batch=2, units=1))["vla_action", "chunk"].shape == (2, 5, 9)


def test_vector_world_target():
    model = WorldAgen(small_config(vector_dim=6))
    td = model.dummy_input(batch=2)
    out = model(td.clone())
    assert out["unit", "pred", "vector"].shape == (2, 3, 1, 6)
    loss = WorldAgenLoss(model)
    base = loss(td.clone())["loss_obs"]
    td2 = td.clone()
    td2["unit", "target", "vector"] += 1.0
    assert loss(td2)["loss_obs"] > base
    with pytest.raises(ValueError, match="vector_dim"):
        small_config(vector_dim=3, world_model=False)
