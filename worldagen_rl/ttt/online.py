"""Online TTT: while the policy acts, one small step of ``loss_obs`` after each executed unit.

The frames the env gives while the policy acts are free labels for the world
model: once a unit's actions have run, the observation that came is its
target. :class:`OnlineAdaptation` wraps the acting policy (the chunk
executor, any TorchRL policy over ``[B]`` env steps) and keeps each env's
steps of its current episode. At every step where an env's unit ends (the
episode's own unit grid: after ``n`` steps, then every ``m``), before the
policy plans the next chunk, it cuts the latest units that env has executed
(up to ``N``, the model's context, ending with the unit just finished) into
one no-language window with TTT's own cutter
(:class:`~worldagen_rl.ttt.explore.ExplorationWindows`: relabel, instruction
encoding, :class:`~worldagen_rl.transforms.TrajectoryUnits`) and takes one
optimiser step of ``loss_obs`` on it, into the active LoRA adapter only.
The policy then acts with the adapter as it is now.

The actor's key/value cache is switched off: cached keys would have been
computed with the adapter as it was (every unit runs the full forward).

The adapter itself is the caller's (the TTT loop adds a fresh one per scene
and removes it after): this module only steps it.

Examples:
    A whole scene on the toy env is in ``tests/ttt/test_online.py``; the unit grid:

    >>> [unit_ends(t, n=1, m=5) for t in (0, 1, 3, 6, 11)]
    [None, 0, None, 1, 2]
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from worldagen_rl.errors import NonFiniteLossError
from worldagen_rl.keys import ACTION_KEY, EPISODE_KEY, STEP_COUNT_KEY, UNIT
from worldagen_rl.models.actor import WorldAgenActor
from worldagen_rl.ttt.explore import ExplorationWindows
from worldagen_rl.transforms.units import unit_start
from worldagen_rl.ttt.hook import OptimizerSettings, observation_loss, ttt_optimizer

__all__ = ["OnlineAdaptation", "OnlineReport", "unit_ends"]


def unit_ends(step: int, n: int, m: int) -> int | None:
    """The unit of the episode's grid whose last action ran just before ``step`` (``None``: none ended).

    Unit 0 holds steps ``0 .. n-1``, unit ``j >= 1`` steps ``n + (j-1) m .. n + j m - 1``.
    """
    if step < n or (step - n) % m:
        return None
    return (step - n) // m


@dataclass
class OnlineReport:
    """What online TTT did in one scene.

    Attributes:
        units: units the policy executed (and the step saw, one each).
        steps: optimiser steps taken (one per executed unit).
        loss_obs: ``loss_obs`` of each step's window before its update.
        loss_obs_after: ``loss_obs`` of the same window after it.
        adapt_s: wall seconds of the steps (the forward, backward and update).

    Examples:
        >>> r = OnlineReport(units=2, steps=2, loss_obs=[0.3, 0.2], loss_obs_after=[0.25, 0.15])
        >>> r.to_dict()["loss_obs_before_mean"], r.to_dict()["loss_obs_after_mean"]
        (0.25, 0.2)
    """

    units: int = 0
    steps: int = 0
    loss_obs: list[float] = field(default_factory=list)
    loss_obs_after: list[float] = field(default_factory=list)
    adapt_s: float = 0.0

    def to_dict(self) -> dict:
        mean = lambda xs: round(sum(xs) / len(xs), 8) if xs else None  # noqa: E731
        return {**asdict(self), "adapt_s": round(self.adapt_s, 3), "loss_obs_before_mean": mean(self.loss_obs),
                "loss_obs_after_mean": mean(self.loss_obs_after)}


class OnlineAdaptation(TensorDictModuleBase):
    """A policy wrapper: after each unit an env executes, one step of ``loss_obs`` on its latest units.

    Args:
        policy: the acting policy (``UnitChunkExecutor`` over the ``WorldAgenActor``).
        loss_module: returns ``loss_obs`` (``WorldAgenLoss`` over the model, with the adapter on).
        params: the parameters that train (the active adapter's); every other parameter of
            ``loss_module`` is frozen while a step runs.
        windows: TTT's cutter (``TTTParts.windows``): its units (``n``, ``m``, ``N``, causal rule),
            relabel and step transforms cut the window.

    Keyword Args:
        optim: the optimiser and its gradient-norm clip (:class:`~worldagen_rl.ttt.hook.OptimizerSettings`).
            Defaults to the recipe's.

    Attributes:
        report: the :class:`OnlineReport` so far.

    Examples:
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> from worldagen_rl.objectives import WorldAgenLoss
        >>> from worldagen_rl.transforms import TrajectoryUnits
        >>> from worldagen_rl.transforms.multistep import UnitChunkExecutor
        >>> from worldagen_rl.models.adapters import AdapterManager
        >>> model = WorldAgen(tiny(depth=1)).eval()
        >>> adapters = AdapterManager(model, rank=4); adapters.add("scene", seed=0)
        >>> executor = UnitChunkExecutor(model.actor(world_step=True), n=1, m=5)
        >>> online = OnlineAdaptation(executor, WorldAgenLoss(model), adapters.parameters("scene"),
        ...                           ExplorationWindows(TrajectoryUnits(1, 5, 3), 1),
        ...                           optim=OptimizerSettings(lr=1e-3))
        >>> (online.n, online.m, online.units), online.report.steps, executor.actor.use_cache
        ((1, 5, 3), 0, False)
        >>> adapters.remove("scene")
    """

    def __init__(
        self,
        policy,
        loss_module,
        params,
        windows: ExplorationWindows,
        *,
        optim: OptimizerSettings = OptimizerSettings(),
    ) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = list(getattr(policy, "out_keys", [ACTION_KEY]))
        self.loss_module = loss_module
        self.params = list(params)
        self.optimizer = ttt_optimizer(self.params, optim)
        self.clip_grad = optim.clip_grad
        self.template = windows
        self.n, self.m, self.units = windows.units.n, windows.units.m, windows.units.num_units
        self.report = OnlineReport()
        self._episodes: list[list[TensorDictBase]] = []  # per env, its latest steps
        self._first: list[int] = []  # per env, the episode step of its first kept step
        self._units: dict[int, object] = {}  # TrajectoryUnits per unit count
        for module in policy.modules() if isinstance(policy, nn.Module) else ():
            if isinstance(module, WorldAgenActor):
                module.use_cache = False  # keys cached under the adapter as it was would be stale

    # ------------------------------------------------------------------ acting
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rows = tensordict.reshape(-1)
        is_init = tensordict.get("is_init", None)
        is_init = is_init.reshape(-1).tolist() if is_init is not None else [False] * rows.shape[0]
        while len(self._episodes) < rows.shape[0]:
            self._episodes.append([])
            self._first.append(0)
        keep = self.n + self.units * self.m + 1  # the longest window: N units and the target frame
        for r in range(rows.shape[0]):
            if is_init[r]:
                self._episodes[r], self._first[r] = [], 0
            steps = self._episodes[r]
            steps.append(rows[r].exclude(UNIT, "next", "collector", "vla_action", "world").clone())
            if len(steps) > keep:  # older steps are never read again
                del steps[0]
                self._first[r] += 1
            unit = unit_ends(self._first[r] + len(steps) - 1, self.n, self.m)
            if unit is not None:
                self._step(steps, self._first[r], unit)
        out = self.policy(tensordict)
        actions = out.get(ACTION_KEY).reshape(rows.shape[0], -1)
        for r in range(rows.shape[0]):
            self._episodes[r][-1].set(ACTION_KEY, actions[r].clone())
        return out

    # ---------------------------------------------------------------- adapting
    def latest_window(self, steps: list[TensorDictBase], offset: int, unit: int) -> TensorDictBase:
        """The window of the latest ``min(unit + 1, N)`` units ending with ``unit``, and its target frame.

        Args:
            steps: the env's latest steps, the current one last (no action yet).
            offset: the episode step of ``steps[0]``.
            unit: the unit of the episode's grid that has just been executed.
        """
        count = min(unit + 1, self.units)
        first = int(unit_start(torch.tensor(unit + 1 - count), self.n, self.m))
        steps = steps[first - offset :]
        common = set.intersection(*(set(s.keys(True, True)) for s in steps)) - {ACTION_KEY}
        piece = torch.stack([s.select(*common) for s in steps], 0)  # the policy's own keys come later
        actions = [s.get(ACTION_KEY, None) for s in steps]
        zero = torch.zeros_like(actions[0])
        piece.set(ACTION_KEY, torch.stack([a if a is not None else zero for a in actions], 0))  # the last: not yet
        real = piece.shape[0]
        if real < self.m:  # unit 0's action slot spans m steps (n real): pad past the target, as another episode
            piece = torch.cat([piece, piece[-1:].expand(self.m - real).clone()], 0)
        length = piece.shape[0]
        piece.set(STEP_COUNT_KEY, torch.arange(first, first + length).unsqueeze(-1))
        piece.set(EPISODE_KEY, (torch.arange(length) >= real).long())
        if count not in self._units:
            self._units[count] = self.template.units.fixed_grid(count)
        return self.template.finish(piece.unsqueeze(0), self._units[count])

    def _step(self, steps: list[TensorDictBase], offset: int, unit: int) -> None:
        t0 = time.perf_counter()
        window = self.latest_window(steps, offset, unit)
        flags = {p: p.requires_grad for p in self.loss_module.parameters()}
        keep = {id(p) for p in self.params}
        try:
            for p in self.loss_module.parameters():
                p.requires_grad_(id(p) in keep)
            with torch.enable_grad():  # collectors act under no_grad
                loss = self.loss_module(window.clone()).get("loss_obs")
                if not torch.isfinite(loss):
                    raise NonFiniteLossError(f"online TTT unit {unit}: non-finite loss_obs ({float(loss)}); no step taken")
                loss.backward()
            nn.utils.clip_grad_norm_(self.params, self.clip_grad)
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
        finally:
            for p, flag in flags.items():
                p.requires_grad_(flag)
        self.report.loss_obs.append(float(loss.detach()))
        self.report.loss_obs_after.append(observation_loss(self.loss_module, window))
        self.report.units += 1
        self.report.steps += 1
        self.report.adapt_s += time.perf_counter() - t0

    def reset(self) -> None:
        """Forget the episodes kept so far (the report stays)."""
        self._episodes, self._first = [], []
        if hasattr(self.policy, "reset"):
            self.policy.reset()
