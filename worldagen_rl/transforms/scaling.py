"""Action scaling and state normalisation from the trajectory store's statistics.

* Actions (DESIGN.md "Action and gripper"): the arm dimensions are mapped
  from the store's min/max to ``[-1, 1]`` (the tanh head's range) with
  TorchRL's :class:`~torchrl.envs.transforms.ActionScaling`; the gripper (the
  last dimension) is left as the env takes it (``+1`` closes, ``-1`` opens).
* States: :class:`StateNormalization`, TorchRL's
  :class:`~torchrl.envs.transforms.ObservationNorm` built from the store's
  mean/std (or min/max), with ``normalize``/``denormalize``.

Statistics come as the store's ``stats`` mapping (``{"action": {"min", "max",
"mean", "std"}, "observation/state": {...}}``), a
:class:`~worldagen_rl.data.store.TrajectoryStore`, or the path of a store.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.envs.transforms import ActionScaling, ObservationNorm

from worldagen_rl.keys import ACTION_KEY, STATE_KEY

__all__ = ["StateNormalization", "action_scaling", "load_stats"]


def _key_name(key: NestedKey) -> str:
    return key if isinstance(key, str) else "/".join(key)


def load_stats(source: Any, key: NestedKey) -> Mapping[str, torch.Tensor]:
    """The statistics of ``key`` (``min``, ``max``, ``mean``, ``std``) from a stats mapping, a store or its path.

    Examples:
        >>> stats = {"action": {"min": torch.zeros(2), "max": torch.ones(2)}}
        >>> load_stats(stats, "action")["max"]
        tensor([1., 1.])
    """
    if isinstance(source, (str, os.PathLike)):
        from worldagen_rl.data.store import TrajectoryStore

        source = TrajectoryStore.open(source, verify="none")
    if hasattr(source, "stats") and not isinstance(source, Mapping):
        source = source.stats
    name = _key_name(key)
    entry = source.get(name, source.get(key) if not isinstance(key, str) else None)
    if entry is None:
        raise KeyError(f"no statistics for {name!r}; the stats hold {sorted(map(str, source))}.")
    return {k: torch.as_tensor(v, dtype=torch.float32) for k, v in entry.items() if k != "count"}


def action_scaling(
    stats: Any,
    *,
    gripper: bool = True,
    key: NestedKey = ACTION_KEY,
    **kwargs,
) -> ActionScaling:
    """TorchRL's ``ActionScaling.from_stats`` with the arm from min/max to ``[-1, 1]`` and the gripper unscaled.

    Args:
        stats: a stats mapping, a :class:`~worldagen_rl.data.store.TrajectoryStore`
            or a store path (see :func:`load_stats`).

    Keyword Args:
        gripper (bool, optional): the last action dimension is a gripper and
            keeps its env values (loc 0, scale 1). Defaults to ``True``.
        key (NestedKey, optional): the action key. Defaults to ``"action"``.
        **kwargs: forwarded to :class:`~torchrl.envs.transforms.ActionScaling`
            (e.g. ``in_keys_inv=[]`` for a forward-only replay-buffer
            instance, which leaves ``extend`` untouched). By default the
            instance is bidirectional: on an env, the policy acts in the
            scaled space and the inverse maps its actions back to the env's.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> stats = {"action": {"min": torch.tensor([-0.5, 0.0, -1.0]), "max": torch.tensor([0.5, 2.0, 1.0])}}
        >>> scale = action_scaling(stats, in_keys_inv=[])
        >>> td = TensorDict(action=torch.tensor([[0.5, 1.0, -1.0]]), batch_size=[1])
        >>> scale(td)["action"]  # arm to [-1, 1], gripper untouched
        tensor([[ 1.,  0., -1.]])
        >>> scale.denormalize(torch.tensor([[-1.0, 1.0, 1.0]]))
        tensor([[-0.5000,  2.0000,  1.0000]])
    """
    entry = load_stats(stats, key)
    if "min" not in entry or "max" not in entry:
        raise KeyError(f"action_scaling: the statistics of {_key_name(key)!r} lack min/max: {sorted(entry)}.")
    low, high = entry["min"].clone(), entry["max"].clone()
    if low.shape != high.shape or low.ndim != 1:
        raise ValueError(f"action_scaling: min {tuple(low.shape)} and max {tuple(high.shape)} must be [A].")
    if bool((high < low).any()):
        raise ValueError(f"action_scaling: max < min in dimensions {(high < low).nonzero().flatten().tolist()}.")
    if gripper:
        low[-1], high[-1] = -1.0, 1.0
    kwargs.setdefault("in_keys_inv", [key])
    if not kwargs["in_keys_inv"]:
        kwargs.setdefault("in_keys", [key])
    return ActionScaling.from_stats(low=low, high=high, **kwargs)


class StateNormalization(ObservationNorm):
    """Normalises the robot state with the store's statistics: ``(s - loc) / scale``, invertible.

    TorchRL's :class:`~torchrl.envs.transforms.ObservationNorm` in its
    ``standard_normal`` form, built from statistics, with explicit
    :meth:`normalize` / :meth:`denormalize`. Apply the same instance to the
    env (observations, resets) and to the replay buffer's samples so offline
    units and online histories see the same states. ``ReplayBuffer.extend``
    stores raw states (no inverse keys by default).

    Args:
        loc (torch.Tensor): per-dimension location.
        scale (torch.Tensor): per-dimension scale (> 0).
        in_keys (sequence of NestedKey, optional): the state keys. Defaults to
            ``[("observation", "state")]``; add ``("unit", "observation", "state")``
            to normalise units that were cut from raw data.
        **kwargs: forwarded to :class:`~torchrl.envs.transforms.ObservationNorm`
            (``in_keys_inv`` for an inverse path).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> stats = {"observation/state": {"mean": torch.tensor([1.0, 2.0]), "std": torch.tensor([2.0, 0.5])}}
        >>> norm = StateNormalization.from_stats(stats)
        >>> td = TensorDict({("observation", "state"): torch.tensor([[3.0, 2.5]])}, batch_size=[1])
        >>> norm(td)["observation", "state"]
        tensor([[1., 1.]])
        >>> norm.denormalize(torch.tensor([[1.0, 1.0]]))
        tensor([[3.0000, 2.5000]])
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        in_keys: Sequence[NestedKey] | None = None,
        **kwargs,
    ) -> None:
        loc = torch.as_tensor(loc, dtype=torch.float32)
        scale = torch.as_tensor(scale, dtype=torch.float32)
        if loc.shape != scale.shape:
            raise ValueError(f"StateNormalization: loc {tuple(loc.shape)} and scale {tuple(scale.shape)} differ.")
        if not bool((scale > 0).all()):
            raise ValueError(f"StateNormalization: scale must be > 0, got {scale.tolist()}.")
        if in_keys is None:
            in_keys = [STATE_KEY]
        super().__init__(loc=loc, scale=scale, in_keys=list(in_keys), standard_normal=True, **kwargs)

    @classmethod
    def from_stats(
        cls,
        stats: Any,
        *,
        mode: str = "meanstd",
        key: NestedKey = STATE_KEY,
        eps: float = 1e-6,
        **kwargs,
    ) -> StateNormalization:
        """Builds it from a stats mapping, a store or a store path.

        Keyword Args:
            mode (str, optional): ``"meanstd"`` (zero mean, unit std) or
                ``"minmax"`` (the range to ``[-1, 1]``). Defaults to ``"meanstd"``.
            key (NestedKey, optional): whose statistics. Defaults to ``("observation", "state")``.
            eps (float, optional): floor on the scale (constant dimensions).
                Defaults to ``1e-6``.
            **kwargs: forwarded to the constructor.
        """
        entry = load_stats(stats, key)
        if mode == "meanstd":
            loc, scale = entry["mean"], entry["std"]
        elif mode == "minmax":
            loc, scale = (entry["max"] + entry["min"]) / 2, (entry["max"] - entry["min"]) / 2
        else:
            raise ValueError(f"StateNormalization: mode={mode!r}; expected 'meanstd' or 'minmax'.")
        kwargs.setdefault("in_keys", [key])
        return cls(loc, scale.clamp_min(eps), **kwargs)

    def normalize(self, state: torch.Tensor) -> torch.Tensor:
        """``(state - loc) / scale``."""
        return (state - self.loc) / self.scale

    def denormalize(self, state: torch.Tensor) -> torch.Tensor:
        """``state * scale + loc``: the inverse of :meth:`normalize`."""
        return state * self.scale + self.loc
