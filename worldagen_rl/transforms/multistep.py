"""The acting clock: unit 0 executes n actions, every later unit m, open loop over each chunk.

TorchRL's :class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper`
executes an action chunk one env step at a time and re-plans on ``"is_init"``
or after a fixed number of steps. WorldAgen's first chunk (unit 0) is
shorter than the others (``n`` actions, padded to ``m``), so
:class:`UnitChunkExecutor` re-plans after ``n`` steps for the first chunk of
an episode and after ``m`` for every later one. The env clock is unchanged:
one action per env step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from worldagen_rl.transforms.units import check_unit_sizes

__all__ = ["UnitChunkExecutor"]


def _replace_last(key: NestedKey, new: str) -> NestedKey:
    return new if isinstance(key, str) else (*key[:-1], new)


class UnitChunkExecutor(MultiStepActorWrapper):
    """Executes the actor's ``m``-step chunks on WorldAgen's unit clock.

    The wrapped actor writes a chunk ``[*B, m, A]`` (by default under
    ``("vla_action", "chunk")``). It is queried when an episode starts
    (``"is_init"``, from :class:`~torchrl.envs.transforms.InitTracker`), then
    after ``n`` executed actions (the end of unit 0), then every ``m``; in
    between, the cached chunk is replayed one action per step. Each env of a
    batch keeps its own clock. The index of the chunk being executed (0 for
    unit 0) is kept under ``"chunk_index"`` beside ``"counter"``.

    Args:
        actor (TensorDictModuleBase): the policy writing the chunk.
        n (int): observation chunk length, the length of unit 0's chunk.
        m (int): action chunk length, the actor's chunk length.

    Keyword Args:
        action_keys, chunk_keys, init_key: as in
            :class:`~torchrl.modules.tensordict_module.actors.MultiStepActorWrapper`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> def plan(step):  # a chunk whose entries say when they were planned
        ...     return step.float().unsqueeze(-2).expand(*step.shape[:-1], 3, 1).clone()
        >>> actor = TensorDictModule(plan, in_keys=["step"], out_keys=[("vla_action", "chunk")])
        >>> policy = UnitChunkExecutor(actor, n=1, m=3)
        >>> td = TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, batch_size=[1])
        >>> planned_at = []
        >>> for t in range(7):
        ...     td["step"] = torch.tensor([[t]])
        ...     td = policy(td)
        ...     planned_at.append(int(td["action"]))
        ...     td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        >>> planned_at  # re-planned at steps 0, 1, 4 (unit boundaries), 7, ...
        [0, 1, 1, 1, 4, 4, 4]
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        n: int,
        m: int,
        *,
        action_keys: list[NestedKey] | None = None,
        chunk_keys: list[NestedKey] | None = None,
        init_key: NestedKey | None = None,
    ) -> None:
        check_unit_sizes(n, m)
        super().__init__(
            actor,
            n_steps=m,
            action_keys=action_keys,
            chunk_keys=chunk_keys,
            init_key=init_key,
        )
        self.n, self.m = int(n), int(m)

    @property
    def chunk_index_key(self) -> NestedKey:
        """Where the index of the chunk being executed is kept (0 for unit 0)."""
        return _replace_last(self.init_key, "chunk_index")

    @property
    def out_keys(self):
        return [*super().out_keys, self.chunk_index_key]

    def _init(self, tensordict: TensorDictBase) -> None:
        is_init = tensordict.get(self.init_key, default=None)
        if is_init is None:
            raise KeyError(
                f"UnitChunkExecutor: no {self.init_key!r} entry; add torchrl's InitTracker to the env."
            )
        counter = tensordict.get(self.counter_key, None)
        chunk_index = tensordict.get(self.chunk_index_key, None)
        if counter is None or chunk_index is None:
            if not is_init.all():
                raise self._NO_INIT_ERR
            counter = torch.zeros_like(is_init, dtype=torch.int32)
            chunk_index = torch.zeros_like(is_init, dtype=torch.long)
        length = torch.where(chunk_index == 0, self.n, self.m)
        finished = counter >= length
        replan = is_init | finished
        chunk_index = torch.where(is_init, torch.zeros_like(chunk_index), chunk_index + finished.long())
        # the parent re-queries the actor where the init entry is True: hand it the replan mask
        proxy = tensordict.clone(False)
        proxy.set(self.init_key, replan)
        proxy.set(self.counter_key, counter)
        super()._init(proxy)
        tensordict.update(proxy.exclude(self.init_key))
        tensordict.set(self.chunk_index_key, chunk_index)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.n}, m={self.m}, actor={self.actor})"
