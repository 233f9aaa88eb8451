"""Stage 2 of test-time training, per scene: explore, cut windows, adapt; and what to measure.

:func:`adapt` wires the pieces: a TorchRL ``Trainer`` whose data source is
the exploration collector, with a :class:`~worldagen_rl.ttt.hook.TTTHook`
that turns the collected batch into no-language unit windows and restricts
the optimiser step to ``loss_obs`` and to the trainable set (the active LoRA
adapter, or every backbone weight with ``mode="full"``).

:class:`WeightSnapshot` keeps an exact copy of the backbone so that a scene
adapted by full fine-tuning can be undone bit for bit before the next one
(a LoRA scene is undone by removing its adapter).

:func:`observation_loss` is the world model's loss (``loss_obs``) on a set
of windows, with no gradient: the held-out figure reported before and after
adaptation.

Examples:
    >>> import torch
    >>> lin = torch.nn.Linear(2, 2)
    >>> snap = WeightSnapshot(lin)
    >>> with torch.no_grad():
    ...     _ = lin.weight.add_(1.0)
    >>> snap.restore(); snap.matches()
    True
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from worldagen_rl.models.adapters import AdapterManager
# observation_loss re-exported: it lives beside its user
from worldagen_rl.ttt.hook import OptimizerSettings, TTTHook, observation_loss

__all__ = ["AdaptationReport", "WeightSnapshot", "adapt", "observation_loss"]


@dataclass
class AdaptationReport:
    """What one scene's adaptation did.

    Attributes:
        mode: ``"lora"``, ``"full"`` or ``"obs_query"`` (:data:`~worldagen_rl.ttt.hook.MODES`).
        windows: unit windows the optimiser saw (every step saw all of them).
        steps: optimiser steps.
        loss_obs: ``loss_obs`` at each step (before that step's update).
        loss_obs_after: ``loss_obs`` on the same windows after the last update
            (the adaptation's own training loss, against the held-out figure).
        grad_norm: gradient norm at each step, before clipping.
        trainable: number of trained parameters (scalars).
        explore_s: wall seconds of exploration and window cutting.
        adapt_s: wall seconds of the optimiser steps.
        unstable: exploration episodes ended by unstable physics (left out of the windows).
        val_loss: with early stopping, ``loss_obs`` on the held-out exploration windows
            before any step and after each (else empty).
        best_step: the step whose weights were kept (early stopping; 0: none helped).
        guard_loss: with a guard, ``loss_obs`` on its windows before the first step and after the last
            (:class:`~worldagen_rl.ttt.hook.AdaptationGuard`; else empty).
        guard_kept: with a guard, whether the adaptation was kept (``False``: undone, the policy as
            pretrained); ``None`` without one.

    Examples:
        >>> AdaptationReport("lora", windows=36, steps=1, loss_obs=[0.02]).to_dict()["windows"]
        36
    """

    mode: str
    windows: int
    steps: int
    loss_obs: list[float] = field(default_factory=list)
    grad_norm: list[float] = field(default_factory=list)
    loss_obs_after: float | None = None
    trainable: int = 0
    explore_s: float = 0.0
    adapt_s: float = 0.0
    unstable: int = 0
    val_loss: list[float] = field(default_factory=list)
    best_step: int | None = None
    guard_loss: list[float] = field(default_factory=list)
    guard_kept: bool | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class WeightSnapshot:
    """An exact copy of a module's parameters and buffers, to put back later.

    Args:
        module: the module (the backbone, for full fine-tuning).

    Examples:
        >>> lin = torch.nn.Linear(2, 2)
        >>> snap = WeightSnapshot(lin)
        >>> _ = torch.nn.init.zeros_(lin.bias)
        >>> snap.matches(), (snap.restore(), snap.matches())[1]
        (False, True)
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def restore(self) -> None:
        """Copy the saved values back in place (the tensors the model holds are kept)."""
        current = self.module.state_dict()
        if set(current) != set(self.state):
            extra = sorted(set(current) ^ set(self.state))
            raise RuntimeError(f"WeightSnapshot: the module's entries changed since the snapshot ({extra[0]})")
        with torch.no_grad():
            for key, value in current.items():
                value.copy_(self.state[key])

    def matches(self) -> bool:
        """True when the module's values equal the snapshot bit for bit."""
        current = self.module.state_dict()
        return set(current) == set(self.state) and all(torch.equal(current[k], v) for k, v in self.state.items())


def adapt(
    model: nn.Module,
    loss_module,
    collector,
    windows,
    *,
    total_frames: int,
    mode: str = "lora",
    adapters: AdapterManager | None = None,
    steps: int = 1,
    optim: OptimizerSettings = OptimizerSettings(),
    logger=None,
    val_fraction: float = 0.0,
    patience: int = 2,
    guard_fraction: float = 0.0,
) -> tuple[AdaptationReport, TTTHook]:
    """Explore with ``collector`` and adapt ``model`` on the windows cut from it.

    Args:
        model: the network (``WorldAgen``).
        loss_module: returns ``loss_obs`` (``WorldAgenLoss`` over ``model``).
        collector: the exploration collector (one batch of ``total_frames``).
        windows: collected steps -> unit windows
            (:class:`~worldagen_rl.ttt.explore.ExplorationWindows`).

    Keyword Args:
        total_frames: frames the collector yields.
        mode: ``"lora"`` (the active adapter of ``adapters`` trains), ``"full"`` (every backbone weight)
            or ``"obs_query"`` (the world model's query embeddings alone). Defaults to ``"lora"``.
        adapters: the adapter manager (``mode="lora"``).
        steps: optimiser steps over all windows (at most, with early stopping). Defaults to ``1``.
        optim: the optimiser and clipping (:class:`~worldagen_rl.ttt.hook.OptimizerSettings`). Defaults to
            the recipe's (DESIGN.md defaults).
        logger: a TorchRL logger, or ``None``.
        val_fraction, patience: early stopping on a held-out share of the
            exploration's own windows (:class:`~worldagen_rl.ttt.hook.EarlyStopping`);
            ``0`` trains every step on every window. Defaults to ``0.0``, ``2``.
        guard_fraction: share of the windows (the last explorations') that judge whether the adaptation is
            kept (:class:`~worldagen_rl.ttt.hook.AdaptationGuard`); ``0``: always kept. Defaults to ``0.0``.

    Returns:
        the report and the hook (its ``last_batch`` holds the windows used).
    """
    hook = TTTHook(model, mode=mode, adapters=adapters, windows=windows, val_fraction=val_fraction, patience=patience,
                   guard_fraction=guard_fraction)
    trainable = sum(p.numel() for p in hook.trainable())
    trainer = hook.make_trainer(
        collector, loss_module, total_frames=total_frames, steps=steps, optim=optim, logger=logger,
    )
    try:
        trainer.train()
    finally:
        hook.teardown()
    history = hook.stepper.history
    after = observation_loss(loss_module, hook.last_batch) if hook.last_batch is not None and history else None
    report = AdaptationReport(
        mode=mode,
        windows=int(hook.last_batch.shape[0]) if hook.last_batch is not None else 0,
        steps=len(history),
        loss_obs=[h["loss"] for h in history],
        grad_norm=[h["grad_norm"] for h in history],
        loss_obs_after=after,
        trainable=trainable,
        explore_s=hook.timings["explore_s"],
        adapt_s=hook.timings["adapt_s"],
        unstable=len(getattr(windows, "unstable", ())),
    )
    stopper = hook.stepper.stopper
    if stopper is not None:
        report.val_loss, report.best_step = list(stopper.history), stopper.best_step
    if hook.guard is not None:
        report.guard_loss, report.guard_kept = list(hook.guard.loss), hook.guard.kept
    return report, hook
