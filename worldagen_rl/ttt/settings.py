"""What a TTT run is given and what it gives back: its settings, its parts, one scene's result.

* :class:`TTTSettings`: the recipe's ``ttt`` group as plain values (its preset applied), its optimiser as one
  record (:attr:`TTTSettings.optim`, a :class:`~worldagen_rl.ttt.hook.OptimizerSettings`);
* :class:`TTTParts`: the model and the factories the loop (:func:`~worldagen_rl.ttt.loop.run_scenes`) needs from
  the rest of the toolkit: :func:`~worldagen_rl.ttt.parts.ttt_parts` builds them from a recipe, tests build
  small ones by hand;
* :class:`SceneResult`: the before/after figures of one scene, named by :func:`scene_name`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torch import nn

from worldagen_rl.recipe import TTTConfig, TTT_PRESETS, recipe_dict
from worldagen_rl.ttt.adapt import AdaptationReport
from worldagen_rl.ttt.explore import ExplorationWindows
from worldagen_rl.ttt.hook import OptimizerSettings

__all__ = ["SceneResult", "TTTParts", "TTTSettings", "scene_name"]


@dataclass(frozen=True)
class TTTSettings(TTTConfig):
    """The ``ttt`` group of a recipe, as plain values: the fields and defaults of
    :class:`worldagen_rl.recipe.TTTConfig`, read from a resolved recipe.

    Examples:
        >>> from worldagen_rl.recipe import load_recipe
        >>> s = TTTSettings.from_recipe(load_recipe(None, ["ttt.rank=16"]))
        >>> s.rank, s.lr, s.steps, s.val_fraction, s.windows
        (16, 0.0005, 10, 0.25, 10)
        >>> s.optim == OptimizerSettings()
        True
    """

    @property
    def optim(self) -> OptimizerSettings:
        """The optimiser settings of the run (its ``lr``, ``weight_decay``, ``clip_grad``, ``optimizer``,
        ``momentum``), as one record."""
        return OptimizerSettings(**{f.name: getattr(self, f.name) for f in dataclasses.fields(OptimizerSettings)})

    @classmethod
    def from_recipe(cls, cfg) -> TTTSettings:
        """The recipe's ``ttt`` group, with its preset's values (``ttt.preset``) applied."""
        values = recipe_dict(cfg.ttt)  # TTTConfig's fields, which are this class's
        return cls(**{**values, **TTT_PRESETS.get(values["preset"], {})})


@dataclass
class TTTParts:
    """What the TTT loop needs from the rest of the toolkit.

    Attributes:
        model: the pretrained ``WorldAgen`` (adapted in place, restored after each scene).
        make_loss: ``make_loss(model) -> LossModule`` returning ``loss_obs``
            (called after the adapter is added, so the loss sees its parameters).
        windows: ``windows(count) -> ExplorationWindows``: cuts the exploration
            batch into ``count`` no-language windows per trajectory, with
            pretraining's ``TrajectoryUnits`` and the step transforms the
            exploration env has not applied already.
        explore_env: ``explore_env(task, scene, seed, count) -> (env, actor)``: the
            scene's env batched over ``count`` explorations (seeded from ``seed``)
            and the pretrained actor acting in it (for the policy kinds).
        heldout: ``heldout(task, scene, seed) -> TensorDict | None``: unit windows
            of shifted expert trajectories, for the world-model loss and the frame grid.
        rollouts: ``rollouts(task, scene, seed) -> TensorDict | None``: unit windows of the
            pretrained policy's own frames in the scene (what it sees when it acts), cut before
            any adaptation: the second held-out world-model figure (``world_model_loss_rollouts``).
            ``None``: not measured.
        evaluate: ``evaluate(task, scene, seed) -> dict`` with ``success``,
            ``success_low``, ``success_high``, ``episodes``, ``chain_length``:
            the policy's evaluation in the scene, with the model as it is now.
        tasks: the env names to adapt on.
        action_key: where the actor writes the action that the noise perturbs.
        adapter_dir: the folder of the scenes' adapters: ``worldagen ttt`` saves them in the
            policy folder's ``adapters/``, so that they travel with the policy
            (``None``: ``<out>/adapters``).
        calibration: ``calibration(task, units) -> [[error, ...], ...]``: the policy's live
            world-model errors (:func:`~worldagen_rl.ttt.detect.live_errors`) over the first
            ``units`` units of in-distribution episodes (unshifted validation scenes), one list
            per episode; what ``ttt.trigger=auto`` calibrates its detector on.
        probe: ``probe(task, scene, seed, units) -> [[error, ...], ...]``: the same in the scene,
            over ``ttt.explorations`` episodes of its own seeds: what ``auto`` judges the scene on.
        evaluate_online: ``evaluate_online(task, scene, seed, wrap) -> dict``: ``evaluate``'s
            episodes (the same seeds) with the acting policy passed through ``wrap`` first
            (``ttt.online``: :class:`~worldagen_rl.ttt.online.OnlineAdaptation`).

    Examples:
        :func:`~worldagen_rl.ttt.parts.ttt_parts` builds them from a recipe; ``tests/ttt/test_loop.py`` builds
        small ones by hand (a toy env, a tiny model) and runs :func:`~worldagen_rl.ttt.loop.run_scenes` on them.
    """

    model: nn.Module
    make_loss: Callable[[nn.Module], Any]
    windows: Callable[[int], ExplorationWindows]
    explore_env: Callable[[str, Any, int, int], tuple[Any, Any]]
    heldout: Callable[[str, Any, int], TensorDictBase | None]
    evaluate: Callable[[str, Any, int], dict]
    tasks: list[str]
    action_key: Any = "action"
    adapter_dir: Path | None = None  # where each scene's adapter is saved (None: <out>/adapters)
    calibration: Callable[[str, int], list[list[float]]] | None = None
    probe: Callable[[str, Any, int, int], list[list[float]]] | None = None
    evaluate_online: Callable[[str, Any, int, Callable], dict] | None = None
    rollouts: Callable[[str, Any, int], TensorDictBase | None] | None = None
    #: where each scene's figures before TTT are kept for other runs of the same policy and scenes (the TTT
    #: ablations' variants, never / always / auto, online): ``<before_dir>/<scene>-<before_key>.json``; ``None``: not kept
    before_dir: Path | None = None
    before_key: str = ""
    #: the policy's :attr:`~worldagen_rl.policy.WorldAgenPolicy.weights_digest`, which every kept result and saved
    #: adapter is bound to; empty: the digest of :attr:`model`'s state dict as the run starts
    policy_digest: str = ""
    #: the recipe's values outside ``ttt`` that kept results may depend on (:func:`~worldagen_rl.ttt.identity.recipe_values`), flat
    recipe: dict[str, Any] = field(default_factory=dict)

    def adapter_path(self, out: Path, name: str) -> Path:
        """Where adapter ``name`` (:func:`~worldagen_rl.ttt.identity.adapter_name`) is saved: :attr:`adapter_dir`, else ``<out>/adapters``."""
        return (self.adapter_dir or out / "adapters") / f"{name}.safetensors"


@dataclass
class SceneResult:
    """Before/after figures of one scene.

    Examples:
        >>> figures = {"success": 0.5, "world_model_loss": 0.01}
        >>> r = SceneResult("Lift-0-mass2-seed0", "robosuite/Lift", {"mass": 2.0}, 0, "lora",
        ...                 figures, figures, AdaptationReport("lora", windows=36, steps=1))
        >>> r.to_dict()["shift"], r.to_dict()["adaptation"]["windows"]
        ({'mass': 2.0}, 36)
    """

    scene: str
    task: str
    shift: dict[str, float]
    seed: int
    mode: str
    before: dict[str, Any]
    after: dict[str, Any]
    adaptation: AdaptationReport
    adapter_file: str | None = None
    triggered: bool = True
    detection: dict | None = None
    online: dict | None = None
    adapter_sha256: str | None = None  # io.sha256_file of adapter_file, as saved

    def to_dict(self) -> dict:
        return {
            "scene": self.scene,
            "task": self.task,
            "shift": self.shift,
            "seed": self.seed,
            "mode": self.mode,
            "before": self.before,
            "after": self.after,
            "explore_s": round(self.adaptation.explore_s, 3),
            "adapt_s": round(self.adaptation.adapt_s, 3),
            "adaptation": self.adaptation.to_dict(),
            "adapter_file": self.adapter_file,
            "adapter_sha256": self.adapter_sha256,
            "triggered": self.triggered,
            "detection": self.detection,
            "online": self.online,
        }


def scene_name(task: str, index: int, shift: dict[str, float], seed: int) -> str:
    """A file-safe, readable scene name (no ``.``: it also names the scene's LoRA adapter).

    Examples:
        >>> scene_name("robosuite/Lift", 0, {"mass": 2.0, "light": 0.25}, 1)
        'Lift-0-mass2-light0p25-seed1'
    """
    parts = "-".join(f"{k}{v:.3g}".replace(".", "p") for k, v in shift.items()) or "none"
    return f"{task.rsplit('/', 1)[-1]}-{index}-{parts}-seed{seed}".replace(" ", "")

