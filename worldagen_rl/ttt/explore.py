"""Stage 1 of test-time training: explore the shifted scene, then cut the trajectories into units.

Exploration is a TorchRL :class:`~torchrl.collectors.Collector` over the
target env, batched over the explorations (one sub-env per exploration
seed, so one batch ``[E, frames]`` holds a scene's whole exploration), with
one of three policies (:func:`exploration_policy`):

* ``"random"``: uniform random actions in the action spec
  (:class:`~torchrl.envs.utils.RandomPolicy`), the paper's "random
  exploration";
* ``"noisy_policy"``: the pretrained actor with Gaussian noise on its actions
  (:class:`~torchrl.modules.AdditiveGaussianModule`, projected back into the
  spec), the authors' TODO;
* ``"policy"``: the pretrained actor as it is, driven by the training
  instructions, which is what the authors' released code does, and the
  default (``ttt.explore``; chosen on Lift validation scenes, docs/results/ttt_lift).

:class:`ExplorationWindows` turns that batch into what adaptation reads:
the instruction of every step is replaced by the no-language token
(:data:`~worldagen_rl.keys.NO_LANGUAGE`, by
:class:`~worldagen_rl.transforms.RelabelInstruction`),
any further step transforms run (instruction encoding, action scaling: the
ones pretraining used), ``windows`` windows per exploration are taken at
evenly spaced starts inside each trajectory, and the same
:class:`~worldagen_rl.transforms.TrajectoryUnits` as pretraining cuts them
into units. A window never crosses an episode boundary: each carries its
trajectory's ``step_count``, so units follow the episode's unit grid as in
pretraining. A trajectory that ended in unstable physics (flagged by
:class:`~worldagen_rl.envs.runtime.UnstablePhysics`, which the TTT loop puts
in front of the exploration env) gives no window: it is left out and
counted in :attr:`ExplorationWindows.unstable`, and the other explorations
go on.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict, NonTensorData
    >>> from worldagen_rl.transforms import TrajectoryUnits
    >>> E, T = 2, 30
    >>> steps = TensorDict({
    ...     ("observation", "image"): torch.zeros(E, T, 3, 8, 8, dtype=torch.uint8),
    ...     ("observation", "state"): torch.zeros(E, T, 7),
    ...     "action": torch.zeros(E, T, 7),
    ...     "language_instruction": NonTensorData("lift the cube", batch_size=[E, T]),
    ...     ("collector", "traj_ids"): torch.arange(E).view(E, 1).expand(E, T),
    ... }, batch_size=[E, T])
    >>> cut = ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), windows=3)
    >>> units = cut(steps)
    >>> units.batch_size, units["unit"].batch_size, cut.window_length  # 2 explorations x 3 windows of 3 units
    (torch.Size([6]), torch.Size([6, 3]), 20)
    >>> units["unit", "language_instruction"]
    'no lang'
    >>> cut.starts  # (exploration, first step) of each window
    [(0, 0), (0, 5), (0, 10), (1, 0), (1, 5), (1, 10)]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import NonTensorData, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import RandomPolicy
from torchrl.modules import AdditiveGaussianModule

from worldagen_rl.envs.runtime import PHYSICS_UNSTABLE_KEY
from worldagen_rl.keys import ACTION_KEY, EPISODE_KEY, INSTRUCTION_KEY, NO_LANGUAGE, STEP_COUNT_KEY, UNIT
from worldagen_rl.transforms.units import TrajectoryUnits

__all__ = [
    "EXPLORATION_POLICIES",
    "ExplorationWindows",
    "evenly_spaced",
    "exploration_collector",
    "exploration_policy",
    "trajectory_steps",
]

EXPLORATION_POLICIES = ("random", "noisy_policy", "policy")
TRAJ_IDS_KEY = ("collector", "traj_ids")


def exploration_policy(
    kind: str,
    action_spec: TensorSpec,
    actor: Callable[[TensorDictBase], TensorDictBase] | None = None,
    *,
    noise: float = 0.3,
    action_key=ACTION_KEY,
):
    """The policy that explores a scene.

    Args:
        kind: ``"random"``, ``"noisy_policy"`` or ``"policy"``.
        action_spec: the env's action spec (``env.full_action_spec[action_key]``,
            or the spec of whatever ``action_key`` the actor writes).
        actor: the pretrained actor (for the two policy kinds).

    Keyword Args:
        noise: std of the Gaussian action noise (``"noisy_policy"``), in
            action units (actions live in ``[-1, 1]``). Defaults to ``0.3``.
        action_key: the key the noise perturbs. Defaults to ``"action"``.

    Raises:
        ValueError: an unknown kind, a missing actor, a negative noise.

    Examples:
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-torch.ones(7), torch.ones(7))
        >>> from tensordict import TensorDict
        >>> policy = exploration_policy("random", spec)
        >>> a = policy(TensorDict())["action"]
        >>> a.shape, bool(a.abs().max() <= 1)
        (torch.Size([7]), True)
    """
    if kind not in EXPLORATION_POLICIES:
        raise ValueError(f"ttt.explore: expected one of {list(EXPLORATION_POLICIES)}, got {kind!r}")
    if kind == "random":
        return RandomPolicy(action_spec, action_key=action_key)
    if actor is None:
        raise ValueError(f"ttt.explore={kind!r} needs the pretrained actor, none was given")
    if kind == "policy":
        return actor
    if not noise >= 0:
        raise ValueError(f"ttt.explore_noise: expected a non-negative std, got {noise}")
    gaussian = AdditiveGaussianModule(
        spec=action_spec, sigma_init=float(noise), sigma_end=float(noise), annealing_num_steps=1,
        action_key=action_key,
    )
    return TensorDictSequential(actor, gaussian)


def exploration_collector(env: EnvBase, policy, frames: int, **kwargs):
    """A :class:`~torchrl.collectors.Collector` yielding one batch: ``frames`` steps of every sub-env.

    Args:
        env: the scene's env, batched ``[E]`` over the explorations (e.g. a
            :class:`~torchrl.envs.SerialEnv` of one env per seed) or unbatched.
        policy: from :func:`exploration_policy`.
        frames: steps per exploration (the paper: 60).
        **kwargs: passed on to ``Collector``.

    Examples:
        >>> from torchrl.envs import GymEnv  # doctest: +SKIP
        >>> collector = exploration_collector(GymEnv("Pendulum-v1"), RandomPolicy(), frames=10)  # doctest: +SKIP
    """
    from torchrl.collectors import Collector

    if int(frames) != frames or frames < 1:
        raise ValueError(f"ttt.frames: expected a positive integer, got {frames!r}")
    envs = env.batch_size.numel() if env.batch_size else 1
    total = envs * int(frames)
    return Collector(env, policy, frames_per_batch=total, total_frames=total, split_trajs=False, **kwargs)


def trajectory_steps(batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Per step of ``[E, T]`` collected data: a trajectory id and the step's index in it.

    Uses the collector's ``("collector", "traj_ids")`` when present, else the
    store's ``"episode"`` index, else the ``done`` flags (a step after a done
    starts a new trajectory).

    Examples:
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, False, False]]).unsqueeze(-1)
        >>> ids, steps = trajectory_steps(TensorDict({("next", "done"): done}, batch_size=[1, 4]))
        >>> ids.tolist(), steps.tolist()
        ([[0, 0, 1, 1]], [[0, 1, 0, 1]])
    """
    E, T = batch.shape
    ids = batch.get(TRAJ_IDS_KEY, None)
    if ids is None:
        ids = batch.get(EPISODE_KEY, None)
    if ids is None:
        done = batch.get(("next", "done")).reshape(E, T)
        starts = torch.zeros_like(done)
        starts[:, 1:] = done[:, :-1]
        ids = torch.cumsum(starts.long(), dim=1) + torch.arange(E).view(E, 1) * T
    ids = ids.reshape(E, T)
    new = torch.ones(E, T, dtype=torch.bool)
    new[:, 1:] = ids[:, 1:] != ids[:, :-1]
    t = torch.arange(T).expand(E, T)
    last_start = torch.cummax(torch.where(new, t, torch.zeros_like(t)), dim=1).values
    return ids, t - last_start


