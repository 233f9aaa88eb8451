"""Text encoders: list[str] -> [len, E]."""

import pytest
import torch

from worldagen_rl.keys import NO_LANGUAGE
from worldagen_rl.models.text import CLIPTextEncoder, LearnedTextEncoder, MiniLMTextEncoder, make_text_encoder, minilm_path


def test_learned_vocabulary_one_hot():
    enc = LearnedTextEncoder(["lift", "stack", "lift"])
    out = enc(["stack", NO_LANGUAGE, "fly", "lift"])
    assert out.shape == (4, enc.dim) and enc.dim == 4
    assert out.sum(-1).tolist() == [1.0] * 4
    assert out.argmax(-1).tolist() == [3, 1, 0, 2]
    with pytest.raises(TypeError, match="list of strings"):
        enc("lift")


def test_minilm_offline():
    path = minilm_path()
    assert (path / "model.safetensors").exists()
    enc = MiniLMTextEncoder()
    out = enc(["lift the red cube", "lift the red cube", "open the door"])
    assert out.shape == (3, 384) == (3, enc.dim)
    assert torch.allclose(out.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert torch.equal(out[0], out[1]) and not torch.allclose(out[0], out[2])
    assert not any(p.requires_grad for p in enc.model.parameters())


def _tiny_clip(path):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, PreTrainedTokenizerFast

    words = ["<pad>", "<unk>", "<s>", "</s>", "lift", "the", "cube", "open", "door"]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>",
                                   bos_token="<s>", eos_token="</s>")
    cfg = CLIPTextConfig(vocab_size=len(words), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=16, projection_dim=24,
                         pad_token_id=0, bos_token_id=2, eos_token_id=3)
    torch.manual_seed(0)
    CLIPTextModelWithProjection(cfg).save_pretrained(path)
    fast.save_pretrained(path)


def test_clip_text_tower_from_a_local_folder(tmp_path):
    _tiny_clip(tmp_path / "clip")
    enc = make_text_encoder("clip", path=tmp_path / "clip")
    assert isinstance(enc, CLIPTextEncoder)
    out = enc(["lift the cube", "open the door"])
    assert out.shape == (2, 24) == (2, enc.dim)
    assert not torch.allclose(out[0], out[1])
    with pytest.raises(FileNotFoundError, match="config.json"):
        CLIPTextEncoder(tmp_path / "nowhere")


def _drop(folder, key):
    from safetensors.torch import load_file, save_file

    state = load_file(str(folder / "model.safetensors"))
    state.pop(key)
    save_file(state, str(folder / "model.safetensors"), metadata={"format": "pt"})


def test_a_clip_folder_missing_a_tensor_is_refused_naming_it(tmp_path):
    from worldagen_rl.errors import CheckpointError

    _tiny_clip(tmp_path / "clip")
    _drop(tmp_path / "clip", "text_model.final_layer_norm.weight")
    with pytest.raises(CheckpointError, match=r"clip: does not match CLIPTextModelWithProjection: "
                                              r"1 missing \(text_model.final_layer_norm.weight\)$"):
        CLIPTextEncoder(tmp_path / "clip")


def test_a_whole_clip_folder_gives_its_text_tower(tmp_path):
    # the usual download (openai/clip-vit-base-patch32) is the whole CLIP model: its image tower is left out
    from transformers import CLIPConfig, CLIPModel

    _tiny_clip(tmp_path / "clip")  # the tokenizer
    text = dict(vocab_size=9, hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                max_position_embeddings=16, pad_token_id=0, bos_token_id=2, eos_token_id=3)
    vision = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=8,
                  patch_size=4)
    CLIPModel(CLIPConfig(text_config=text, vision_config=vision)).save_pretrained(tmp_path / "clip")
    enc = CLIPTextEncoder(tmp_path / "clip")
    assert enc(["lift the cube"]).shape == (1, enc.dim)


def test_a_minilm_folder_missing_a_tensor_is_refused_naming_it(tmp_path):
    from transformers import BertConfig, BertModel

    from worldagen_rl.errors import CheckpointError

    BertModel(BertConfig(vocab_size=8, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=32, max_position_embeddings=8)).save_pretrained(tmp_path / "bert")
    _drop(tmp_path / "bert", "pooler.dense.bias")
    with pytest.raises(CheckpointError, match=r"1 missing \(pooler.dense.bias\)"):
        MiniLMTextEncoder(tmp_path / "bert")


def test_make_text_encoder_errors():
    with pytest.raises(ValueError, match="vocabulary"):
        make_text_encoder("learned")
    with pytest.raises(ValueError, match="unknown text encoder"):
        make_text_encoder("bert")
