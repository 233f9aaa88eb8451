"""The acting policy: VLA wrapper contract, two-step inference, the key/value cache."""

import pytest
import torch
from _models_util import small_config
from tensordict import TensorDict
from torchrl.modules.vla import VLAWrapperBase

from worldagen_rl.keys import unit_key
from worldagen_rl.models import WorldAgen, tiny


class _Episodes:
    """A stand-in for UnitHistory: per row, the last N units, pads first, current action zero."""

    def __init__(self, model, rows, seed=0):
        self.cfg = model.config
        self.g = torch.Generator().manual_seed(seed)
        self.units = [[] for _ in range(rows)]

    def new_unit(self, row):
        c = self.cfg
        unit = {
            "obs": {cam: torch.randint(0, 256, (c.n, 3, c.image_size, c.image_size), generator=self.g, dtype=torch.uint8)
                    for cam in c.cameras},
            "state": torch.randn(c.n, c.state_dim, generator=self.g),
            "instr": torch.randn(c.instruction_dim, generator=self.g) if not self.units[row] else self.units[row][0]["instr"],
            "action": torch.zeros(c.m, c.action_dim),
            "pad": torch.zeros(c.m, dtype=torch.bool),
            "first": not self.units[row],
        }
        self.units[row].append(unit)

    def reset(self, row):
        self.units[row] = []

    def executed(self, row, chunk):
        unit = self.units[row][-1]
        unit["action"] = chunk.clone()
        if unit["first"]:
            unit["action"][self.cfg.n :] = 0
            unit["pad"][self.cfg.n :] = True

    def view(self, rows=None):
        c, slots = self.cfg, self.cfg.units
        rows = range(len(self.units)) if rows is None else rows
        data = {k: [] for k in ("state", "action", "action_is_pad", "instruction_embedding", "is_first", "is_pad")}
        data.update({cam: [] for cam in c.cameras})
        for r in rows:
            last = self.units[r][-slots:]
            blank = [None] * (slots - len(last))
            for u in blank + last:
                for cam in c.cameras:
                    data[cam].append(torch.zeros(c.n, 3, c.image_size, c.image_size, dtype=torch.uint8) if u is None else u["obs"][cam])
                data["state"].append(torch.zeros(c.n, c.state_dim) if u is None else u["state"])
                data["action"].append(torch.zeros(c.m, c.action_dim) if u is None else u["action"])
                data["action_is_pad"].append(torch.ones(c.m, dtype=torch.bool) if u is None else u["pad"])
                data["instruction_embedding"].append(torch.zeros(c.instruction_dim) if u is None else u["instr"])
                data["is_first"].append(torch.tensor(False if u is None else u["first"]))
                data["is_pad"].append(torch.tensor(u is None))
            self.units[r][-1]["action"] = torch.zeros(c.m, c.action_dim)
        b = len(list(rows))
        stack = {k: torch.stack(v).reshape(b, slots, *v[0].shape) for k, v in data.items()}
        obs = {cam: stack.pop(cam) for cam in c.cameras}
        obs["state"] = stack.pop("state")
        return TensorDict({"unit": TensorDict({"observation": obs, **stack}, batch_size=[b, slots])}, batch_size=[b])


def test_actor_is_a_vla_wrapper(model):
    actor = model.actor()
    assert isinstance(actor, VLAWrapperBase)
    assert actor.out_keys == [("vla_action", "chunk")]
    assert unit_key("observation", "image") in actor.in_keys


def test_chunk_gripper_is_binary_and_arm_bounded(model):
    eps = _Episodes(model, 2)
    for r in range(2):
        eps.new_unit(r)
    chunk = model.actor()(eps.view())["vla_action", "chunk"]
    assert chunk.shape == (2, model.config.m, model.config.action_dim)
    assert set(chunk[..., -1].unique().tolist()) <= {-1.0, 1.0}
    assert chunk[..., :-1].abs().max() <= 1


