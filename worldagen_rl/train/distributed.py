"""Pretraining over several processes (``torchrun``): DDP replicas, or FSDP for a model too large to replicate.

``train.distributed=ddp`` (the default) wraps the loss in
``DistributedDataParallel``: every process holds the whole model and optimiser.
``train.distributed=fsdp`` shards them with PyTorch's ``fully_shard`` (FSDP2):
each decoder block of the backbone is one unit, the rest of the model the
root, so a process holds ``1 / world`` of the parameters, gradients and AdamW
moments and gathers one block at a time. Checkpoints stay the single-process
files: the full state dicts are gathered to every process (a collective) and
rank 0 writes them, so an FSDP run's checkpoint evaluates, adapts and resumes
like any other (and resumes under FSDP from its full optimiser state).

Examples:
    >>> init_distributed()  # one process, no torchrun: nothing to set up
    (0, 1)
"""

from __future__ import annotations

import os

import torch
from torch import nn

STRATEGIES = ("ddp", "fsdp")


def init_distributed() -> tuple[int, int]:
    """``(rank, world size)``; joins the process group when torchrun started several processes."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = torch.distributed.get_rank() if world > 1 else 0
    return rank, world


def shard_model(model: nn.Module, device: torch.device) -> nn.Module:
    """Shard ``model`` in place with ``fully_shard``: each backbone block, then the whole model as the root.

    Every rank starts from rank 0's weights (broadcast first, as DDP does).
    """
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard

    mesh = init_device_mesh(device.type, (torch.distributed.get_world_size(),))
    # each rank built its model from its own seed; as DDP does, start every rank from rank 0's weights
    with torch.no_grad():
        for tensor in model.state_dict().values():
            torch.distributed.broadcast(tensor, src=0)
    for block in model.backbone.blocks:
        fully_shard(block, mesh=mesh)
    fully_shard(model, mesh=mesh)
    return model


def full_state(model: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[dict, dict]:
    """The whole model's and optimiser's state dicts, gathered on every process (call it on every rank).

    The optimiser's is keyed by parameter name (``get_optimizer_state_dict``), which
    :func:`load_full_state` reads back into a sharded model.
    """
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    return get_model_state_dict(model, options=options), get_optimizer_state_dict(model, optimizer, options=options)


def load_full_state(model: nn.Module, optimizer: torch.optim.Optimizer | None, model_state: dict,
                    optimizer_state: dict | None) -> None:
    """Load full state dicts (from :func:`full_state`, via a checkpoint) into a sharded model and its optimiser."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict, set_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True)
    set_model_state_dict(model, model_state, options=options)
    if optimizer is not None and optimizer_state is not None:
        set_optimizer_state_dict(model, optimizer, optimizer_state, options=options)


def optimizer_state_by_name(state: dict, names: list[str]) -> dict:
    """A ``torch.optim`` state dict keyed by parameter index, keyed instead by ``names`` (in parameter order).

    The two layouts let a single-process or DDP checkpoint resume under FSDP and back
    (:func:`optimizer_state_by_index` is the inverse).

    Examples:
        >>> p = nn.Parameter(torch.ones(2))
        >>> opt = torch.optim.AdamW([p])
        >>> p.sum().backward(); opt.step()
        >>> named = optimizer_state_by_name(opt.state_dict(), ["w"])
        >>> list(named["state"]), named["param_groups"][0]["params"]
        (['w'], ['w'])
        >>> optimizer_state_by_index(named, ["w"])["param_groups"][0]["params"]
        [0]
    """
    if all(isinstance(k, str) for k in state["state"]) and all(
        isinstance(i, str) for g in state["param_groups"] for i in g["params"]
    ):
        return state
    return {
        "state": {names[int(i)]: v for i, v in state["state"].items()},
        "param_groups": [{**g, "params": [names[int(i)] for i in g["params"]]} for g in state["param_groups"]],
    }


def optimizer_state_by_index(state: dict, names: list[str]) -> dict:
    """The inverse of :func:`optimizer_state_by_name`: keys back to parameter indices."""
    if all(isinstance(i, int) for g in state["param_groups"] for i in g["params"]):
        return state
    index = {n: i for i, n in enumerate(names)}
    return {
        "state": {index[n]: v for n, v in state["state"].items()},
        "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in state["param_groups"]],
    }


def all_finite(total: torch.Tensor, world: int) -> bool:
    """Whether ``total`` is finite on every rank (one all-reduce when ``world > 1``).

    Every rank then takes the same decision to step or to skip: a rank that
    skipped alone would leave the others waiting in the gradient all-reduce.

    Examples:
        >>> all_finite(torch.tensor(1.0), 1), all_finite(torch.tensor(float("nan")), 1)
        (True, False)
    """
    bad = torch.tensor(0.0 if bool(torch.isfinite(total)) else 1.0, device=total.device)
    if world > 1:
        torch.distributed.all_reduce(bad, op=torch.distributed.ReduceOp.MAX)
    return bool(bad.item() == 0)


def gather_rng_states(world: int) -> list | None:
    """Every rank's python, numpy and torch RNG states, on every rank (a collective); ``None`` alone.

    Saved in the checkpoint, so that a resumed run's rank ``r`` draws on as the
    uninterrupted run's rank ``r`` would.
    """
    if world == 1:
        return None
    from worldagen_rl.train.checkpoint import rng_state

    states: list = [None] * world
    torch.distributed.all_gather_object(states, rng_state())
    return states


def local_value(t: torch.Tensor) -> torch.Tensor:
    """A plain tensor from what ``clip_grad_norm_`` returns (a DTensor when the parameters are sharded)."""
    return t.full_tensor() if hasattr(t, "full_tensor") else t


__all__ = [
    "STRATEGIES",
    "all_finite",
    "full_state",
    "gather_rng_states",
    "init_distributed",
    "load_full_state",
    "local_value",
    "optimizer_state_by_index",
    "optimizer_state_by_name",
    "shard_model",
]
