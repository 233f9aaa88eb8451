import pytest
import torch

from worldagen_rl.models.adapters import GPT2_TARGETS, QWEN3_TARGETS, AdapterError, AdapterManager, lora_targets


def _out(net, x):
    with torch.no_grad():
        return net(inputs_embeds=x).last_hidden_state


def _act(manager, name, seed=0):
    """Give an adapter non-zero B (a fresh one is a no-op), as training would."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in manager.parameters(name):
            p.add_(0.1 * torch.randn(p.shape, generator=gen))


@pytest.fixture
def x():
    return torch.randn(2, 6, 32, generator=torch.Generator().manual_seed(1))


def test_targets_per_family(backbone_factory):
    net = backbone_factory()
    targets = lora_targets(net)
    assert targets in (QWEN3_TARGETS, GPT2_TARGETS)
    manager = AdapterManager(net, rank=4)
    manager.add("s")
    wrapped = {name.rsplit(".", 1)[-1] for name, m in net.named_modules() if hasattr(m, "lora_A")}
    assert wrapped == set(targets)
    # 2 layers x (7 Qwen3 projections, or GPT-2's c_attn + 2 c_proj + c_fc), A and B each
    per_layer = 7 if targets == QWEN3_TARGETS else 4
    assert len(manager.parameters("s")) == 2 * 2 * per_layer


def test_no_targets_is_an_error():
    with pytest.raises(AdapterError, match="no LoRA target"):
        AdapterManager(torch.nn.Sequential(torch.nn.Linear(2, 2)))


def test_fresh_adapter_is_a_noop_and_removal_is_exact(backbone_factory, x):
    net = backbone_factory()
    keys = list(net.state_dict())
    base = _out(net, x)
    manager = AdapterManager(net, rank=4)
    manager.add("s", seed=0)
    assert torch.equal(_out(net, x), base)  # B starts at zero
    _act(manager, "s")
    assert not torch.equal(_out(net, x), base)
    with manager.disabled():
        assert torch.equal(_out(net, x), base)
    assert not torch.equal(_out(net, x), base)
    manager.remove("s")
    assert torch.equal(_out(net, x), base)  # atol 0
    assert list(net.state_dict()) == keys  # original modules are back
    assert manager.names == [] and manager.active is None


def test_base_requires_grad_flags_are_kept(backbone_factory):
    net = backbone_factory()
    flags = {n: p.requires_grad for n, p in net.named_parameters()}
    manager = AdapterManager(net, rank=2)
    manager.add("s")
    assert all(p.requires_grad for p in manager.parameters("s"))
    manager.remove("s")
    assert {n: p.requires_grad for n, p in net.named_parameters()} == flags


def test_switch_between_adapters(backbone_factory, x):
    net = backbone_factory()
    base = _out(net, x)
    manager = AdapterManager(net, rank=4)
    manager.add("a", seed=0)
    _act(manager, "a", seed=0)
    out_a = _out(net, x)
    manager.add("b", seed=1, rank=2)
    _act(manager, "b", seed=1)
    out_b = _out(net, x)
    assert manager.active == "b" and not torch.equal(out_a, out_b)
    manager.activate("a")
    assert torch.equal(_out(net, x), out_a)
    manager.activate(None)
    assert torch.equal(_out(net, x), base)
    manager.activate("b")
    assert torch.equal(_out(net, x), out_b)
    manager.remove("b")  # the active one: the base model runs, "a" is kept
    assert manager.active is None and manager.names == ["a"]
    assert torch.equal(_out(net, x), base)
    manager.activate("a")
    assert torch.equal(_out(net, x), out_a)
    assert manager.config("a")["rank"] == 4


def test_merge_and_exact_unmerge(backbone_factory, x):
    net = backbone_factory()
    weights = {k: v.clone() for k, v in net.state_dict().items()}
    manager = AdapterManager(net, rank=4)
    manager.add("s", seed=0)
    _act(manager, "s")
    adapted = _out(net, x)
    manager.merge()
    assert manager.merged == "s"
    changed = [k for k, v in net.state_dict().items() if "base_layer" in k and k.endswith("weight")]
    merged_weights = dict(net.state_dict())
    assert changed and all(not torch.equal(merged_weights[k], weights[k.replace(".base_layer", "")]) for k in changed)
    torch.testing.assert_close(_out(net, x), adapted, rtol=1e-5, atol=1e-5)
    manager.unmerge()
    assert manager.merged is None
    torch.testing.assert_close(_out(net, x), adapted, rtol=1e-5, atol=1e-5)  # unmerged, still active
    for key, value in net.state_dict().items():
        if "lora_" not in key:
            assert torch.equal(value, weights[key.replace(".base_layer", "")]), key  # bit-exact
    manager.remove("s")
    assert all(torch.equal(v, weights[k]) for k, v in net.state_dict().items())


def test_switching_away_from_a_merged_adapter_unmerges_exactly(tiny_qwen3):
    net = tiny_qwen3()
    weights = {k: v.clone() for k, v in net.state_dict().items()}
    manager = AdapterManager(net, rank=4)
    manager.add("a", seed=0)
    _act(manager, "a")
    manager.add("b", seed=1)
    manager.merge("a")
    manager.activate("b")
    assert manager.merged is None
    manager.remove_all()
    assert all(torch.equal(v, weights[k]) for k, v in net.state_dict().items())


def test_save_load_round_trip(backbone_factory, x, tmp_path):
    net = backbone_factory()
    manager = AdapterManager(net, rank=4, alpha=8)
    manager.add("scene", seed=0)
    _act(manager, "scene")
    adapted = _out(net, x)
    path = manager.save("scene", tmp_path / "scene.safetensors")
    manager.remove("scene")

    fresh = backbone_factory()  # same seed: same base weights
    other = AdapterManager(fresh, rank=64)
    assert other.load(path) == "scene"
    assert other.config("scene") == {"rank": 4, "alpha": 8.0, "dropout": 0.0, "target_modules": sorted(other.target_modules)}
    assert torch.equal(_out(fresh, x), adapted)  # atol 0


def _saved(tmp_path, tiny_qwen3):
    net = tiny_qwen3()
    manager = AdapterManager(net, rank=4)
    manager.add("s", seed=0)
    _act(manager, "s")
    path = manager.save("s", tmp_path / "s.safetensors")
    manager.remove("s")
    return manager, path


def test_truncated_file_is_a_one_line_error(tmp_path, tiny_qwen3):
    manager, path = _saved(tmp_path, tiny_qwen3)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(AdapterError) as err:
        manager.load(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert manager.names == []


def test_altered_tensor_bytes_are_detected(tmp_path, tiny_qwen3):
    manager, path = _saved(tmp_path, tiny_qwen3)
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF  # inside the last tensor's data: the header still parses
    path.write_bytes(bytes(data))
    with pytest.raises(AdapterError, match="SHA-256") as err:
        manager.load(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert manager.names == []


def test_an_adapter_bound_to_another_policy_is_refused(tmp_path, tiny_qwen3):
    model = tiny_qwen3()
    manager = AdapterManager(model, rank=4)
    manager.add("s")
    path = manager.save("s", tmp_path / "s.safetensors", base_digest="a" * 64, peft=False)
    with pytest.raises(AdapterError, match="another|not this one") as err:
        AdapterManager(model, rank=4).load(path, base_digest="b" * 64)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert AdapterManager(model, rank=4).load(path, base_digest="a" * 64) == "s"


def test_missing_file_and_foreign_backbone(tmp_path, tiny_qwen3):
    manager, path = _saved(tmp_path, tiny_qwen3)
    with pytest.raises(AdapterError, match="no such adapter file"):
        manager.load(tmp_path / "absent.safetensors")
    wider = AdapterManager(tiny_qwen3(width=64), rank=4)
    with pytest.raises(AdapterError, match="shape") as err:
        wider.load(path)
    assert str(path) in str(err.value)
    assert wider.names == []


@pytest.mark.parametrize("kwargs, field", [({"rank": 0}, "rank"), ({"alpha": 0}, "alpha"), ({"dropout": 1.0}, "dropout")])
def test_bad_settings_name_the_field(kwargs, field, tiny_qwen3):
    with pytest.raises(AdapterError, match=field):
        AdapterManager(tiny_qwen3(), **kwargs)


def test_duplicate_and_unknown_names(tiny_qwen3):
    manager = AdapterManager(tiny_qwen3(), rank=2)
    manager.add("s")
    with pytest.raises(AdapterError, match="exists already"):
        manager.add("s")
    with pytest.raises(AdapterError, match="no adapter named 'z'"):
        manager.activate("z")


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_worldagen_backbone_adapter_is_exactly_removable(backbone):
    from worldagen_rl.models.config import tiny
    from worldagen_rl.models.worldagen import WorldAgen

    torch.manual_seed(0)
    model = WorldAgen(tiny(image_size=32, depth=1, backbone=backbone)).eval()
    td = model.dummy_input(batch=2)
    keys = ("unit", "pred", "action"), ("unit", "pred", "image")
    with torch.no_grad():
        base = model(td.clone())
    weights = {k: v.clone() for k, v in model.state_dict().items()}
    manager = AdapterManager(model, rank=4)
    assert manager.backbone is model.backbone
    manager.add("scene", seed=0)
    # only the backbone carries LoRA, never the heads or the encoders
    assert all(n.startswith("backbone.") for n, _ in model.named_parameters() if "lora_" in n)
    _act(manager, "scene")
    with torch.no_grad():
        adapted = model(td.clone())
        assert not torch.equal(adapted[keys[1]], base[keys[1]])
        manager.merge()
        torch.testing.assert_close(model(td.clone())[keys[1]], adapted[keys[1]], rtol=1e-4, atol=1e-5)
        manager.unmerge()
        manager.remove("scene")
        again = model(td.clone())
    for key in keys:
        assert torch.equal(again[key], base[key])  # atol 0
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def test_peft_loads_the_saved_adapter(backbone_factory, x, tmp_path):
    """``save`` also writes peft's layout: peft's own loaders give the adapted outputs on a fresh base."""
    from peft import PeftModel

    net = backbone_factory()
    manager = AdapterManager(net, rank=4, alpha=8)
    manager.add("scene", seed=0)
    _act(manager, "scene")
    adapted = _out(net, x)
    manager.save("scene", tmp_path / "scene.safetensors")
    folder = tmp_path / "scene"
    assert sorted(p.name for p in folder.iterdir()) == ["adapter_config.json", "adapter_model.safetensors"]

    peft_model = PeftModel.from_pretrained(backbone_factory(), folder).eval()
    assert torch.equal(_out(peft_model, x), adapted)  # atol 0
    peft_model.load_adapter(folder, adapter_name="again")
    peft_model.set_adapter("again")
    assert torch.equal(_out(peft_model, x), adapted)
    # the checked file is still the one the manager loads
    other = AdapterManager(backbone_factory(), rank=2)
    assert other.load(tmp_path / "scene.safetensors") == "scene"
    assert torch.equal(_out(other.backbone, x), adapted)


def test_peft_loads_a_worldagen_backbone_adapter(tmp_path):
    from peft import PeftModel

    from worldagen_rl.models.config import tiny
    from worldagen_rl.models.worldagen import WorldAgen

    def build():
        torch.manual_seed(0)
        return WorldAgen(tiny(image_size=32, depth=1)).eval()

    model = build()
    td = model.dummy_input(batch=2)
    manager = AdapterManager(model, rank=4)
    manager.add("scene", seed=0)
    _act(manager, "scene")
    with torch.no_grad():
        adapted = model(td.clone())
    manager.save("scene", tmp_path / "scene.safetensors")
    fresh = build()
    PeftModel.from_pretrained(fresh.backbone, tmp_path / "scene")  # injects LoRA into fresh.backbone in place
    with torch.no_grad():
        out = fresh(td.clone())
    for key in (("unit", "pred", "action"), ("unit", "pred", "image")):
        assert torch.equal(out[key], adapted[key])


def test_the_adapter_repository_opens_in_peft_and_names_its_base(backbone_factory, x, tmp_path):
    """``adapter_repo``: the checked file as it is, peft's layout (written from it) naming the base, and a card."""
    import json

    from huggingface_hub import ModelCard
    from peft import PeftModel
    from safetensors.torch import load_file

    from worldagen_rl.models.adapters import adapter_repo

    net = backbone_factory()
    manager = AdapterManager(net, rank=4, alpha=8)
    manager.add("scene", seed=0)
    _act(manager, "scene")
    adapted = _out(net, x)
    file = manager.save("scene", tmp_path / "adapters" / "scene.safetensors", base_digest="ab" * 32,
                        base_model="runs/lift/best")
    saved = json.loads((tmp_path / "adapters" / "scene" / "adapter_config.json").read_text())
    assert saved["base_model_name_or_path"] == "runs/lift/best"  # save_peft's, today null without base_model

    repo = adapter_repo(file, tmp_path / "repo", base="user/lift", base_digest="ab" * 32)
    assert (repo / "scene.safetensors").read_bytes() == file.read_bytes()
    pushed = json.loads((repo / "adapter_config.json").read_text())
    same = {**saved, "base_model_name_or_path": "user/lift", "target_modules": sorted(saved["target_modules"])}
    assert {**pushed, "target_modules": sorted(pushed["target_modules"])} == same  # the manager's settings, from the file
    assert load_file(repo / "adapter_model.safetensors").keys() == load_file(
        tmp_path / "adapters" / "scene" / "adapter_model.safetensors").keys()
    assert torch.equal(_out(PeftModel.from_pretrained(backbone_factory(), repo).eval(), x), adapted)  # atol 0
    card = ModelCard.load(repo / "README.md")
    assert (card.data.base_model, card.data.base_policy_sha256) == ("user/lift", "ab" * 32)
    assert "base policy: user/lift; its weights' sha256 " + "ab" * 32 in card.text


def test_an_adapter_repository_is_only_made_from_a_checked_file_of_its_base(tiny_qwen3, tmp_path):
    from worldagen_rl.models.adapters import adapter_repo

    manager = AdapterManager(tiny_qwen3(), rank=2)
    manager.add("s", seed=0)
    file = manager.save("s", tmp_path / "s.safetensors", peft=False, base_digest="ab" * 32)
    with pytest.raises(AdapterError, match="made on the policy with weights sha256 abababababab, not user/other"):
        adapter_repo(file, tmp_path / "repo", base="user/other", base_digest="cd" * 32)
    data = bytearray(file.read_bytes())
    data[-1] ^= 1
    file.write_bytes(bytes(data))
    with pytest.raises(AdapterError, match="do not match their SHA-256"):
        adapter_repo(file, tmp_path / "repo2", base="user/lift", base_digest="ab" * 32)
