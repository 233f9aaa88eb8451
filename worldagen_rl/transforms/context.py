"""Which actions the context's A slots read in training: the executed ones or the labels.

A collected demonstration keeps two actions per step: the expert's clean
label (``"action"``, the target) and what the env executed
(``"executed_action"``: the label plus noise, or a steered miss). The frames
follow the executed actions, and so does the context when the policy acts
(its unit history holds what it executed), so by default the A slots of
training's context read those; the targets stay the labels.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from worldagen_rl.keys import ACTION_KEY, EXECUTED_ACTION_KEY

__all__ = ["ContextActions"]

SOURCES = ("executed", "labels")


class ContextActions(Transform):
    """Sets what the units' A slots will read: ``"executed_action"`` present, or absent.

    :func:`~worldagen_rl.transforms.units.gather_units` cuts
    ``("unit", "executed_action")`` wherever the steps have
    ``"executed_action"``, and the model's A slots read it instead of
    ``("unit", "action")``. This transform makes that uniform over a batch:

    * ``source="executed"``: windows without executed actions (a store
      collected before they were kept, a converted dataset whose actions were
      executed as recorded) get their labels copied there, so that windows
      from several stores concatenate;
    * ``source="labels"``: the executed actions are dropped, so the A slots
      read the labels (the behaviour of stores that never had them).

    Place it first on step windows (before the action scaling, which scales
    both keys alike). On an env it passes everything through: there the
    actions are the executed ones already. The inverse is the identity, so
    ``ReplayBuffer.extend`` stores what it is given.

    Args:
        source (str, optional): ``"executed"`` or ``"labels"``. Defaults to ``"executed"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> window = TensorDict(action=torch.zeros(1, 4, 7), batch_size=[1, 4])
        >>> ContextActions()(window.clone())["executed_action"].shape
        torch.Size([1, 4, 7])
        >>> window["executed_action"] = torch.ones(1, 4, 7)
        >>> "executed_action" in ContextActions("labels")(window.clone()).keys()
        False
    """

    def __init__(self, source: str = "executed") -> None:
        if source not in SOURCES:
            raise ValueError(f"ContextActions: source must be one of {list(SOURCES)}, got {source!r}")
        # no keys: on an env (steps, resets) and in the inverse, Transform's defaults pass everything through
        super().__init__(in_keys=[], out_keys=[])
        self.source = source

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.source == "labels":
            return tensordict.exclude(EXECUTED_ACTION_KEY)
        if EXECUTED_ACTION_KEY not in tensordict.keys():
            action = tensordict.get(ACTION_KEY, None)
            if action is None:
                raise KeyError(f"ContextActions: the windows lack {ACTION_KEY!r}: {list(tensordict.keys())}")
            tensordict.set(EXECUTED_ACTION_KEY, action.clone())
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(source={self.source!r})"