def evenly_spaced(count: int, low: int, high: int) -> list[int]:
    """``count`` integers spread evenly over ``[low, high]`` (distinct where the range allows).

    Examples:
        >>> evenly_spaced(3, 0, 40), evenly_spaced(1, 0, 40), evenly_spaced(4, 0, 1)
        ([0, 20, 40], [20], [0, 1])
    """
    if count == 1:
        return [(low + high) // 2]
    span = high - low
    picks = [low + round(i * span / (count - 1)) for i in range(count)]
    return sorted(set(picks))


class ExplorationWindows(Transform):
    """Exploration steps ``[E, T]`` -> ``W`` windows of no-language units (``"unit"``: ``[W, N]``).

    Args:
        units: the :class:`~worldagen_rl.transforms.TrajectoryUnits` of pretraining.
        windows: windows per exploration (the paper: 6).

    Keyword Args:
        instruction: the relabel text. Defaults to :data:`~worldagen_rl.keys.NO_LANGUAGE`.
        step_transforms: applied in order to the step windows after the
            relabel and before the units are cut (instruction encoding, action
            scaling, state normalisation: what pretraining applies). Defaults
            to none.
        window_length: steps per window. Defaults to ``units.sampler_slice_len``
            (enough for ``N`` units starting at any step).

    Attributes:
        starts: ``(exploration, step)`` of each window of the last batch cut.
        unstable: ``(exploration, step)`` of each trajectory of the last batch
            that ended in unstable physics (left out of the windows).

    Raises:
        ValueError: ``windows < 1``; at cutting time, an exploration with no
            trajectory as long as a window (the lengths are named), or no
            stable trajectory left in any exploration.

    Examples:
        >>> from tensordict import TensorDict
        >>> steps = TensorDict({("observation", "state"): torch.zeros(1, 25, 7), "action": torch.zeros(1, 25, 7),
        ...                     ("next", "done"): torch.zeros(1, 25, 1, dtype=torch.bool)}, batch_size=[1, 25])
        >>> cut = ExplorationWindows(TrajectoryUnits(n=1, m=5, num_units=3), windows=2)
        >>> cut(steps)["unit"].batch_size, cut.starts
        (torch.Size([2, 3]), [(0, 0), (0, 5)])
    """

    def __init__(
        self,
        units: TrajectoryUnits,
        windows: int,
        *,
        instruction: str = NO_LANGUAGE,
        step_transforms: Sequence[Callable[[TensorDictBase], TensorDictBase]] = (),
        window_length: int | None = None,
    ) -> None:
        from worldagen_rl.transforms import RelabelInstruction

        super().__init__(in_keys=[], out_keys=[])
        if int(windows) != windows or windows < 1:
            raise ValueError(f"ttt.windows: expected a positive integer, got {windows!r}")
        self.units = units
        self.windows = int(windows)
        self.instruction = instruction
        self.relabel = RelabelInstruction(text=instruction)
        self.step_transforms = list(step_transforms)
        self.window_length = int(window_length) if window_length is not None else units.sampler_slice_len
        self.starts: list[tuple[int, int]] = []
        self.unstable: list[tuple[int, int]] = []

    def window_starts(self, batch: TensorDictBase) -> list[tuple[int, int]]:
        """``(exploration, step)`` of each window's first step, ``windows`` per exploration."""
        E, T = batch.shape
        ids, _ = trajectory_steps(batch)
        L = self.window_length
        flags = batch.get(("next", *PHYSICS_UNSTABLE_KEY), None)
        bad = flags.reshape(E, T, -1).any(-1) if flags is not None else torch.zeros(E, T, dtype=torch.bool)
        self.unstable = [tuple(et) for et in bad.nonzero().tolist()]
        bad_ids = torch.unique(ids[bad])
        picks = []
        for e in range(E):
            # a start is valid when the next L steps lie in the same trajectory, and it stayed stable
            same = ids[e, L - 1 :] == ids[e, : T - L + 1] if T >= L else torch.zeros(0, dtype=torch.bool)
            same &= ~torch.isin(ids[e, : same.numel()], bad_ids)
            valid = same.nonzero().flatten().tolist()
            if not valid and bool(bad[e].any()):
                continue  # its unstable episode is left out; the other explorations go on
            if not valid:
                lengths = torch.unique_consecutive(ids[e], return_counts=True)[1].tolist()
                raise ValueError(
                    f"exploration {e}: no trajectory of {L} steps (a window of N={self.units.num_units} units, "
                    f"n={self.units.n}, m={self.units.m}); its trajectories last {lengths} steps: "
                    f"raise ttt.frames or the env's horizon"
                )
            picks += [(e, valid[i]) for i in evenly_spaced(self.windows, 0, len(valid) - 1)]
        if not picks:
            raise ValueError(
                f"every exploration ended in unstable physics before a whole window of {L} steps "
                f"(at (exploration, step) {self.unstable}); nothing to adapt on"
            )
        return picks

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict if tensordict.ndim == 2 else tensordict.unsqueeze(0)
        if batch.ndim != 2:
            raise ValueError(f"ExplorationWindows: expected steps [E, T] or [T], got batch size {list(tensordict.shape)}")
        ids, steps = trajectory_steps(batch)
        self.starts = self.window_starts(batch)
        L = self.window_length
        rows = torch.tensor([e for e, _ in self.starts])
        cols = torch.tensor([s for _, s in self.starts]).view(-1, 1) + torch.arange(L)
        # step-level keys only: not the next step, the collector's, or the env's own unit history
        skip = ("next", "collector", UNIT, "vla_action")
        keep = [k for k in batch.keys(True, True) if (k[0] if isinstance(k, tuple) else k) not in skip]
        win = batch.select(*keep)[rows.view(-1, 1), cols]
        if STEP_COUNT_KEY not in win.keys():
            win.set(STEP_COUNT_KEY, steps[rows.view(-1, 1), cols].unsqueeze(-1))
        win.set(EPISODE_KEY, ids[rows.view(-1, 1), cols])
        return self.finish(win)

    def finish(self, win: TensorDictBase, units=None) -> TensorDictBase:
        """What a picked window of steps ``[W, L]`` becomes: relabelled, through the step transforms, cut
        into ``units`` (default :attr:`units`). Online TTT finishes its own windows with it."""
        if INSTRUCTION_KEY not in win.keys():  # an env without instructions: the relabel still applies
            win.set(INSTRUCTION_KEY, NonTensorData(self.instruction, batch_size=win.batch_size))
        win = self.relabel(win)
        for transform in self.step_transforms:
            win = transform(win)
        return (units or self.units)(win)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("ExplorationWindows cuts collected batches (a Trainer hook or a collector postproc), not env steps")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(units={self.units!r}, windows={self.windows}, "
            f"window_length={self.window_length}, instruction={self.instruction!r})"
        )
