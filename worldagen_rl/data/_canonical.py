"""Shared pieces of the dataset readers: the canonical episode layout and its checks.

Every reader (:mod:`~worldagen_rl.data.libero`, :mod:`~worldagen_rl.data.lerobot`,
:mod:`~worldagen_rl.data.calvin`) yields one episode at a time as a flat
``TensorDict`` of batch size ``[T]`` in the step layout of
:mod:`worldagen_rl.keys`::

    observation/image         uint8   [T, 3, H, W]  right way up
    observation/wrist_image   uint8   [T, 3, h, w]  where the source has one
    observation/state         float32 [T, 7]
    action                    float32 [T, A]        gripper last, +1 close / -1 open
    language_instruction      NonTensorStack of T strings
    reward                    float32 [T, 1]
    done, terminated,
    truncated, success        bool    [T, 1]
    step_count                int64   [T, 1]

Row ``t`` holds the observation ``o_t``, the action ``a_t`` taken there, and
the outcome of that step (``reward``, ``done``, ``success``: TorchRL's
``("next", ...)`` values, flattened), so a demonstration that ends in success
has ``success``, ``terminated`` and ``done`` set on its last row only.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data.vla import RobotDatasetMetadata

from worldagen_rl.errors import DataFormatError
from worldagen_rl.keys import (
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
    STEP_COUNT_KEY,
    SUCCESS_KEY,
    WRIST_IMAGE_KEY,
)

__all__ = ["DataFormatError", "EpisodeReader", "check_array", "make_episode"]


def check_array(
    value: Any,
    *,
    where: str,
    field: str,
    tail: Sequence[int | None],
    length: int | None = None,
    dtype: np.dtype | type | None = None,
) -> np.ndarray:
    """Return ``value`` as an array of shape ``(T, *tail)``, or raise naming the field.

    Args:
        value: the array read from the source (numpy, h5py dataset, list).
        where: the file (or folder) it came from, for the message.
        field: the field's name inside that file, for the message.
        tail: the expected trailing shape (``None`` for any size).
        length: the expected leading size ``T`` (``None`` for any).
        dtype: if given, the dtype the array must have (e.g. ``np.uint8`` for frames).

    Examples:
        >>> check_array(np.zeros((4, 7)), where="f.npz", field="actions", tail=(7,)).shape
        (4, 7)
        >>> check_array(np.zeros((4, 6)), where="f.npz", field="actions", tail=(7,))
        Traceback (most recent call last):
        ...
        worldagen_rl.errors.DataFormatError: f.npz: field 'actions' has shape (4, 6), expected (T, 7)
    """
    array = np.asarray(value)
    expected = "(" + ", ".join(["T", *("*" if d is None else str(d) for d in tail)]) + ")"
    ok = array.ndim == 1 + len(tail) and all(
        d is None or array.shape[1 + i] == d for i, d in enumerate(tail)
    )
    if not ok:
        raise DataFormatError(
            f"{where}: field {field!r} has shape {tuple(array.shape)}, expected {expected}"
        )
    if length is not None and array.shape[0] != length:
        raise DataFormatError(
            f"{where}: field {field!r} has {array.shape[0]} steps, expected {length} "
            "(the same as the episode's actions)"
        )
    if dtype is not None and array.dtype != np.dtype(dtype):
        raise DataFormatError(
            f"{where}: field {field!r} has dtype {array.dtype}, expected {np.dtype(dtype)}"
        )
    return array


def _frames(array: np.ndarray) -> torch.Tensor:
    """``[T, H, W, 3]`` uint8 -> contiguous ``[T, 3, H, W]`` uint8."""
    return torch.from_numpy(np.ascontiguousarray(array)).permute(0, 3, 1, 2).contiguous()


def _flag(value: np.ndarray | torch.Tensor | None, length: int, *, last: bool) -> torch.Tensor:
    if value is None:
        out = torch.zeros(length, 1, dtype=torch.bool)
        out[-1] = last
        return out
    return torch.tensor(np.asarray(value)).reshape(length, 1).to(torch.bool)


def make_episode(
    *,
    image: np.ndarray,
    state: np.ndarray,
    action: np.ndarray,
    instruction: str | Sequence[str],
    wrist_image: np.ndarray | None = None,
    success: np.ndarray | None = None,
    done: np.ndarray | None = None,
    reward: np.ndarray | None = None,
    truncated: np.ndarray | None = None,
    ends_in_success: bool = True,
) -> TensorDict:
    """Build one episode in the canonical step layout (see the module docstring).

    Args:
        image: ``[T, H, W, 3]`` uint8 frames of the primary camera, right way up.
        state: ``[T, 7]`` end-effector position, orientation, gripper.
        action: ``[T, A]`` actions, gripper last (+1 close, -1 open).
        instruction: one string for the whole episode, or ``T`` strings.
        wrist_image: optional ``[T, h, w, 3]`` uint8 wrist frames.
        success, done, reward, truncated: optional per-step flags/values of
            length ``T``. Missing ``done`` marks the last step; missing
            ``success`` follows ``ends_in_success`` on the last step; missing
            ``reward`` is ``success`` as a float (the sparse reward of LIBERO
            and of TorchRL's ``LiberoEnv``).
        ends_in_success: whether an episode without explicit success flags
            ends solved (true of published demonstration sets).

    Examples:
        >>> ep = make_episode(
        ...     image=np.zeros((5, 8, 8, 3), np.uint8),
        ...     state=np.zeros((5, 7), np.float32),
        ...     action=np.zeros((5, 7), np.float32),
        ...     instruction="open the drawer",
        ... )
        >>> ep.batch_size, ep["observation", "image"].shape
        (torch.Size([5]), torch.Size([5, 3, 8, 8]))
        >>> ep["done"].squeeze(-1).tolist()
        [False, False, False, False, True]
    """
    length = int(action.shape[0])
    if length == 0:
        raise DataFormatError("an episode needs at least one step, got 0")
    done_t = _flag(done, length, last=True)
    success_t = _flag(success, length, last=ends_in_success)
    if truncated is None:
        truncated_t = done_t & ~success_t
    else:
        truncated_t = _flag(truncated, length, last=False)
    terminated_t = done_t & ~truncated_t
    if reward is None:
        reward_t = success_t.to(torch.float32)
    else:
        reward_t = torch.tensor(np.asarray(reward, dtype=np.float32)).reshape(length, 1)
    if isinstance(instruction, str):
        instructions = [instruction] * length
    else:
        instructions = [str(s) for s in instruction]
        if len(instructions) != length:
            raise DataFormatError(
                f"{len(instructions)} instructions for an episode of {length} steps"
            )
    td = TensorDict(
        {
            IMAGE_KEY: _frames(image),
            STATE_KEY: torch.tensor(np.asarray(state, dtype=np.float32)),
            ACTION_KEY: torch.tensor(np.asarray(action, dtype=np.float32)),
            "reward": reward_t,
            "done": done_t,
            "terminated": terminated_t,
            "truncated": truncated_t,
            SUCCESS_KEY: success_t,
            STEP_COUNT_KEY: torch.arange(length, dtype=torch.int64).unsqueeze(-1),
        },
        batch_size=[length],
    )
    if wrist_image is not None:
        td.set(WRIST_IMAGE_KEY, _frames(wrist_image))
    td.set(INSTRUCTION_KEY, NonTensorStack.from_list(instructions))
    return td


class EpisodeReader:
    """Base of the dataset readers: a sized, re-iterable source of canonical episodes.

    Subclasses list their episodes once (cheaply, without reading frames) in
    :meth:`episode_ids` and read one on demand in :meth:`read`; iterating reads
    them in order. Ids are stable strings (a file and a demo name, a window's
    frame range), so a conversion can tell which episodes it already stored.

    Examples:
        >>> class Two(EpisodeReader):
        ...     def episode_ids(self):
        ...         return ["a", "b"]
        ...     def read(self, episode_id):
        ...         return make_episode(
        ...             image=np.zeros((2, 4, 4, 3), np.uint8), state=np.zeros((2, 7)),
        ...             action=np.zeros((2, 7)), instruction=episode_id)
        >>> [ep["language_instruction"][0] for ep in Two()]
        ['a', 'b']
    """

    #: the format's name, as ``worldagen convert --format`` spells it
    format: str = ""

    def episode_ids(self) -> list[str]:
        raise NotImplementedError

    def read(self, episode_id: str) -> TensorDict:
        raise NotImplementedError

    def metadata(self) -> RobotDatasetMetadata:
        """Describe the dataset (ids, action convention, cameras); statistics are the store's."""
        raise NotImplementedError

    def mapping(self) -> dict[str, Any]:
        """The reader's options that decide how source fields become ours (cameras, state, action), as JSON.

        A conversion records it in the store and refuses to resume with
        another, so that one store never holds episodes of two mappings.
        Defaults to ``{}`` (a reader without such options).
        """
        return {}

    def __len__(self) -> int:
        return len(self.episode_ids())

    def __iter__(self) -> Iterator[TensorDict]:
        for episode_id in self.episode_ids():
            yield self.read(episode_id)
