"""``WorldAgenPolicy``: a trained WorldAgen as one artifact, a folder a person can read and hand on.

Everything acting needs lives in the policy, never in a recipe: the model and
its config (the unit layout ``n``, ``m``, ``units`` and the causal rule
included), the state and action statistics, the instruction vocabulary and
text encoder, the cameras and image size, and the adapters TTT made. The
policy builds its own stacks from them:

* :meth:`~WorldAgenPolicy.env_transforms`: what an env's steps go through
  before the actor (action scaling, state normalisation, instruction
  encoding, :class:`~worldagen_rl.transforms.UnitHistory`);
* :meth:`~WorldAgenPolicy.actor` / :meth:`~WorldAgenPolicy.executor`: the
  cached actor and the chunk executor that plays its chunks;
* :meth:`~WorldAgenPolicy.window_transforms`: store or exploration windows
  to units (a :class:`WindowPipeline`, for pretraining and TTT).

A policy folder (:meth:`~WorldAgenPolicy.save_pretrained`; every checkpoint
of a run is one)::

    config.json          the model's WorldAgenConfig (unit layout included)
    model.safetensors    the weights
    stats.json           state and action statistics (min, max, mean, std)
    vocabulary.json      the instructions and the text encoder's local path
    recipe.yaml          the training recipe, for provenance only
    README.md            a generated model card
    adapters/<scene>.safetensors   LoRA adapters (TTT), optional

:meth:`~WorldAgenPolicy.from_pretrained` never unpickles (JSON and
safetensors only) and checks every file: a missing file, a wrong, missing or
extra tensor is one :class:`~worldagen_rl.errors.CheckpointError` naming it.

Examples:
    >>> import tempfile
    >>> from worldagen_rl.models import WorldAgen
    >>> from worldagen_rl.models.config import tiny
    >>> stats = {"observation/state": {s: torch.zeros(7) for s in ("min", "mean")}
    ...          | {"max": torch.ones(7), "std": torch.ones(7)}}
    >>> stats["action"] = {"min": -torch.ones(7), "max": torch.ones(7), "mean": torch.zeros(7), "std": torch.ones(7)}
    >>> model = WorldAgen(tiny(instruction_dim=3, depth=1, width=32, heads=2, kv_heads=2, head_dim=16))
    >>> policy = WorldAgenPolicy(model, stats=stats, vocabulary=["lift"])
    >>> folder = policy.save_pretrained(tempfile.mkdtemp())
    >>> again = WorldAgenPolicy.from_pretrained(folder)
    >>> again.config == policy.config, again.vocabulary
    (True, ['lift', 'no lang'])
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from worldagen_rl.errors import CheckpointError
from worldagen_rl.io import sha256_file, tensor_digest
from worldagen_rl.keys import ACTION_KEY, CAMERA_KEYS, EXECUTED_ACTION_KEY, NO_LANGUAGE, STATE_KEY

#: the files every policy folder has (the others are optional)
POLICY_FILES = ("config.json", "model.safetensors", "stats.json", "vocabulary.json")
ADAPTERS = "adapters"


@dataclass
class WindowPipeline:
    """Windows of steps ``[B, L]`` -> units, in order: the context's actions, scaling, instructions, units.

    Pretraining runs :attr:`context` on each store's windows before they are
    concatenated (the stores' action keys may differ), then the rest; TTT runs
    :attr:`step_transforms` on held-out episodes and its exploration's windows
    re-encode only the relabelled instruction (:attr:`encode`).

    Examples:
        >>> from worldagen_rl.transforms import TrajectoryUnits
        >>> pipe = WindowPipeline(context=None, scaling=[], encode=None, units=TrajectoryUnits(1, 5, 3))
        >>> pipe.units.num_units, pipe.step_transforms
        (3, [])
    """

    context: Any  # ContextActions (None: the windows' actions as they are)
    scaling: list
    encode: Any  # EncodeInstruction
    units: Any  # TrajectoryUnits

    @property
    def step_transforms(self) -> list:
        """Everything before the units, in order (step-level: any batch shape)."""
        return [t for t in (self.context, *self.scaling, self.encode) if t is not None]

    def __call__(self, windows):
        for transform in self.step_transforms:
            windows = transform(windows)
        return self.units(windows)


def instruction_vocabulary(instructions) -> list[str]:
    """The instructions a policy encodes: the training ones and TTT's relabel ``"no lang"``, sorted.

    Examples:
        >>> instruction_vocabulary(["stack", "lift", "stack"])
        ['lift', 'no lang', 'stack']
    """
    return sorted(set(instructions) | {NO_LANGUAGE})


def _stats_to_json(stats: dict) -> dict:
    return {k: {s: v.tolist() for s, v in d.items() if torch.is_tensor(v)} for k, d in stats.items()}


def _stats_from_json(data: dict) -> dict:
    return {k: {s: torch.tensor(v) for s, v in d.items()} for k, d in data.items()}


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file (a policy folder holds {', '.join(POLICY_FILES)})")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path}: unreadable ({err})") from None


def rollout_windows(rollouts: list, n: int, m: int, units: int, causal: bool = False):
    """Cut finished rollouts (step TensorDicts ``[T]``) into windows of ``units`` whole units each.

    Windows start at the episode's unit boundaries ``0, N, 2N, ...`` and are
    as long as :func:`~worldagen_rl.transforms.window_length` says; windows
    that would run past an episode's end are dropped.

    Examples:
        >>> from tensordict import TensorDict
        >>> episode = TensorDict({"x": torch.arange(40)}, [40])
        >>> rollout_windows([episode], n=1, m=5, units=3).shape  # windows of 20 steps, from steps 0 and 11
        torch.Size([2, 20])
    """
    from worldagen_rl.transforms.units import unit_start, window_length

    length = window_length(n, m, units, causal=causal)
    windows = []
    for rollout in rollouts:
        first = 0
        while True:
            start = int(unit_start(torch.tensor(first), n, m))
            if start + length > rollout.shape[0]:
                break
            windows.append(rollout[start : start + length])
            first += units
    return torch.stack(windows) if windows else None


class WorldAgenPolicy:
    """A trained WorldAgen with all it needs to act, train on and adapt: see the module's docstring.

    Args:
        model: the :class:`~worldagen_rl.models.WorldAgen` (its config holds the unit layout,
            the cameras and the image size).

    Keyword Args:
        stats: per key (``"observation/state"``, ``"action"``), ``min``, ``max``, ``mean`` and
            ``std`` tensors (the stores' :func:`~worldagen_rl.train.factory.merged_stats`).
        vocabulary: the training instructions (``"no lang"``, TTT's relabel, is added).
        text_encoder: the encoder built already (pretraining needs its size before the
            model exists); ``None``: built from ``config.text_encoder``.
        text_encoder_path: the local folder of a CLIP or MiniLM text encoder.
        recipe: the training recipe (provenance: written to ``recipe.yaml``, never read to act).
        folder: where it was loaded from (``None``: built in memory).

    Examples:
        See the module's docstring; ``policy.executor()`` is what acts in
        ``TransformedEnv(env, policy.env_transforms())``.
    """

    def __init__(self, model, *, stats: dict, vocabulary, text_encoder=None, text_encoder_path: str | None = None,
                 recipe: dict | None = None, folder: str | Path | None = None):
        from worldagen_rl.models.text import make_text_encoder

        self.model = model
        self.stats = {k: {s: torch.as_tensor(v) for s, v in d.items()} for k, d in stats.items()}
        self.vocabulary = instruction_vocabulary(vocabulary)
        self.text_encoder_path = text_encoder_path
        self.text_encoder = text_encoder if text_encoder is not None else make_text_encoder(
            self.config.text_encoder, vocabulary=self.vocabulary, path=text_encoder_path)
        if self.text_encoder.dim != self.config.instruction_dim:
            raise CheckpointError(f"WorldAgenPolicy: the {self.config.text_encoder} text encoder of {len(self.vocabulary)} "
                                  f"instructions gives {self.text_encoder.dim}-d embeddings; the model reads "
                                  f"instruction_dim={self.config.instruction_dim}")
        self.recipe = recipe
        self.folder = Path(folder) if folder is not None else None
        self._weights_digest: str | None = None

    # -- what the policy is ------------------------------------------------------
    @property
    def config(self):
        """The model's :class:`~worldagen_rl.models.config.WorldAgenConfig`."""
        return self.model.config

    @property
    def weights_digest(self) -> str:
        """The sha256 of the weights: of ``model.safetensors`` as loaded, or of the tensors held in memory.

        What every cached result and adapter is keyed on: retrain a folder in
        place and its old figures no longer match. A policy loaded from a
        folder gives its file's digest, fixed at load (adapters put on top do
        not change it); one built in memory gives that of its current state dict.
        """
        if self._weights_digest is None:
            return tensor_digest(self.model.state_dict())
        return self._weights_digest

    @property
    def cameras(self) -> list[str]:
        return list(self.config.cameras)

    def __repr__(self) -> str:
        c = self.config
        return (f"WorldAgenPolicy(n={c.n}, m={c.m}, units={c.units}, causal={c.causal}, cameras={self.cameras}, "
                f"image_size={c.image_size}, world_model={c.world_model}, instructions={len(self.vocabulary)}, "
                f"parameters={self.model.num_parameters()})")

    # -- its stacks ------------------------------------------------------------------
    def scaling_transforms(self, *, env: bool, executed: bool = False) -> list:
        """Arm actions to [-1, 1] from the stores' min/max and the state to zero mean, unit std.

        On an env (``env=True``) the action scaling runs in reverse: the policy
        acts in the scaled space and the env receives its own units. On windows,
        ``executed=True`` scales ``"executed_action"`` with the labels' statistics too.
        """
        from worldagen_rl.transforms.scaling import StateNormalization, action_scaling

        keys = [ACTION_KEY, EXECUTED_ACTION_KEY] if executed else [ACTION_KEY]
        return [
            action_scaling(self.stats) if env else action_scaling(self.stats, in_keys=keys, in_keys_inv=[]),
            StateNormalization.from_stats(self.stats),
        ]

    def history(self, history: int | None = None) -> int:
        """Past units kept when acting: ``history`` (checked), or ``units - 1``."""
        if history is None:
            return self.config.units - 1
        if not 0 <= history < self.config.units:
            raise ValueError(f"history: the policy reads contexts of {self.config.units} units; "
                             f"expected 0..{self.config.units - 1} past units, got {history}")
        return history

    def env_transforms(self, *, history: int | None = None, sliding: bool = False):
        """The transforms between an env and :meth:`actor`: scaling, instruction encoding, unit history.

        Args:
            history: past units kept (``None``: ``units - 1``).
            sliding: the unit grid starts at the current step (re-planning inside a unit).
        """
        from torchrl.envs import Compose

        from worldagen_rl.transforms.history import UnitHistory
        from worldagen_rl.transforms.instruction import EncodeInstruction

        c = self.config
        return Compose(
            *self.scaling_transforms(env=True),
            EncodeInstruction(self.text_encoder),
            UnitHistory(c.n, c.m, self.history(history), causal=c.causal, cameras=self.cameras,
                        anchor="current" if sliding else "episode"),
        )

    def actor(self, *, world_step: bool = True, cache: bool = True, approximate_slide: bool = False):
        """The acting :class:`~worldagen_rl.models.actor.WorldAgenActor` (no world step without a world head)."""
        return self.model.actor(world_step=world_step and self.config.world_model, cache=cache,
                                approximate_slide=approximate_slide)

    def executor(self, *, replan_interval: int | None = None, temporal_ensemble: float | None = None,
                 world_step: bool = True, approximate_slide: bool = False):
        """The actor wrapped to play its chunks (:class:`~worldagen_rl.transforms.UnitChunkExecutor`).

        Re-planning inside a unit (``replan_interval < m`` or a temporal ensemble)
        slides the unit grid every step, so nothing of the context can be cached
        (and ``approximate_slide``, which keeps the cache of a full context, is refused).
        """
        from worldagen_rl.transforms.multistep import UnitChunkExecutor

        c = self.config
        cache = not self.sliding(replan_interval, temporal_ensemble)
        return UnitChunkExecutor(self.actor(world_step=world_step, cache=cache, approximate_slide=approximate_slide),
                                 n=c.n, m=c.m, replan_interval=replan_interval, temporal_ensemble=temporal_ensemble)

    def sliding(self, replan_interval: int | None = None, temporal_ensemble: float | None = None) -> bool:
        """Whether acting this way re-plans inside a unit (the grid then starts at the current step)."""
        return (replan_interval or self.config.m) < self.config.m or temporal_ensemble is not None

    def window_transforms(self, *, context_actions: str = "labels", random_start: bool = False) -> WindowPipeline:
        """Windows of steps to units, as pretraining and TTT cut them.

        Args:
            context_actions: the context's past actions (``"labels"`` or ``"executed"``,
                :class:`~worldagen_rl.transforms.context.ContextActions`).
            random_start: start each window's unit grid at a random step.
        """
        from worldagen_rl.transforms.context import ContextActions
        from worldagen_rl.transforms.instruction import EncodeInstruction
        from worldagen_rl.transforms.units import TrajectoryUnits

        c = self.config
        return WindowPipeline(
            context=ContextActions(context_actions),
            scaling=self.scaling_transforms(env=False, executed=context_actions == "executed"),
            encode=EncodeInstruction(self.text_encoder),
            units=TrajectoryUnits(c.n, c.m, c.units, causal=c.causal, random_start=random_start),
        )

    def world_model_error(self, rollouts: list, *, return_grid: bool = False):
        """The world model's unweighted pixel MSE on units cut from finished rollouts (the env's own frames).

        Teacher-forced: the rollouts hold the observations the env gave and the
        actions that were executed (the env transforms' keys, already scaled).

        Returns:
            ``(error, figure)``: the MSE (``None`` when no whole window fits, or the
            model has no world head) and, with ``return_grid``, a matplotlib figure of
            real and predicted next frames of the primary camera (else ``None``).
        """
        from worldagen_rl.objectives import WorldAgenLoss
        from worldagen_rl.objectives.loss import observation_loss
        from worldagen_rl.transforms.units import TrajectoryUnits

        model, c = self.model, self.config
        if not c.world_model:
            return None, None
        keep = [ACTION_KEY, STATE_KEY, "step_count", "instruction_embedding", "language_instruction",
                *[CAMERA_KEYS[cam] for cam in self.cameras]]
        batch = rollout_windows([r.select(*keep, strict=False) for r in rollouts], c.n, c.m, c.units, c.causal)
        if batch is None:
            return None, None
        units = TrajectoryUnits(c.n, c.m, c.units, causal=c.causal)(batch)
        was_training = model.training
        model.eval()
        with torch.no_grad():
            units = model(units)  # once: the loss reuses these predictions, the grid shows them
        model.train(was_training)
        error = observation_loss(WorldAgenLoss(model), units, batch_size=max(len(units), 1), scale=c.obs_weight)
        if not return_grid:
            return error, None
        return error, self._frame_grid(units, error)

    def _frame_grid(self, units, error: float):
        """Real and predicted next frames of the primary camera (``units`` hold the model's predictions)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from worldagen_rl.models.heads import unpatchify

        cam, c = self.cameras[0], self.config
        real = units.get(("unit", "target", cam))[:, :, 0].flatten(0, 1)  # [W*N, 3, H, W] uint8
        pred = unpatchify(units.get(("unit", "pred", cam))[:, :, 0].flatten(0, 1), c.patch_size, c.image_size).clamp(0, 1)
        shown = min(6, real.shape[0])
        fig, axes = plt.subplots(2, shown, figsize=(1.6 * shown, 3.4), squeeze=False)
        for i in range(shown):
            axes[0, i].imshow(real[i].permute(1, 2, 0).numpy())
            axes[1, i].imshow(pred[i].permute(1, 2, 0).numpy())
            axes[0, i].set_axis_off()
            axes[1, i].set_axis_off()
        axes[0, 0].set_title("real next frame", fontsize=8, loc="left")
        axes[1, 0].set_title(f"predicted (MSE {error:.4f})", fontsize=8, loc="left")
        fig.tight_layout()
        return fig

    def acting_copy(self) -> WorldAgenPolicy:
        """The same policy with a CPU copy of the current weights in eval mode (evaluation during training).

        Acting never touches the training model's device, mode or graph.
        """
        from worldagen_rl.models import WorldAgen

        model = WorldAgen(self.config)
        model.load_state_dict({k: v.detach().cpu() for k, v in self.model.state_dict().items()}, strict=True)
        model.eval()
        return WorldAgenPolicy(model, stats=self.stats, vocabulary=self.vocabulary, text_encoder=self.text_encoder,
                               text_encoder_path=self.text_encoder_path, recipe=self.recipe, folder=self.folder)

    # -- adapters -------------------------------------------------------------------------
    def adapter_file(self, adapter: str | Path) -> Path:
        """The file of an adapter: a path to a ``.safetensors`` file, or a name in ``adapters/``."""
        path = Path(adapter)
        if path.suffix == ".safetensors" or path.is_file():
            if not path.is_file():
                raise CheckpointError(f"{path}: no such adapter file")
            return path
        if self.folder is None:
            raise CheckpointError(f"adapter {adapter!r}: a policy built in memory has no adapters/ folder; give a file")
        file = self.folder / ADAPTERS / f"{adapter}.safetensors"
        if not file.is_file():
            names = sorted(p.stem for p in (self.folder / ADAPTERS).glob("*.safetensors"))
            raise CheckpointError(f"{file}: no adapter {adapter!r} in the policy (it has: {', '.join(names) or 'none'})")
        return file

    def load_adapter(self, adapter: str | Path):
        """Put a saved LoRA adapter on the backbone and activate it; returns the ``AdapterManager``."""
        from worldagen_rl.ttt.adapters import AdapterManager

        manager = AdapterManager(self.model)
        manager.load(self.adapter_file(adapter))
        return manager

    # -- the folder ------------------------------------------------------------------
    def card(self, *, step: int | None = None, figures: dict | None = None) -> str:
        """A short model card (``README.md``): the task, the data, the steps, the measured success if known."""
        c, r = self.config, self.recipe or {}
        env = r.get("env", {})
        tasks = env.get("tasks") or ([env["name"]] if env.get("name") else [])
        data = r.get("data", {})
        lines = ["# WorldAgen policy", "",
                 f"- tasks: {', '.join(tasks) or 'not recorded'}",
                 f"- data: {data.get('store') or 'not recorded'}"
                 + (f" ({data['episodes']} demonstrations collected)" if data.get("episodes") else ""),
                 f"- training: {step if step is not None else 'unknown'} steps"
                 + (f" of {r['train']['steps']}" if r.get("train", {}).get("steps") else "")
                 + (f", seed {r['train']['seed']}" if r.get("train", {}).get("seed") is not None else ""),
                 f"- units: n={c.n}, m={c.m}, {c.units} per context, causal={c.causal}; cameras {', '.join(self.cameras)} "
                 f"at {c.image_size} px; world model {'on' if c.world_model else 'off'}; "
                 f"{self.model.num_parameters():,} parameters"]
        if figures and figures.get("episodes"):
            lines.append(f"- success: {100 * figures['success']:.1f}% [{100 * figures['success_low']:.1f}, "
                         f"{100 * figures['success_high']:.1f}] (Wilson 95%) over {figures['episodes']} "
                         "episodes, measured during training on validation scenes")
        else:
            lines.append("- success: not measured when this folder was written (run `worldagen eval eval.policy=DIR`)")
        lines += ["", "Load it with `WorldAgenPolicy.from_pretrained(DIR)`; `recipe.yaml` is the training recipe, "
                      "kept for provenance only.", ""]
        return "\n".join(lines)

    def metadata_files(self, *, step: int | None = None, figures: dict | None = None) -> dict[str, Any]:
        """The folder's files besides the weights: ``{name: JSON data or text}``."""
        files: dict[str, Any] = {
            "config.json": self.config.to_dict(),
            "stats.json": _stats_to_json(self.stats),
            "vocabulary.json": {"instructions": self.vocabulary, "text_encoder": self.config.text_encoder,
                                "text_encoder_path": self.text_encoder_path},
            "README.md": self.card(step=step, figures=figures),
        }
        if self.recipe is not None:
            from omegaconf import OmegaConf

            files["recipe.yaml"] = OmegaConf.to_yaml(OmegaConf.create(self.recipe))
        return files

    def save_pretrained(self, folder: str | Path, *, step: int | None = None, figures: dict | None = None) -> Path:
        """Write the policy folder (replacing the files it names; adapters loaded from a folder are copied)."""
        from safetensors.torch import save_file

        from worldagen_rl.io import write_atomic

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        save_file(state, str(folder / "model.safetensors"))
        for name, data in self.metadata_files(step=step, figures=figures).items():
            write_atomic(folder / name, data if isinstance(data, str) else json.dumps(data, indent=1))
        if self.folder is not None and (self.folder / ADAPTERS).is_dir() and self.folder.resolve() != folder.resolve():
            shutil.copytree(self.folder / ADAPTERS, folder / ADAPTERS, dirs_exist_ok=True)
        return folder

    @classmethod
    def from_pretrained(cls, folder: str | Path, *, text_encoder_path: str | None = None,
                        map_location: str = "cpu") -> WorldAgenPolicy:
        """Load a policy folder (a checkpoint of a run is one), every file checked.

        Args:
            text_encoder_path: the text encoder's local folder on this machine
                (``None``: the one saved in ``vocabulary.json``).

        Raises:
            CheckpointError: a missing or unreadable file, a config that does not
                check, weights that do not match it (the file and tensors named).
        """
        from worldagen_rl.models import WorldAgen
        from worldagen_rl.models.config import WorldAgenConfig
        from worldagen_rl.train.checkpoint import load_model_state, load_state_strict

        folder = Path(folder)
        if not folder.is_dir():
            raise CheckpointError(f"{folder}: no such policy folder")
        if (folder / LEGACY_FILE).is_file():
            raise CheckpointError(f"{folder}: a checkpoint of the layout before policy folders ({LEGACY_FILE}); "
                                  "convert it: WorldAgenPolicy.from_legacy_checkpoint(folder).save_pretrained(new_folder)")
        try:
            config = WorldAgenConfig.from_dict(_read_json(folder / "config.json"))
        except (ValueError, TypeError) as err:
            raise CheckpointError(f"{folder / 'config.json'}: {err}") from None
        stats_data = _read_json(folder / "stats.json")
        vocab = _read_json(folder / "vocabulary.json")
        for file, data, keys in ((folder / "stats.json", stats_data, ("observation/state", "action")),
                                 (folder / "vocabulary.json", vocab, ("instructions",))):
            lacking = [k for k in keys if not isinstance(data, dict) or k not in data]
            if lacking:
                raise CheckpointError(f"{file}: no {lacking[0]!r} key")
        if vocab.get("text_encoder", config.text_encoder) != config.text_encoder:
            raise CheckpointError(f"{folder / 'vocabulary.json'}: text encoder {vocab['text_encoder']!r}, but "
                                  f"config.json has {config.text_encoder!r}")
        model = WorldAgen(config)
        load_state_strict(model, load_model_state(folder), folder / "model.safetensors")
        model.to(map_location).eval()
        recipe = None
        if (folder / "recipe.yaml").is_file():
            from omegaconf import OmegaConf

            recipe = OmegaConf.to_container(OmegaConf.load(folder / "recipe.yaml"))
        policy = cls(model, stats=_stats_from_json(stats_data), vocabulary=vocab["instructions"],
                     text_encoder_path=text_encoder_path or vocab.get("text_encoder_path"), recipe=recipe, folder=folder)
        policy._weights_digest = sha256_file(folder / "model.safetensors")
        return policy

    @classmethod
    def from_legacy_checkpoint(cls, folder: str | Path, *, text_encoder_path: str | None = None) -> WorldAgenPolicy:
        """A checkpoint written before policy folders existed (``worldagen.json`` beside the weights, the recipe
        as ``config.json``), as a policy: its model config, stats, vocabulary and recipe, the weights strictly.

        ``save_pretrained`` it to act with it from today's ``eval.policy``; the
        unit layout's causal rule, not in that file, comes from its recipe.
        """
        from worldagen_rl.models import WorldAgen
        from worldagen_rl.models.config import WorldAgenConfig
        from worldagen_rl.train.checkpoint import load_model_state, load_state_strict

        folder = Path(folder)
        meta, recipe = _read_json(folder / LEGACY_FILE), _read_json(folder / "config.json")
        lacking = [k for k in ("model", "vocabulary", "stats") if not isinstance(meta, dict) or k not in meta]
        if lacking or not isinstance(recipe, dict) or "model" not in recipe:
            raise CheckpointError(f"{folder}: not a checkpoint of the layout before policy folders "
                                  f"({LEGACY_FILE} with model, vocabulary and stats, the recipe as config.json)")
        fields = dict(meta["model"])
        fields.setdefault("causal", recipe["model"].get("causal", WorldAgenConfig.causal))
        try:
            config = WorldAgenConfig.from_dict(fields)
        except (ValueError, TypeError) as err:
            raise CheckpointError(f"{folder / LEGACY_FILE}: model: {err}") from None
        model = WorldAgen(config)
        load_state_strict(model, load_model_state(folder), folder / "model.safetensors")
        # that schema's null model keys meant "the preset's value": the model's own, which today's recipe names
        recipe["model"] = {k: fields.get(k) if v is None and k in fields else v for k, v in recipe["model"].items()}
        return cls(model.eval(), stats=_stats_from_json(meta["stats"]), vocabulary=meta["vocabulary"],
                   text_encoder_path=text_encoder_path or recipe["model"].get("text_encoder_path"), recipe=recipe)


#: what a checkpoint of the layout before policy folders holds beside its weights
LEGACY_FILE = "worldagen.json"

__all__ = ["POLICY_FILES", "WindowPipeline", "WorldAgenPolicy", "instruction_vocabulary", "rollout_windows"]