@pytest.mark.parametrize("backbone", ["qwen3", "gpt2"])
def test_cached_and_uncached_agree_while_the_context_grows_and_slides(backbone):
    torch.manual_seed(0)
    model = WorldAgen(small_config(backbone=backbone, units=4)).eval()
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    eps = _Episodes(model, rows=3)
    worst = 0.0
    for step in range(7):
        for r in range(3):
            if r == 2 and step == 2:
                eps.reset(r)  # this env resets on its own: rows at different unit counts
            eps.new_unit(r)
        td = eps.view()
        a = cached(td.clone())["vla_action", "chunk"]
        b = uncached(td.clone())["vla_action", "chunk"]
        worst = max(worst, (a - b).abs().max().item())
        for r in range(3):
            eps.executed(r, b[r])
    assert worst < 1e-5
    # units 1..3 of rows 0-1 and 1..3 of row 2 came from the cache; full contexts slide
    assert cached.stats["cached"] >= 8
    assert cached.stats["uncached"] >= 3


def _play(actors, model, steps=7, rows=2):
    """Per step, each actor's chunks on the same histories (the first actor's chunks are executed)."""
    eps = _Episodes(model, rows=rows)
    out = []
    for _ in range(steps):
        for r in range(rows):
            eps.new_unit(r)
        td = eps.view()
        chunks = [a(td.clone())["vla_action", "chunk"] for a in actors]
        out.append(chunks)
        for r in range(rows):
            eps.executed(r, chunks[0][r])
    return out


def test_an_approximate_slide_is_exact_with_one_layer_and_serves_slid_contexts_from_the_cache():
    # one layer: a token's key is its own embedding at its position, so dropping a unit and
    # rotating the kept keys back one unit is the full recompute, up to rounding
    torch.manual_seed(0)
    model = WorldAgen(small_config(depth=1, units=3)).eval()
    exact, slid = model.actor(), model.actor(approximate_slide=True)
    steps = _play([exact, slid], model)
    assert max((a - b).abs().max().item() for a, b in steps) < 1e-5
    # 2 rows x 7 units; the context is full from the fourth on: the exact cache recomputes it, the sliding one does not
    assert exact.stats == {"cached": 2 * 3, "uncached": 2 * 4} and slid.stats == {"cached": 2 * 7, "uncached": 0}


def test_an_approximate_slide_equals_the_exact_cache_until_the_context_slides():
    torch.manual_seed(0)
    model = WorldAgen(small_config(depth=2, units=3)).eval()
    exact, slid = model.actor(), model.actor(approximate_slide=True)
    steps = _play([exact, slid], model)
    assert max((a - b).abs().max().item() for a, b in steps[:3]) == 0  # the same cached path, bit for bit
    assert slid.stats == {"cached": 2 * 7, "uncached": 0}
    assert max((a - b).abs().max().item() for a, b in steps[3:]) > 0  # above the first layer the slide is approximate


@pytest.mark.parametrize("kwargs", [{"cache": False}, {"backbone": "gpt2"}])
def test_an_approximate_slide_needs_the_cache_and_rotary_positions(kwargs):
    model = WorldAgen(small_config(depth=1, backbone=kwargs.get("backbone", "qwen3"))).eval()
    with pytest.raises(ValueError, match="approximate_slide=True needs cache=True and a qwen3 backbone"):
        model.actor(approximate_slide=True, cache=kwargs.get("cache", True))


def test_cache_serves_rows_filtered_by_the_executor(model):
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    eps = _Episodes(model, rows=3, seed=1)
    for r in range(3):
        eps.new_unit(r)
    out = cached(eps.view())["vla_action", "chunk"]
    for r in range(3):
        eps.executed(r, out[r])
    eps.new_unit(1)  # only env 1 re-plans
    td = eps.view(rows=[1])
    a = cached(td.clone())["vla_action", "chunk"]
    b = uncached(td.clone())["vla_action", "chunk"]
    assert torch.allclose(a, b, atol=1e-5)
    assert cached.stats == {"cached": 4, "uncached": 0}


def test_the_cache_fills_the_actions_the_history_says_were_executed(model):
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    eps = _Episodes(model, rows=1, seed=2)
    for step in range(3):
        eps.new_unit(0)
        td = eps.view()
        a = cached(td.clone())["vla_action", "chunk"]
        assert torch.allclose(a, uncached(td.clone())["vla_action", "chunk"], atol=1e-5)
        eps.executed(0, a[0] * 0.5)  # not what was planned (e.g. clipped on the way to the env)
    assert cached.stats == {"cached": 3, "uncached": 0}


