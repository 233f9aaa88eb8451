"""The TTT trainer hook: ``loss_obs`` alone, into the adapter's parameters alone.

Stage 2 of the paper's test-time training is a plain TorchRL
:class:`~torchrl.trainers.Trainer` whose data source is the exploration
collector, with two pieces from this module:

* :class:`TTTHook` (a :class:`~torchrl.trainers.TrainerHookBase`) decides
  *what* trains. At ``setup`` it freezes every parameter of the model except
  the trainable set (the active LoRA adapter's ``lora_A``/``lora_B``, every
  backbone weight in full fine-tuning, or the world model's query embeddings
  alone, ``obs_query`` and ``obs_query_pos``), puts the model in eval mode
  with only the backbone in train mode (so LoRA dropout, if any, acts and no
  normalisation statistics move), and starts the clock; at
  ``batch_process`` it turns the collected trajectories into windows of
  units (the exploration's ``windows`` builder) and stops the exploration
  clock; at ``process_optim_batch`` it checks that every unit carries the
  no-language instruction and hands over *all* windows (the paper's
  "single-epoch single-step": one optimiser step over every window), or
  all but a held-out share that early stopping watches (``val_fraction``); at
  ``shutdown`` it gives back every ``requires_grad`` flag and leaves the
  model in eval mode.
* :class:`ObservationLossStepper` (a
  :class:`~torchrl.trainers.DefaultOptimizationStepper` with
  ``loss_components=["loss_obs"]``) does the step: backward of ``loss_obs``
  only, gradient-norm clipping, one optimiser step at a constant learning
  rate (no warm-up: the authors' released schedule has multiplier 0 at step
  0, which makes its single step a no-op), and a record of which parameters
  received a gradient.

:func:`ttt_optimizer` builds the optimiser (AdamW with DESIGN.md's defaults, or SGD);
:class:`EarlyStopping` stops the steps when ``loss_obs`` on a held-out share of the
exploration's own windows stops falling, and puts the best step's weights back;
:class:`AdaptationGuard` keeps the adaptation only where it lowered ``loss_obs`` on a
further share of the exploration's windows that neither the steps nor early stopping saw.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.objectives import LossModule
    >>> class Toy(LossModule):  # a "backbone" with a c_fc projection, and an actor head
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.backbone = torch.nn.Module(); self.backbone.c_fc = torch.nn.Linear(4, 4)
    ...         self.actor_head = torch.nn.Linear(4, 1)
    ...     def forward(self, td):
    ...         h = self.backbone.c_fc(td["x"])
    ...         return TensorDict(loss_obs=(h - td["y"]).pow(2).mean(), loss_arm=self.actor_head(h).pow(2).mean())
    >>> loss = Toy()
    >>> from worldagen_rl.models.adapters import AdapterManager
    >>> adapters = AdapterManager(loss, rank=2); adapters.add("scene", seed=0)
    >>> hook = TTTHook(loss, adapters=adapters, instruction=None)  # toy data: no instruction
    >>> data = TensorDict(x=torch.randn(8, 4), y=torch.randn(8, 4), batch_size=[8])
    >>> stats = hook.run_steps(loss, data, steps=1)
    >>> sorted(hook.stepper.grad_names) == sorted(hook.trainable_names)
    True
    >>> loss.training
    False
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.trainers import DefaultOptimizationStepper, Trainer, TrainerHookBase

from worldagen_rl.keys import INSTRUCTION_KEY, NO_LANGUAGE, UNIT
from worldagen_rl.errors import NonFiniteLossError
from worldagen_rl.objectives.loss import observation_loss  # noqa: F401  (re-exported: TTT's figure)
from worldagen_rl.models.adapters import AdapterManager, find_backbone
from worldagen_rl.recipe import TTTConfig

__all__ = [
    "MODES", "OBS_QUERY", "AdaptationGuard", "EarlyStopping", "ObservationLossStepper", "OptimizerSettings", "TTTHook", "check_no_language", "observation_loss",
    "ttt_optimizer",
]

#: what TTT trains: the active LoRA adapter, every backbone weight, or only the world model's query embeddings
#: (T3VF (2026) adapts only a VLA's foresight tokens; issue 35's variant)
MODES = ("lora", "full", "obs_query")
#: the parameters ``mode="obs_query"`` trains: the world model's query tokens and their positions
OBS_QUERY = ("obs_query", "obs_query_pos")


OPTIMIZERS = ("adamw", "sgd")


@dataclass(frozen=True)
class OptimizerSettings:
    """How a TTT step moves the weights: the optimiser, its learning rate and the gradient clip, in one record.

    Its defaults are the recipe's ``ttt`` defaults (:class:`~worldagen_rl.recipe.TTTConfig`, DESIGN.md "TTT
    defaults"), declared there once;
    :attr:`worldagen_rl.ttt.settings.TTTSettings.optim` is a run's. The adaptation (:meth:`TTTHook.make_trainer`,
    :func:`~worldagen_rl.ttt.adapt.adapt`) and online TTT (:class:`~worldagen_rl.ttt.online.OnlineAdaptation`) take it.

    Attributes:
        lr: the constant learning rate (> 0).
        weight_decay: the optimiser's weight decay (>= 0).
        clip_grad: the gradient-norm clip of each step (> 0).
        optimizer: ``"adamw"`` or ``"sgd"``.
        momentum: SGD's momentum.

    Examples:
        >>> OptimizerSettings()
        OptimizerSettings(lr=0.0005, weight_decay=0.01, clip_grad=0.1, optimizer='adamw', momentum=0.0)
    """

    lr: float = TTTConfig.lr
    weight_decay: float = TTTConfig.weight_decay
    clip_grad: float = TTTConfig.clip_grad
    optimizer: str = TTTConfig.optimizer
    momentum: float = TTTConfig.momentum


def ttt_optimizer(params: Sequence[nn.Parameter],
                  optim: OptimizerSettings = OptimizerSettings()) -> torch.optim.Optimizer:
    """The TTT optimiser at a constant learning rate: AdamW or SGD (``optim.optimizer``).

    AdamW's first step moves every parameter by about ``lr`` whatever its
    gradient (the update is lr times the gradient's sign); SGD's step is
    proportional to the gradient, so a few windows move the adapter little.

    Raises:
        ValueError: an empty parameter list, a learning rate that is not positive
            (a zero rate would make the step change nothing, as in the authors' code)
            or an unknown optimiser.

    Examples:
        >>> opt = ttt_optimizer([torch.nn.Parameter(torch.zeros(1))])
        >>> opt.param_groups[0]["lr"], opt.param_groups[0]["weight_decay"]
        (0.0005, 0.01)
        >>> sgd = OptimizerSettings(lr=0.1, optimizer="sgd", momentum=0.9)
        >>> type(ttt_optimizer([torch.nn.Parameter(torch.zeros(1))], sgd)).__name__
        'SGD'
    """
    params = list(params)
    lr, weight_decay = optim.lr, optim.weight_decay
    if not params:
        raise ValueError("ttt_optimizer: no trainable parameters (was the adapter added and activated?)")
    if not lr > 0:
        raise ValueError(f"ttt.lr: expected a positive learning rate, got {lr} (a zero rate changes nothing)")
    if weight_decay < 0:
        raise ValueError(f"ttt.weight_decay: expected a non-negative number, got {weight_decay}")
    if optim.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    if optim.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr, weight_decay=weight_decay, momentum=optim.momentum)
    raise ValueError(f"ttt.optimizer: expected one of {list(OPTIMIZERS)}, got {optim.optimizer!r}")


def check_no_language(batch: TensorDictBase, text: str = NO_LANGUAGE) -> None:
    """Raise unless every unit's instruction in ``batch`` is ``text``.

    Reads ``("unit", "language_instruction")`` (a string per unit).

    Raises:
        ValueError: the key is missing or some unit carries another instruction
            (the first one found is named).

    Examples:
        >>> from tensordict import TensorDict, NonTensorData
        >>> td = TensorDict(batch_size=[2, 3])
        >>> td[UNIT, INSTRUCTION_KEY] = NonTensorData("no lang", batch_size=[2, 3])
        >>> check_no_language(td)
        >>> td[UNIT, INSTRUCTION_KEY] = NonTensorData("lift the cube", batch_size=[2, 3])
        >>> check_no_language(td)
        Traceback (most recent call last):
        ...
        ValueError: TTT batch: ('unit', 'language_instruction') must be 'no lang' on every unit, found 'lift the cube'
    """
    key = (UNIT, INSTRUCTION_KEY)
    if key not in batch.keys(True):
        raise ValueError(f"TTT batch: no {key} entry; relabel the exploration with RelabelInstruction({text!r})")
    values = batch.get(key)
    flat = values.tolist() if hasattr(values, "tolist") else values
    stack = [flat]
    while stack:
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(item)
        elif item != text:
            raise ValueError(f"TTT batch: {key} must be {text!r} on every unit, found {item!r}")


class ObservationLossStepper(DefaultOptimizationStepper):
    """One optimiser step on ``loss_obs`` alone, recording which parameters got a gradient.

    Args:
        loss_components: the loss entries to back-propagate. Defaults to
            ``("loss_obs",)``.

    Attributes:
        grad_names: names (in the model given to :meth:`watch`) of the
            parameters that had a gradient at the last step, before the
            optimiser cleared them.
        history: per step, the back-propagated loss and the gradient norm
            before clipping.

    Raises:
        NonFiniteLossError: a non-finite loss, naming the step and the loss
            terms (nothing is stepped).
        RuntimeError: a loss component that the loss module does not return.

    Examples:
        >>> ObservationLossStepper().loss_components
        {'loss_obs'}
    """

    def __init__(self, loss_components: Sequence[str] = ("loss_obs",)) -> None:
        super().__init__(loss_components=list(loss_components))
        self.grad_names: list[str] = []
        self.history: list[dict[str, float]] = []
        self._named: list[tuple[str, nn.Parameter]] = []
        self.stopper: EarlyStopping | None = None

    def watch(self, model: nn.Module) -> None:
        """Record gradients of ``model``'s parameters (by name) at each step."""
        self._named = list(model.named_parameters())

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses = trainer.compute_loss(sub_batch)
        missing = sorted(self.loss_components - set(losses.keys()))
        if missing:
            raise RuntimeError(f"TTT: the loss module returned no {missing[0]!r}; it returned {sorted(losses.keys())}")
        loss = sum(losses.get(k) for k in sorted(self.loss_components))
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"TTT step {len(self.history) + 1}: non-finite {', '.join(sorted(self.loss_components))} "
                f"({float(loss.detach())}); no step taken"
            )
        loss.backward()
        self.grad_names = [n for n, p in self._named if p.grad is not None]
        params = [p for group in trainer.optimizer.param_groups for p in group["params"]]
        norm = nn.utils.clip_grad_norm_(params, trainer.clip_norm if trainer.clip_norm is not None else math.inf)
        trainer.optimizer.step()
        trainer.optimizer.zero_grad(set_to_none=True)
        self.history.append({"loss": float(loss.detach()), "grad_norm": float(norm)})
        losses = losses.detach()
        losses["grad_norm"] = torch.as_tensor(float(norm))
        if self.stopper is not None:
            self.stopper.after_step(trainer.loss_module, losses)
        return losses


def _measure_in_place(loss_module, windows: TensorDictBase) -> float:
    """``loss_obs`` on ``windows``, every submodule's train/eval mode as it was (TTT's modes are per submodule)."""
    # observation_loss switches the whole module to eval and back
    modes = {m: m.training for m in loss_module.modules()}
    try:
        return observation_loss(loss_module, windows)
    finally:
        for m, mode in modes.items():
            m.training = mode


def _put_back(params: Sequence[nn.Parameter], values: Sequence[torch.Tensor]) -> None:
    """Copy saved values into the parameters, in place (the optimiser keeps holding the same tensors)."""
    with torch.no_grad():
        for p, value in zip(params, values):
            p.copy_(value)


class AdaptationGuard:
    """Keeps an adaptation only where it lowered ``loss_obs`` on exploration windows it never trained or stopped on.

    Early stopping picks its step on its own held-out windows, so their loss after is biased low; the guard's
    windows are a further share of the scene's exploration that neither the optimiser nor early stopping read.
    Where the adapted weights' ``loss_obs`` on them is not below the pretrained weights', the trainable
    parameters are put back as they were before the first step (a fresh LoRA adapter: no change to the policy).

    Args:
        params: the trainable parameters.
        windows: the guard's windows.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import LossModule
        >>> class Fit(LossModule):
        ...     def __init__(self):
        ...         super().__init__(); self.w = torch.nn.Parameter(torch.zeros(1))
        ...     def forward(self, td):
        ...         return TensorDict(loss_obs=(self.w - td["y"]).pow(2).mean())
        >>> fit = Fit(); guard = AdaptationGuard([fit.w], TensorDict(y=torch.ones(4), batch_size=[4]))
        >>> guard.start(fit); _ = fit.w.data.fill_(2.5)  # an adaptation that made the guard's loss worse
        >>> guard.check(fit), guard.loss, float(fit.w)  # refused: the weights go back
        (False, [1.0, 2.25], 0.0)
    """

    def __init__(self, params: Sequence[nn.Parameter], windows: TensorDictBase) -> None:
        self.params = list(params)
        self.windows = windows
        self.loss: list[float] = []  # loss_obs on the guard's windows: before the first step, then after the last
        self.kept: bool | None = None
        self._start: list[torch.Tensor] = []

    def start(self, loss_module) -> None:
        """The guard's loss with the weights before any step; those weights kept to put back."""
        self.loss, self.kept = [_measure_in_place(loss_module, self.windows)], None
        self._start = [p.detach().clone() for p in self.params]

    def check(self, loss_module) -> bool:
        """Whether the adaptation is kept: its loss on the guard's windows below the start's (else undone)."""
        self.loss = self.loss[:1] + [_measure_in_place(loss_module, self.windows)]
        self.kept = self.loss[1] < self.loss[0]
        if not self.kept:
            _put_back(self.params, self._start)
        return self.kept


class EarlyStopping:
    """Stops TTT when ``loss_obs`` on held-out exploration windows stops improving, and keeps the best step.

    The validation windows come from the scene's own exploration (no expert data
    from the shifted scene); the trainable parameters of the best step (lowest
    validation loss, the pretrained start counted as step 0) are put back at the end.

    Args:
        params: the trainable parameters.
        windows: the held-out windows.
        patience: steps without a lower validation loss before stopping.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import LossModule
        >>> class Fit(LossModule):
        ...     def __init__(self):
        ...         super().__init__(); self.w = torch.nn.Parameter(torch.zeros(1))
        ...     def forward(self, td):
        ...         return TensorDict(loss_obs=(self.w - td["y"]).pow(2).mean())
        >>> fit = Fit(); val = TensorDict(y=torch.ones(4), batch_size=[4])
        >>> stop = EarlyStopping([fit.w], val, patience=1); stop.start(fit)
        >>> for w in (0.5, 2.5):  # better, then worse: stop, and go back to 0.5
        ...     _ = fit.w.data.fill_(w); stop.after_step(fit, TensorDict())
        >>> stop.stopped, stop.best_step, float(stop.restore() or fit.w)
        (True, 1, 0.5)
    """

    def __init__(self, params: Sequence[nn.Parameter], windows: TensorDictBase, patience: int = 2) -> None:
        if patience < 1:
            raise ValueError(f"ttt.patience: expected a positive integer, got {patience}")
        self.params = list(params)
        self.windows = windows
        self.patience = patience
        self.history: list[float] = []  # validation loss_obs: at the start, then after each step
        self.best_step = 0
        self.stopped = False
        self._best: list[torch.Tensor] = []

    def start(self, loss_module) -> None:
        """The validation loss before any step (the pretrained adapter's)."""
        self.history = [_measure_in_place(loss_module, self.windows)]
        self.best_step, self.stopped = 0, False
        self._best = [p.detach().clone() for p in self.params]

    def after_step(self, loss_module, losses: TensorDictBase) -> None:
        value = _measure_in_place(loss_module, self.windows)
        self.history.append(value)
        if value < self.history[self.best_step]:
            self.best_step = len(self.history) - 1
            self._best = [p.detach().clone() for p in self.params]
        elif len(self.history) - 1 - self.best_step >= self.patience:
            self.stopped = True

    def restore(self) -> None:
        """Put the best step's values back into the trainable parameters."""
        _put_back(self.params, self._best)


class TTTHook(TrainerHookBase):
    """Restricts a TorchRL ``Trainer`` to test-time training of the world model.

    Args:
        model: the network (or the loss module holding it): everything in it
            except the trainable set is frozen while the trainer runs.

    Keyword Args:
        mode: ``"lora"`` (train the active adapter of ``adapters``),
            ``"full"`` (every backbone weight: the paper's full fine-tuning
            comparison) or ``"obs_query"`` (only the world model's query
            embeddings, :data:`OBS_QUERY`). Defaults to ``"lora"``.
        adapters: the :class:`~worldagen_rl.models.adapters.AdapterManager`
            whose active adapter trains (``mode="lora"``).
        backbone: the module whose weights train in ``mode="full"``.
            Defaults to ``find_backbone(model)`` (or ``adapters.backbone``).
        windows: turns a collected batch of steps into the batch of unit
            windows the loss reads (``batch_process``); ``None`` when the
            collector yields windows already. Defaults to ``None``.
        instruction: the instruction every unit must carry. Defaults to
            :data:`~worldagen_rl.keys.NO_LANGUAGE`; ``None`` skips the check.
        val_fraction: share of the windows held out (the last ones: the last
            explorations') to stop early on (:class:`EarlyStopping`); ``0``
            trains on every window for every step. Defaults to ``0.0``.
        patience: early stopping's patience, in steps. Defaults to ``2``.
        guard_fraction: share of the windows (the very last ones, after early stopping's) that the
            :class:`AdaptationGuard` judges the adaptation on; ``0``: no guard. Defaults to ``0.0``.

    Attributes:
        trainable_names: the names of the parameters that train.
        timings: ``{"explore_s", "adapt_s"}`` wall seconds of the last run
            (collection plus window cutting, then the optimiser steps).
        stepper: the :class:`ObservationLossStepper` :meth:`make_trainer` uses.
        guard: the last run's :class:`AdaptationGuard` (``None`` without one).

    Examples:
        >>> net = torch.nn.Module(); net.backbone = torch.nn.Linear(2, 2); net.head = torch.nn.Linear(2, 1)
        >>> TTTHook(net, mode="full").trainable_names  # full fine-tuning: the backbone, never the head
        ['backbone.weight', 'backbone.bias']
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> TTTHook(WorldAgen(tiny(depth=1)), mode="obs_query").trainable_names  # the world model's queries alone
        ['obs_query', 'obs_query_pos']

        A whole LoRA adaptation is in the module docstring.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        mode: str = "lora",
        adapters: AdapterManager | None = None,
        backbone: nn.Module | None = None,
        windows: Callable[[TensorDictBase], TensorDictBase] | None = None,
        instruction: str | None = NO_LANGUAGE,
        val_fraction: float = 0.0,
        patience: int = 2,
        guard_fraction: float = 0.0,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"ttt.mode: expected one of {list(MODES)}, got {mode!r}")
        if mode == "lora" and (adapters is None or adapters.active is None):
            raise ValueError("TTTHook(mode='lora') needs an AdapterManager with an active adapter")
        if mode == "obs_query" and not any(n.rsplit(".", 1)[-1] in OBS_QUERY for n, _ in model.named_parameters()):
            raise ValueError("ttt.mode=obs_query: the model has no world-model query embeddings (obs_query); "
                             "was it trained with model.world_model=false?")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"ttt.val_fraction: expected a share in [0, 1), got {val_fraction}")
        if not 0.0 <= guard_fraction < 1.0 or val_fraction + guard_fraction >= 1.0:
            raise ValueError(f"ttt.guard_fraction: expected a share in [0, 1) leaving windows to train on beside "
                             f"ttt.val_fraction={val_fraction}, got {guard_fraction}")
        self.val_fraction, self.patience, self.guard_fraction = val_fraction, patience, guard_fraction
        self.guard: AdaptationGuard | None = None
        self.model = model
        self.mode = mode
        self.adapters = adapters
        if backbone is None:
            backbone = adapters.backbone if adapters is not None else find_backbone(model)
        self.backbone = backbone
        self.windows = windows
        self.instruction = instruction
        self.stepper = ObservationLossStepper()
        self.stepper.watch(model)
        self.timings = {"explore_s": 0.0, "adapt_s": 0.0}
        self.last_batch: TensorDictBase | None = None
        self._flags: dict[nn.Parameter, bool] | None = None
        self._t0 = self._t1 = 0.0

    # --------------------------------------------------------- what trains
    def trainable(self) -> list[nn.Parameter]:
        """The parameters that train: the active adapter's, every backbone weight, or the world model's queries."""
        if self.mode == "lora":
            return self.adapters.parameters(self.adapters.active)
        if self.mode == "obs_query":
            return [p for n, p in self.model.named_parameters() if n.rsplit(".", 1)[-1] in OBS_QUERY]
        return [p for n, p in self.backbone.named_parameters() if "lora_" not in n]

    @property
    def trainable_names(self) -> list[str]:
        ids = {id(p) for p in self.trainable()}
        return [n for n, p in self.model.named_parameters() if id(p) in ids]

    # ------------------------------------------------------------ trainer ops
    def setup(self) -> None:
        """Freeze all but the trainable set; eval mode except the backbone; start the clock."""
        if self._flags is None:
            self._flags = {p: p.requires_grad for p in self.model.parameters()}
        keep = {id(p) for p in self.trainable()}
        for p in self.model.parameters():
            p.requires_grad_(id(p) in keep)
        self.model.eval()
        self.backbone.train()
        self.timings = {"explore_s": 0.0, "adapt_s": 0.0}
        self._t0 = time.perf_counter()

    def make_windows(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch_process``: the collected steps -> windows of units; stops the exploration clock."""
        out = self.windows(batch) if self.windows is not None else batch
        self._t1 = time.perf_counter()
        self.timings["explore_s"] = self._t1 - self._t0
        return out

    def optim_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """``process_optim_batch``: every window, once checked for the no-language instruction."""
        stopper = self.stepper.stopper
        if stopper is not None and stopper.stopped:
            raise StopIteration  # the Trainer's way to end its optimisation steps early
        if stopper is not None or self.guard is not None:  # called before every step: the split is made once
            return self.last_batch
        if self.instruction is not None:
            check_no_language(batch, self.instruction)
        self.last_batch = batch
        # the windows are in exploration order: the guard takes the last explorations', early stopping the ones
        # before, the optimiser the rest
        total = batch.shape[0]
        guarded = max(1, round(self.guard_fraction * total)) if self.guard_fraction > 0 else 0
        held = max(1, round(self.val_fraction * total)) if self.val_fraction > 0 else 0
        if total - guarded - held < 1:
            raise ValueError(f"ttt.val_fraction, ttt.guard_fraction: {total} windows leave none to train on after "
                             f"holding out {held} and {guarded}; collect more (ttt.windows, ttt.explorations) or "
                             "lower them")
        train_end, val_end = total - guarded - held, total - guarded
        self.last_batch = batch[:train_end]
        if guarded:
            self.guard = AdaptationGuard(self.trainable(), batch[val_end:])
            self.guard.start(self._loss_module)
        if held:
            self.stepper.stopper = EarlyStopping(self.trainable(), batch[train_end:val_end], self.patience)
            self.stepper.stopper.start(self._loss_module)
        return self.last_batch

    def stop_clock(self) -> None:
        """``post_steps``: the best step's weights back (early stopping), then the guard's verdict; the clock stops."""
        if self.stepper.stopper is not None:
            self.stepper.stopper.restore()
        if self.guard is not None:
            self.guard.check(self._loss_module)
        self.timings["adapt_s"] = time.perf_counter() - self._t1

    def teardown(self) -> None:
        """``shutdown``: give back every ``requires_grad`` flag; the model ends in eval mode."""
        if self._flags is not None:
            for p, flag in self._flags.items():
                p.requires_grad_(flag)
            self._flags = None
        self.model.eval()

    def register(self, trainer: Trainer, name: str = "ttt") -> None:
        trainer.register_op("setup", self.setup)
        trainer.register_op("batch_process", self.make_windows)
        trainer.register_op("process_optim_batch", self.optim_batch)
        trainer.register_op("post_steps", self.stop_clock)
        trainer.register_op("shutdown", self.teardown)
        trainer.register_module(name, self)

    def state_dict(self) -> dict:
        return {"mode": self.mode, "timings": dict(self.timings)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.timings = dict(state_dict.get("timings", self.timings))

    # ---------------------------------------------------------------- driving
    def make_trainer(
        self,
        collector,
        loss_module,
        *,
        total_frames: int,
        steps: int = 1,
        optim: OptimizerSettings = OptimizerSettings(),
        logger=None,
    ) -> Trainer:
        """A ``Trainer`` over ``collector`` with this hook and an :class:`ObservationLossStepper`.

        Args:
            collector: yields the exploration batch (``total_frames`` frames in all).
            loss_module: returns ``loss_obs`` (``WorldAgenLoss``).

        Keyword Args:
            total_frames: frames the collector yields (one batch: one adaptation).
            steps: optimiser steps over all windows. Defaults to ``1``.
            optim: the optimiser and the gradient-norm clip (:func:`ttt_optimizer`). Defaults to
                ``OptimizerSettings()``, the recipe's.
            logger: a TorchRL logger, or ``None``.
        """
        if int(steps) != steps or steps < 1:
            raise ValueError(f"ttt.steps: expected a positive integer, got {steps!r}")
        trainer = Trainer(
            collector=collector,
            total_frames=total_frames,
            frame_skip=1,
            optim_steps_per_batch=int(steps),
            loss_module=loss_module,
            optimizer=ttt_optimizer(self.trainable(), optim),
            optimization_stepper=self.stepper,
            logger=logger,
            clip_grad_norm=True,
            clip_norm=optim.clip_grad,
            progress_bar=False,
            save_trainer_interval=10**12,
            log_interval=10**12,
        )
        self._loss_module = loss_module
        self.stepper.stopper = None
        self.guard = None
        self.register(trainer)
        return trainer

    def run_steps(
        self,
        loss_module,
        windows: TensorDictBase,
        *,
        steps: int = 1,
        optim: OptimizerSettings = OptimizerSettings(),
    ) -> list[dict[str, float]]:
        """Adapt on ``windows`` already built (a one-batch data source stands in for the collector).

        Returns:
            per step, the loss and the gradient norm before clipping.
        """
        saved, self.windows = self.windows, None
        try:
            trainer = self.make_trainer(
                _OneBatch(windows), loss_module, total_frames=windows.numel(), steps=steps, optim=optim,
            )
            start = len(self.stepper.history)
            try:
                trainer.train()
            finally:
                self.teardown()
        finally:
            self.windows = saved
        return self.stepper.history[start:]


class _OneBatch:
    """A data source yielding one ready batch (windows built elsewhere), collector-shaped for ``Trainer``."""

    init_random_frames = 0

    def __init__(self, batch: TensorDictBase) -> None:
        self.batch = batch

    def __iter__(self):
        yield self.batch

    def shutdown(self) -> None:
        pass
