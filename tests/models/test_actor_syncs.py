"""Acting and training do not read tensors back to the host step after step (issue 25).

On a GPU every ``.item()``, ``.cpu()``, ``.numpy()``, ``.tolist()`` or
``bool(tensor)`` waits for the device. The CPU cannot see such waits, so these
tests count the calls themselves: the actor makes exactly two per call (its
cache digests, :meth:`WorldAgenActor._digests`, and one verdict on whether an
input or the chunk is not finite), the loss and its backward none.
"""

import collections
import contextlib

import pytest
import torch
from _models_util import small_config
from test_actor import _Episodes

from worldagen_rl.models import WorldAgen
from worldagen_rl.objectives import WorldAgenLoss

_READS = ("item", "cpu", "numpy", "tolist", "nonzero", "__bool__", "__int__", "__float__", "__index__")


@contextlib.contextmanager
def host_reads(monkeypatch):
    """Counts, by method name, the tensor methods that read a value back to the host."""
    counts = collections.Counter()
    with monkeypatch.context() as patch:
        for name in _READS:
            original = getattr(torch.Tensor, name)

            def counted(self, *args, _name=name, _original=original, **kwargs):
                counts[_name] += 1
                return _original(self, *args, **kwargs)

            patch.setattr(torch.Tensor, name, counted)
        yield counts


@pytest.mark.parametrize("world_step", [False, True])
def test_the_actor_reads_one_tensor_back_per_call(monkeypatch, world_step):
    torch.manual_seed(0)
    model = WorldAgen(small_config(units=3)).eval()
    actor = model.actor(world_step=world_step)
    eps = _Episodes(model, rows=2)
    calls = 6  # the context grows (cached), then slides (full forward)
    per_call = []
    for step in range(calls):
        for r in range(2):
            if r == 1 and step == 2:
                eps.reset(r)  # rows at different unit counts: two groups in one call
            eps.new_unit(r)
        td = eps.view()
        with host_reads(monkeypatch) as counts:
            chunk = actor(td)["vla_action", "chunk"]
        per_call.append(dict(counts))
        for r in range(2):
            eps.executed(r, chunk[r])
    assert actor.stats["cached"] > 0 and actor.stats["uncached"] > 0  # both paths ran
    # two reads a call: the cache keys, then whether an input or the chunk is not finite
    assert per_call == [{"tolist": 2}] * calls


def test_the_training_step_reads_nothing_back(monkeypatch):
    torch.manual_seed(0)
    model = WorldAgen(small_config(units=3)).train()
    loss_fn = WorldAgenLoss(model)
    batch = model.dummy_input(batch=2)
    batch["unit", "action_is_pad"][0, 0, 2:] = True
    batch["unit", "is_first"][1, 1] = True
    # AdamW reads its step counts with .item(), but keeps them on the host (unless capturable,
    # which the CPU lacks): the optimiser's step is left out of the count
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(2):
        with host_reads(monkeypatch) as counts:
            losses = loss_fn(batch)
            total = sum(v for k, v in losses.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        assert dict(counts) == {}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA's sync debug mode needs a GPU")
def test_on_a_gpu_each_call_waits_for_the_device_once():
    import warnings

    torch.manual_seed(0)
    model = WorldAgen(small_config(units=3)).cuda().eval()
    actor = model.actor()
    eps = _Episodes(model, rows=2)
    views = []
    for _ in range(4):  # a first pass: the index tensors of each shape go to the device once
        for r in range(2):
            eps.new_unit(r)
        views.append(eps.view().cuda())
        chunk = actor(views[-1].clone())["vla_action", "chunk"].cpu()
        for r in range(2):
            eps.executed(r, chunk[r])
    actor.reset()  # the entries go, the device copies stay: the same calls again, counted
    counts = []
    for td in views:
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                actor(td.clone())
        finally:
            torch.cuda.set_sync_debug_mode("default")
        counts.append(sum("synchroniz" in str(w.message) for w in caught))
    assert counts == [2] * len(views), counts  # the cache keys, the finiteness verdict
