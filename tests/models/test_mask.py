"""The mixed unidirectional mask: its rules on the matrix, then by perturbation on the full model."""

import pytest
import torch

from worldagen_rl.models import Token, UnitLayout, WorldAgen, attention_mask, batch_mask
from worldagen_rl.keys import unit_key

from _models_util import small_config

LAYOUT = UnitLayout(n=2, m=3, obs_tokens=2)
UNITS = 3


def _index(layout, units):
    types = torch.tensor([int(t) for t in layout.types()] * units)
    unit = torch.arange(units).repeat_interleave(layout.size)
    return types, unit


def _reach(mask, layers):
    """Which keys can influence which queries through ``layers`` attention layers."""
    r = mask.clone()
    for _ in range(layers - 1):
        r = (r.float() @ mask.float() > 0) | r
    return r


@pytest.mark.parametrize("mode", ["strict", "reference"])
def test_mask_rules_on_the_matrix(mode):
    mask = attention_mask(LAYOUT, UNITS, mode)
    types, unit = _index(LAYOUT, UNITS)
    tq, tk, uq, uk = types[:, None], types[None, :], unit[:, None], unit[None, :]
    eye = torch.eye(len(types), dtype=torch.bool)
    assert not (mask & (uk > uq)).any(), "a token reads a later unit"
    placeholder_key = (tk == Token.OP) | (tk == Token.AP)
    assert not (mask & placeholder_key & ~eye).any(), "a placeholder is read by another token"
    local = (uq == uk) & (tk == Token.A)
    for reader in (Token.G, Token.S, Token.O, Token.AP):
        assert not (mask & local & (tq == reader)).any(), f"{reader.name} reads its unit's A_i"
    obs = (tk == Token.O) | (tk == Token.S)
    assert not (mask & (tq == Token.G) & obs).any(), "the instruction reads observations"
    assert not (mask & (tk == Token.G) & ((tq == Token.O) | (tq == Token.S))).any()
    # what the heads need: A_p reads G, S, O of its unit; O_p reads S, O, A_i of its unit
    same = uq == uk
    for key in (Token.G, Token.S, Token.O):
        assert (mask & same & (tq == Token.AP) & (tk == key)).any(dim=1)[types == Token.AP].all()
    for key in (Token.S, Token.O, Token.A):
        assert (mask & same & (tq == Token.OP) & (tk == key)).any(dim=1)[types == Token.OP].all()
    assert (mask & (uk < uq) & (tq == Token.AP) & (tk == Token.A)).any(), "A_p must read the history's actions"
    # global rule through any number of layers
    reach = _reach(mask, layers=4)
    op_reads_g = (reach & (tq == Token.OP) & (tk == Token.G)).any()
    assert bool(op_reads_g) == (mode == "reference")
    ap_reads_own_a = (reach & same & (tq == Token.AP) & (tk == Token.A)).any()
    assert not ap_reads_own_a


def test_batch_mask_padding_and_episode_start():
    size = LAYOUT.size
    is_pad = torch.tensor([[True, False, False]])
    is_first = torch.tensor([[False, False, True]])
    action_is_pad = torch.zeros(1, UNITS, 3, dtype=torch.bool)
    action_is_pad[0, 1, 2] = True
    mask = batch_mask(LAYOUT, UNITS, is_pad=is_pad, is_first=is_first, action_is_pad=action_is_pad)[0, 0]
    base = attention_mask(LAYOUT, UNITS)
    eye = torch.eye(UNITS * size, dtype=torch.bool)
    assert not (mask[:, :size] & ~eye[:, :size]).any(), "a padded unit is read"
    assert not mask[2 * size :, : 2 * size].any(), "unit 2 reads across its episode start"
    a_pad = size + LAYOUT.slice(Token.A).start + 2
    assert not (mask[:, a_pad] & ~eye[:, a_pad]).any(), "a padded action is read"
    block = slice(size, 2 * size)
    expected = base[block, block].clone()
    expected[:, a_pad - size] = False
    expected |= eye[block, block]
    assert torch.equal(mask[block, block], expected), "padding removed more than the padded keys"
    assert mask.diagonal().all()