def test_a_changed_older_action_is_a_cache_miss(model):
    # the entry holds the keys of every earlier unit's actions: if the history says other
    # actions were executed, the cache must not serve the stale keys
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    eps = _Episodes(model, rows=1, seed=4)
    for step in range(3):
        eps.new_unit(0)
        td = eps.view()
        if step == 2:
            td["unit", "action"][0, 0, 0] += 0.5  # unit 0's first executed action, two units back
        a = cached(td.clone())["vla_action", "chunk"]
        b = uncached(td.clone())["vla_action", "chunk"]
        assert torch.allclose(a, b, atol=1e-5)
        eps.executed(0, b[0])
    assert cached.stats == {"cached": 2, "uncached": 1}


def test_a_padded_slot_inside_the_history_is_served_exactly():
    # a history [u0, u1, pad, u2]: u0 and u1 are cached, but the actions to fill are not next to u2
    torch.manual_seed(0)
    model = WorldAgen(small_config(units=4)).eval()
    cached, uncached = model.actor(cache=True), model.actor(cache=False)
    eps = _Episodes(model, rows=1, seed=5)
    for step in range(3):
        eps.new_unit(0)
        td = eps.view()
        if step == 2:  # slots [pad, u0, u1, u2] -> [u0, u1, pad, u2]
            unit = td["unit"].clone()
            unit[:, 0:2] = td["unit"][:, 1:3]
            unit[:, 2] = td["unit"][:, 0]
            td["unit"] = unit
        a = cached(td.clone())["vla_action", "chunk"]
        b = uncached(td.clone())["vla_action", "chunk"]
        assert torch.allclose(a, b, atol=1e-5)
        eps.executed(0, b[0])
    assert cached.stats == {"cached": 2, "uncached": 1}


def test_world_step_matches_the_full_forward_with_predicted_actions(model):
    eps = _Episodes(model, rows=2, seed=3)
    actors = [model.actor(world_step=True, cache=True), model.actor(world_step=True, cache=False)]
    for step in range(2):
        for r in range(2):
            eps.new_unit(r)
        td = eps.view()
        outs = [a(td.clone()) for a in actors]
        chunk = outs[1]["vla_action", "chunk"]
        full = td.clone()
        full["unit", "action"][:, -1] = chunk
        if step == 0:
            full["unit", "action"][:, -1, model.config.n :] = 0
            full["unit", "action_is_pad"][:, -1, model.config.n :] = True
        ref = model(full)
        for cam in model.config.cameras:
            for out in outs:
                assert torch.allclose(out["world", "pred", cam], ref["unit", "pred", cam][:, -1], atol=1e-5)
        err = outs[0]["world", "error"]
        assert err.shape == (2,) and (err.isnan().all() if step == 0 else err.isfinite().all())
        for r in range(2):
            eps.executed(r, chunk[r])


def test_world_step_needs_a_world_model():
    model = WorldAgen(small_config(world_model=False))
    with pytest.raises(ValueError, match="world_step"):
        model.actor(world_step=True)


def test_world_predictions_of_ended_episodes_are_dropped():
    # each call is a new one-unit episode whose prediction is never read: the soak's slow growth
    model = WorldAgen(tiny(depth=1)).eval()
    actor = model.actor(world_step=True)
    for seed in range(4 * model.config.m):
        td = model.dummy_input(batch=1, units=1, seed=seed)
        td["unit", "is_first"][:] = True
        actor(td)
    assert 1 <= len(actor._world) <= model.config.m + 1


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_non_finite_state_is_refused_not_acted_on(model, value):
    eps = _Episodes(model, 3)
    for r in range(3):
        eps.new_unit(r)
    td = eps.view()
    td["unit", "observation", "state"][1, -1, 0, 2] = value
    with pytest.raises(ValueError, match=r"^WorldAgenActor: input \('unit', 'observation', 'state'\) is not finite "
                                         r"in rows \[1\] \(a broken sensor or simulator\?\); refusing to act on it$"):
        model.actor()(td)


def test_a_non_finite_chunk_is_refused(model):
    eps = _Episodes(model, 1)
    eps.new_unit(0)
    actor = model.actor()
    with torch.no_grad():
        model.action_head.arm.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match=r"the chunk of rows \[0\] is not finite"):
        actor(eps.view())