def test_layout_counts():
    assert LAYOUT.size == 1 + 2 + 3 + 4 + 4 + 3
    assert UnitLayout(1, 5, 8, world_model=False).counts()[-1] == (Token.AP, 5)
    assert Token.OP not in dict(UnitLayout(1, 5, 8, world_model=False).counts())
    with pytest.raises(ValueError, match="mask mode"):
        attention_mask(LAYOUT, 2, "leaky")


# -- perturbation on the full model, random weights ---------------------------------

def _predict(model, td):
    out = model(td.clone())
    return {k: out.get(k) for k in model.out_keys}


def _world(model):
    return [k for k in model.out_keys if k[-1] in model.config.cameras]


def _equal_units(a, b, units):
    return all(torch.equal(a[k][:, units], b[k][:, units]) for k in a)


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_changing_a_i_leaves_its_actions(backbone):
    torch.manual_seed(0)
    model = WorldAgen(small_config(backbone=backbone)).eval()
    td = model.dummy_input(batch=2)
    base = _predict(model, td)
    td2 = td.clone()
    td2["unit", "action"][:, 1] = torch.rand_like(td2["unit", "action"][:, 1]) * 2 - 1
    new = _predict(model, td2)
    act = [unit_key("pred", "action"), unit_key("pred", "gripper_logit")]
    for k in act:
        assert torch.equal(base[k][:, :2], new[k][:, :2]), f"{k} of units 0-1 moved with A_1"
        assert not torch.equal(base[k][:, 2], new[k][:, 2]), "the next unit must see A_1 (test is live)"
    for k in _world(model):
        assert not torch.equal(base[k][:, 1], new[k][:, 1]), "the world model must read A_1"


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_changing_the_instruction_leaves_every_world_prediction(backbone):
    torch.manual_seed(0)
    model = WorldAgen(small_config(backbone=backbone)).eval()
    td = model.dummy_input(batch=2)
    base = _predict(model, td)
    td2 = td.clone()
    td2["unit", "instruction_embedding"] = torch.randn_like(td2["unit", "instruction_embedding"]) * 3
    new = _predict(model, td2)
    for k in _world(model):
        assert torch.equal(base[k], new[k]), f"{k} depends on the instruction"
    assert not torch.equal(base[unit_key("pred", "action")], new[unit_key("pred", "action")])


def test_reference_mask_leaks_the_instruction_into_the_world_model():
    torch.manual_seed(0)
    model = WorldAgen(small_config(mask="reference")).eval()
    td = model.dummy_input(batch=2)
    base = _predict(model, td)
    td2 = td.clone()
    td2["unit", "instruction_embedding"] = torch.randn_like(td2["unit", "instruction_embedding"]) * 3
    new = _predict(model, td2)
    leaked = [k for k in _world(model) if not torch.equal(base[k], new[k])]
    assert leaked, "under the reference layout the instruction reaches O_p (through A_i)"


@pytest.mark.parametrize("unit", [0, 1])
def test_changing_a_later_unit_leaves_earlier_outputs(model, unit):
    td = model.dummy_input(batch=2)
    base = _predict(model, td)
    td2 = td.clone()
    later = td2["unit"][:, unit + 1 :]
    for key in later.keys(True, True):
        value = later.get(key)
        if value.dtype == torch.uint8:
            later.set(key, torch.randint_like(value, 0, 256))
        elif value.dtype.is_floating_point:
            later.set(key, torch.randn_like(value))
    td2["unit"][:, unit + 1 :] = later
    new = _predict(model, td2)
    assert _equal_units(base, new, slice(0, unit + 1))
    assert not _equal_units(base, new, slice(unit + 1, None))


def test_padded_history_slots_are_not_read(model):
    td = model.dummy_input(batch=2)
    td["unit", "is_pad"] = torch.tensor([[True, False, False], [False, False, False]])
    base = _predict(model, td)
    td2 = td.clone()
    td2["unit", "observation", "image"][:, 0] = 0
    td2["unit", "instruction_embedding"][:, 0] = 5.0
    new = _predict(model, td2)
    for k in base:
        assert torch.equal(base[k][0, 1:], new[k][0, 1:])
        assert not torch.equal(base[k][1, 1:], new[k][1, 1:])
