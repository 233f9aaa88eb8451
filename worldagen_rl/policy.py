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
    trained_on.json      the envs (tasks) it was trained on: {"envs": [...]}
    manifest.json        the sha256 of every file above (written last)
    recipe.yaml          the training recipe, for provenance only
    README.md            a generated model card
    adapters/<scene>--<settings12>.safetensors   LoRA adapters (TTT), optional

:meth:`~WorldAgenPolicy.from_pretrained` never unpickles (JSON and
safetensors only) and checks every file: a missing file, a wrong, missing or
extra tensor is one :class:`~worldagen_rl.errors.CheckpointError` naming it;
a file that does not match its digest in ``manifest.json`` (flipped bits, a
``vocabulary.json`` from another folder) and statistics that are not finite or
not the model's sizes are one :class:`~worldagen_rl.errors.PolicyFolderError`
(exit 2) naming the file. The manifest covers every top-level file but the
card and the recipe, which people edit; ``adapters/`` carry their own digest
and are bound to the weights (:attr:`~WorldAgenPolicy.weights_digest`), and a
checkpoint's ``training_state/`` is the run's, not the policy's. A folder from
before manifests loads with a one-line notice;
:meth:`~WorldAgenPolicy.add_manifest` (``worldagen manifest DIR``) migrates it.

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
import math
import re
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import ModelCard, ModelCardData
from safetensors.torch import save

from worldagen_rl import hub
from worldagen_rl.data.lerobot import CAMERA_FEATURES
from worldagen_rl.errors import CheckpointError, PolicyFolderError
from worldagen_rl.io import load_model_state, load_state_strict, sha256_file, tensor_digest, write_atomic
from worldagen_rl.keys import ACTION_KEY, CAMERA_KEYS, EXECUTED_ACTION_KEY, NO_LANGUAGE, STATE_KEY
from worldagen_rl.models import WorldAgen
from worldagen_rl.models.adapters import AdapterManager, push_adapter
from worldagen_rl.models.config import WorldAgenConfig
from worldagen_rl.models.heads import unpatchify
from worldagen_rl.models.text import make_text_encoder
from worldagen_rl.objectives.loss import WorldAgenLoss
from worldagen_rl.objectives.world_error import WorldModelError, error_unit, world_model_error
from worldagen_rl.transforms.context import ContextActions
from worldagen_rl.transforms.history import UnitHistory
from worldagen_rl.transforms.instruction import EncodeInstruction
from worldagen_rl.transforms.multistep import UnitChunkExecutor
from worldagen_rl.transforms.scaling import StateNormalization, action_scaling
from worldagen_rl.transforms.units import TrajectoryUnits, unit_start, window_length

#: the files every policy folder has (the others are optional)
POLICY_FILES = ("config.json", "model.safetensors", "stats.json", "vocabulary.json")
ADAPTERS = "adapters"
#: the sha256 of every other top-level file of the folder, written after them
MANIFEST = "manifest.json"
#: the envs (tasks) the policy was trained on
TRAINED_ON = "trained_on.json"
#: the files the manifest leaves out: the card and the recipe are edited by people (and itself)
UNSEALED = ("README.md", "recipe.yaml", MANIFEST)
_MANIFEST_FORMAT = "worldagen_rl.policy-manifest/1"
#: a TTT adapter's file stem: ``<scene>--<settings12>``, the 12-hex digest of the settings that made it
_ADAPTER_STEM = re.compile(r"(?P<scene>.+)--[0-9a-f]{12}")
#: ``config.json``'s ``type``, as LeRobot's ``PreTrainedConfig`` writes a policy's (its choice name)
LEROBOT_TYPE = "worldagen"
#: the keys of ``config.json`` that are LeRobot's layout, not :class:`~worldagen_rl.models.config.WorldAgenConfig` fields
LEROBOT_KEYS = ("type", "input_features", "output_features")


def lerobot_layout(config) -> dict:
    """LeRobot's view of a model config: its ``type`` and the ``input_features`` / ``output_features`` it reads and writes.

    Each feature is ``{"type": FeatureType, "shape": [...]}`` under LeRobot's key
    (``lerobot/configs/policies.py``, ``PreTrainedConfig``; the keys are
    ``lerobot/utils/constants.py``'s, the cameras those our LeRobot datasets use).
    ``config.json`` holds it beside the model's fields; :meth:`WorldAgenPolicy.from_pretrained`
    checks that it agrees with them.

    Examples:
        >>> from worldagen_rl.models.config import tiny
        >>> layout = lerobot_layout(tiny(cameras=("image",), image_size=32))
        >>> layout["type"], layout["input_features"]["observation.images.image"], layout["output_features"]
        ('worldagen', {'type': 'VISUAL', 'shape': [3, 32, 32]}, {'action': {'type': 'ACTION', 'shape': [7]}})
    """
    inputs = {"observation.state": {"type": "STATE", "shape": [config.state_dim]}}
    if config.vector_dim:
        inputs["observation.environment_state"] = {"type": "ENV", "shape": [config.vector_dim]}
    for cam in config.cameras:
        inputs[CAMERA_FEATURES[cam]] = {"type": "VISUAL", "shape": [3, config.image_size, config.image_size]}
    return {"type": LEROBOT_TYPE, "input_features": inputs,
            "output_features": {"action": {"type": "ACTION", "shape": [config.action_dim]}}}


def read_config(file: Path) -> WorldAgenConfig:
    """``config.json``: the model's fields, and LeRobot's layout where the folder has it (older ones do not)."""
    data = _read_json(file)
    if not isinstance(data, dict):
        raise CheckpointError(f"{file}: expected a JSON object of WorldAgenConfig fields")
    layout = {k: data.pop(k) for k in LEROBOT_KEYS if k in data}
    try:
        config = WorldAgenConfig.from_dict(data)
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{file}: {err}") from None
    for key, expected in lerobot_layout(config).items():
        if key in layout and layout[key] != expected:
            raise CheckpointError(f"{file}: {key}: {json.dumps(layout[key])}, but the model's fields give "
                                  f"{json.dumps(expected)}")
    return config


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


def folder_manifest(folder: str | Path) -> dict:
    """The manifest of a policy folder as it is on disk: the sha256 of each top-level file but :data:`UNSEALED`.

    Subfolders are left out: ``adapters/`` carry their own digest and binding,
    a checkpoint's ``training_state/`` is the run's. :meth:`WorldAgenPolicy.save_pretrained`
    (and every checkpoint, through :meth:`WorldAgenPolicy.metadata_files`) writes it after the other files.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "stats.json").write_text("{}"); _ = (folder / "README.md").write_text("# card")
        >>> folder_manifest(folder)["files"]
        {'stats.json': '44136fa355b3678a1146ad16f7e8649e94fb4fc21fe77e8310c060f61caaff8a'}
    """
    folder = Path(folder)
    files = {p.name: sha256_file(p) for p in sorted(folder.iterdir())
             if p.is_file() and p.name not in UNSEALED and not p.name.startswith(".")}
    return {"format": _MANIFEST_FORMAT, "files": files}


def check_manifest(folder: str | Path) -> dict[str, str] | None:
    """Check every file ``manifest.json`` lists against its sha256; returns ``{file: sha256}``, ``None`` without one.

    The files the policy is read from (:data:`POLICY_FILES`, and ``trained_on.json``
    where it exists) must be listed.

    Raises:
        PolicyFolderError: one line naming the file that is missing, unlisted or altered
            (or the manifest, when it is not one).
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        return None
    data = _read_json(path)
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise PolicyFolderError(f"{path}: not a policy manifest (expected {{\"files\": {{name: sha256}}}})")
    for name in (*POLICY_FILES, TRAINED_ON):
        if name not in files and (name in POLICY_FILES or (folder / name).is_file()):
            raise PolicyFolderError(f"{folder / name}: not listed in {MANIFEST}, so it cannot be checked "
                                    "(the folder was changed after it was written)")
    for name, digest in files.items():
        file = folder / name
        if Path(name).name != name or name in UNSEALED:
            raise PolicyFolderError(f"{path}: lists {name!r}, which is not a file of the folder it seals")
        if not file.is_file():
            raise PolicyFolderError(f"{file}: no such file (listed in {MANIFEST})")
        actual = sha256_file(file)
        if actual != digest:
            raise PolicyFolderError(f"{file}: sha256 {actual[:12]}, but {MANIFEST} records {digest[:12]}: the file "
                                    "was altered or comes from another policy folder")
    return files


#: the statistics the policy's scaling reads, and the config field each one's length must match
_STATS_SIZES = {"observation/state": "state_dim", "action": "action_dim"}


def _check_stats(file: Path, data: dict, config) -> None:
    """Statistics the scaling can use: finite numbers, one per state or action dimension."""
    for key, field in _STATS_SIZES.items():
        stats, size = data[key], getattr(config, field)
        if not isinstance(stats, dict):
            raise PolicyFolderError(f"{file}: {key}: expected min, max, mean and std lists, got {type(stats).__name__}")
        for stat in ("min", "max", "mean", "std"):
            values = stats.get(stat)
            if values is None:
                raise PolicyFolderError(f"{file}: {key}.{stat}: missing")
            if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                       for v in values):
                raise PolicyFolderError(f"{file}: {key}.{stat}: expected a list of numbers")
            bad = next((i for i, v in enumerate(values) if not math.isfinite(v)), None)
            if bad is not None:
                raise PolicyFolderError(f"{file}: {key}.{stat}[{bad}]: {values[bad]}; expected finite numbers")
            if len(values) != size:
                raise PolicyFolderError(f"{file}: {key}.{stat}: {len(values)} values, but config.json has "
                                        f"{field}={size}")


def recipe_envs(recipe: dict | None) -> list[str] | None:
    """The envs a training recipe names (``env.tasks``, else ``[env.name]``), ``None`` when it names none.

    Examples:
        >>> recipe_envs({"env": {"name": "gym/FetchReach", "tasks": []}}), recipe_envs({"train": {}})
        (['gym/FetchReach'], None)
    """
    env = (recipe or {}).get("env") or {}
    envs = list(env.get("tasks") or ([env["name"]] if env.get("name") else []))
    return envs or None


def _read_trained_on(file: Path) -> list[str]:
    data = _read_json(file)
    envs = data.get("envs") if isinstance(data, dict) else None
    if not isinstance(envs, list) or not envs or not all(isinstance(e, str) and e for e in envs):
        raise PolicyFolderError(f"{file}: envs: expected a non-empty list of env names")
    return envs


def adapter_scene(stem: str) -> str:
    """The scene an adapter's file stem names: ``<scene>`` of ``<scene>--<settings12>``, else the stem (legacy).

    Examples:
        >>> adapter_scene("lift_mass2--0123456789ab"), adapter_scene("lift_mass2")
        ('lift_mass2', 'lift_mass2')
    """
    match = _ADAPTER_STEM.fullmatch(stem)
    return match["scene"] if match else stem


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
        trained_on: the envs (tasks) it was trained on (``None``: the recipe's ``env.tasks``
            or ``env.name``, if it has a recipe).

    Examples:
        See the module's docstring; ``policy.executor()`` is what acts in
        ``TransformedEnv(env, policy.env_transforms())``.
    """

    def __init__(self, model, *, stats: dict, vocabulary, text_encoder=None, text_encoder_path: str | None = None,
                 recipe: dict | None = None, folder: str | Path | None = None, trained_on: Sequence[str] | None = None):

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
        #: the envs (tasks) it was trained on; ``None``: not recorded
        self.trained_on = list(trained_on) if trained_on is not None else recipe_envs(recipe)
        self._weights_digest: str | None = None
        #: the file of the adapter :meth:`load_adapter` put on last (``None``: none)
        self.adapter_path: Path | None = None
        #: the Hub repository and commit :meth:`from_pretrained` read the folder at (``None``: a local folder)
        self.hub_source: hub.HubSource | None = None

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
        c = self.config
        cache = not self.sliding(replan_interval, temporal_ensemble)
        return UnitChunkExecutor(self.actor(world_step=world_step, cache=cache, approximate_slide=approximate_slide),
                                 n=c.n, m=c.m, replan_interval=replan_interval, temporal_ensemble=temporal_ensemble)

    def sliding(self, replan_interval: int | None = None, temporal_ensemble: float | None = None) -> bool:
        """Whether acting this way re-plans inside a unit (the grid then starts at the current step)."""
        return (replan_interval or self.config.m) < self.config.m or temporal_ensemble is not None

    def unit_grid(self, units: int | None = None, *, random_start: bool = False) -> TrajectoryUnits:
        """The policy's unit cutter: its ``n``, ``m`` and causal rule over ``units`` units (default its context's).

        The one place a :class:`~worldagen_rl.transforms.units.TrajectoryUnits` is built from the
        policy's layout: :meth:`window_transforms` (from a store), :meth:`heldout_transforms` (held out)
        and :meth:`world_model_error` (finished rollouts) cut with it; acting keeps units with
        :meth:`env_transforms`.
        """
        c = self.config
        return TrajectoryUnits(c.n, c.m, c.units if units is None else units, causal=c.causal,
                               random_start=random_start)

    def window_transforms(self, *, context_actions: str = "labels", random_start: bool = False) -> WindowPipeline:
        """Windows of steps from a store to units, as pretraining (and TTT's exploration) cut them.

        Args:
            context_actions: the context's past actions (``"labels"`` or ``"executed"``,
                :class:`~worldagen_rl.transforms.context.ContextActions`).
            random_start: start each window's unit grid at a random step.
        """
        return WindowPipeline(
            context=ContextActions(context_actions),
            scaling=self.scaling_transforms(env=False, executed=context_actions == "executed"),
            encode=EncodeInstruction(self.text_encoder),
            units=self.unit_grid(random_start=random_start),
        )

    def heldout_transforms(self, *, context_actions: str = "labels") -> WindowPipeline:
        """Held-out episodes to units (TTT's world-model figures): :meth:`window_transforms` on a fixed grid.

        The held-out figure must be the same windows in every run and every variant, whatever grid
        pretraining sampled (``data.random_start``), so each episode is cut on its own unit grid.
        """
        return self.window_transforms(context_actions=context_actions, random_start=False)

    def world_model_error(self, rollouts: list, *, return_grid: bool = False) -> tuple[WorldModelError, Any]:
        """The world model's unweighted pixel MSE on units cut from finished rollouts (the env's own frames).

        Teacher-forced: the rollouts hold the observations the env gave and the
        actions that were executed (the env transforms' keys, already scaled).
        The measure is :func:`~worldagen_rl.objectives.world_error.world_model_error`'s,
        in :meth:`error_unit` (the JSON results keep ``.value`` under ``world_model_error``).

        Returns:
            ``(error, figure)``: the :class:`~worldagen_rl.objectives.world_error.WorldModelError`
            (its value ``None`` when no whole window fits, or the model has no world head) and, with
            ``return_grid``, a matplotlib figure of real and predicted next frames of the primary
            camera (else ``None``).
        """
        model, c = self.model, self.config
        if not c.world_model:
            return WorldModelError(None, self.error_unit()), None
        keep = [ACTION_KEY, STATE_KEY, "step_count", "instruction_embedding", "language_instruction",
                *[CAMERA_KEYS[cam] for cam in self.cameras]]
        batch = rollout_windows([r.select(*keep, strict=False) for r in rollouts], c.n, c.m, c.units, c.causal)
        if batch is None:
            return WorldModelError(None, self.error_unit()), None
        units = self.unit_grid()(batch)
        was_training = model.training
        model.eval()
        with torch.no_grad():
            units = model(units)  # once: the loss reuses these predictions, the grid shows them
        model.train(was_training)
        error = world_model_error(WorldAgenLoss(model), units, batch_size=max(len(units), 1))
        if not return_grid:
            return error, None
        return error, self._frame_grid(units, error.value)

    def error_unit(self, *, weighted: bool = False) -> str:
        """The unit of this policy's world-model error: the pixel MSE, or (``weighted``) ``loss_obs``.

        :func:`~worldagen_rl.objectives.world_error.error_unit` with the policy's ``obs_weight`` and
        ``obs_norm``: what every report of its world-model error names in its header.
        """
        c = self.config
        return error_unit(weight=c.obs_weight if weighted else None, obs_norm=c.obs_norm)

    def _frame_grid(self, units, error: float):
        """Real and predicted next frames of the primary camera (``units`` hold the model's predictions)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt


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
        model = WorldAgen(self.config)
        model.load_state_dict({k: v.detach().cpu() for k, v in self.model.state_dict().items()}, strict=True)
        model.eval()
        return WorldAgenPolicy(model, stats=self.stats, vocabulary=self.vocabulary, text_encoder=self.text_encoder,
                               text_encoder_path=self.text_encoder_path, recipe=self.recipe, folder=self.folder,
                               trained_on=self.trained_on)

    # -- adapters -------------------------------------------------------------------------
    def adapter_file(self, adapter: str | Path, *, also: Sequence[str | Path] = ()) -> Path:
        """The file of an adapter: a path to a ``.safetensors`` file, or a name in ``adapters/`` (then in ``also``).

        TTT saves each scene's adapter as ``<scene>--<settings12>.safetensors`` (the
        12-hex digest of the settings that made it; before that, ``<scene>.safetensors``),
        so one scene may have several. A name is looked up in the policy's
        ``adapters/``, then in each folder of ``also``, the first folder with a match winning:

        * a file whose stem is the name exactly is the adapter;
        * else the adapters whose scene (the stem before ``--<settings12>``) is the name:
          exactly one is the adapter; several are refused in one line listing them
          (give the full name, e.g. ``eval.adapter=lift_mass2--0123456789ab``);
        * none, in any folder: one line listing the adapters that exist.

        Raises:
            CheckpointError: the file or name is not there, or the name is ambiguous.
        """
        path = Path(adapter)
        if path.suffix == ".safetensors" or path.is_file():
            if not path.is_file():
                raise CheckpointError(f"{path}: no such adapter file")
            return path
        if self.folder is None and not also:
            raise CheckpointError(f"adapter {adapter!r}: a policy built in memory has no adapters/ folder; give a file")
        name = str(adapter)
        folders = ([self.folder / ADAPTERS] if self.folder is not None else []) + [Path(f) for f in also]
        for folder in folders:
            exact = folder / f"{name}.safetensors"
            if exact.is_file():
                return exact
            scene = sorted(p for p in folder.glob("*.safetensors") if adapter_scene(p.stem) == name)
            if len(scene) == 1:
                return scene[0]
            if scene:
                raise CheckpointError(f"{folder}: {len(scene)} adapters of the scene {name!r} "
                                      f"({', '.join(p.stem for p in scene)}); give the full name of one, "
                                      f"e.g. {scene[0].stem}")
        names = sorted({p.stem for folder in folders for p in folder.glob("*.safetensors")})
        raise CheckpointError(f"{folders[0] / (name + '.safetensors')}: no adapter {name!r} in the policy "
                              f"(it has: {', '.join(names) or 'none'})")

    def load_adapter(self, adapter: str | Path):
        """Put a saved LoRA adapter on the backbone and activate it; returns the ``AdapterManager``.

        ``adapter`` is resolved by :meth:`adapter_file`. The adapter must be bound to
        this policy's weights (:attr:`weights_digest`): one made on another policy,
        even of the same shapes, is refused in one line; one from before bindings
        loads with a one-line notice.
        """
        manager = AdapterManager(self.model)
        file = self.adapter_file(adapter)
        manager.load(file, base_digest=self.weights_digest)
        self.adapter_path = file
        return manager

    # -- the folder ------------------------------------------------------------------
    def card_metadata(self, *, figures: dict | None = None, license: str | None = None) -> dict:
        """The card's front matter, as the Hub reads it: library, license, ``pipeline_tag``, tags, datasets, figures.

        Tags are ``robotics``, ``world-model``, ``worldagen`` and the envs it was
        trained on (:func:`~worldagen_rl.hub.tag`); ``datasets`` the trajectory
        stores of its recipe (``data.store``); the measured success (``figures``, as
        :meth:`card` takes them) is a ``model-index`` entry.

        Args:
            license: the card's license. Defaults to :data:`~worldagen_rl.hub.DEFAULT_LICENSE`
                (``"mit"``, the toolkit's own).
        """
        envs = self.trained_on or []
        store = ((self.recipe or {}).get("data") or {}).get("store")
        meta: dict[str, Any] = {
            "library_name": hub.LIBRARY_NAME, "license": license or hub.DEFAULT_LICENSE, "pipeline_tag": "robotics",
            "tags": ["robotics", "world-model", "worldagen", *dict.fromkeys(hub.tag(e) for e in envs)],
        }
        if store:
            meta["datasets"] = [str(store)]
        if figures and figures.get("episodes"):
            scenes = ", ".join(envs) or "not recorded"
            meta["model-index"] = [{"name": f"WorldAgen policy ({scenes})", "results": [{
                "task": {"type": "robotics", "name": "manipulation"},
                "dataset": {"type": "+".join(envs) or "unknown", "name": f"validation scenes of {scenes}"},
                "metrics": [{"type": "success_rate", "value": round(float(figures["success"]), 4),
                             "name": f"success (Wilson 95% [{figures['success_low']:.3f}, "
                                     f"{figures['success_high']:.3f}], {figures['episodes']} episodes)"}],
            }]}]
        return meta

    def card(self, *, step: int | None = None, figures: dict | None = None, license: str | None = None) -> str:
        """A short model card (``README.md``): the Hub's front matter (:meth:`card_metadata`), then the task,
        the data, the steps, the measured success if known."""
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
        lines += ["", "Load it with `WorldAgenPolicy.from_pretrained(DIR)` (from the Hub: `from_pretrained(\"user/repo\", "
                      "revision=COMMIT)`); `recipe.yaml` is the training recipe, kept for provenance only.", ""]
        return hub.front_matter(self.card_metadata(figures=figures, license=license), "\n".join(lines))

    def metadata_files(self, *, step: int | None = None, figures: dict | None = None,
                       license: str | None = None) -> dict[str, Any]:
        """The folder's files besides the weights: ``{name: JSON data or text}``.

        ``config.json`` is the model's config with LeRobot's layout beside it
        (:func:`lerobot_layout`); ``README.md`` the card of :meth:`card`.

        ``manifest.json``'s value is :func:`folder_manifest`, a callable of the
        folder: whoever writes the folder (:meth:`save_pretrained`, a checkpoint's
        :func:`~worldagen_rl.train.checkpoint.save_checkpoint`) calls it once every
        other file is written, and writes what it returns.
        """
        files: dict[str, Any] = {
            "config.json": {"type": LEROBOT_TYPE, **self.config.to_dict(),
                            **{k: v for k, v in lerobot_layout(self.config).items() if k != "type"}},
            "stats.json": _stats_to_json(self.stats),
            "vocabulary.json": {"instructions": self.vocabulary, "text_encoder": self.config.text_encoder,
                                "text_encoder_path": self.text_encoder_path},
            "README.md": self.card(step=step, figures=figures, license=license),
        }
        if self.trained_on is not None:
            files[TRAINED_ON] = {"envs": self.trained_on}
        if self.recipe is not None:
            from omegaconf import OmegaConf

            files["recipe.yaml"] = OmegaConf.to_yaml(OmegaConf.create(self.recipe))
        files[MANIFEST] = folder_manifest
        return files

    def save_pretrained(self, folder: str | Path, *, step: int | None = None, figures: dict | None = None,
                        license: str | None = None) -> Path:
        """Write the policy folder (replacing the files it names; adapters loaded from a folder are copied).

        Every file is written whole (through a temporary file), ``manifest.json`` last.
        ``license`` is the card's (:meth:`card_metadata`).
        """
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        write_atomic(folder / "model.safetensors", save(state))
        files = self.metadata_files(step=step, figures=figures, license=license)
        for name, data in sorted(files.items(), key=lambda item: callable(item[1])):  # the manifest last
            data = data(folder) if callable(data) else data
            write_atomic(folder / name, data if isinstance(data, str) else json.dumps(data, indent=1))
        if self.folder is not None and (self.folder / ADAPTERS).is_dir() and self.folder.resolve() != folder.resolve():
            shutil.copytree(self.folder / ADAPTERS, folder / ADAPTERS, dirs_exist_ok=True)
        return folder

    def hub_folder(self, folder: str | Path, *, license: str | None = None, step: int | None = None,
                   figures: dict | None = None) -> Path:
        """Lay out in ``folder`` (new or empty) what :meth:`push_to_hub` uploads, and return it.

        A policy built in memory is :meth:`save_pretrained` there (``license``, ``step``
        and ``figures`` go to its card). One loaded from a folder is that folder as it is
        on disk, checked against its manifest first: the files the manifest lists, the
        card and the recipe, ``adapters/``; not a checkpoint's ``training_state/`` nor
        files the manifest does not seal. Its card is uploaded as it is, but for the
        front matter: ``license`` replaces the card's, and a card written before front
        matter gets :meth:`card_metadata`'s.

        Raises:
            PolicyFolderError: the folder has no manifest (``worldagen manifest DIR`` writes
                one), or a file does not match it.
        """
        folder = Path(folder)
        if folder.exists() and any(folder.iterdir()):
            raise CheckpointError(f"{folder}: not empty; the folder a push uploads is laid out in a new one")
        if self.folder is None:
            return self.save_pretrained(folder, step=step, figures=figures, license=license)
        digests = check_manifest(self.folder)
        if digests is None:
            raise PolicyFolderError(f"{self.folder}: no {MANIFEST}, so its files could not be checked after a "
                                    f"download; `worldagen manifest {self.folder}` writes one")
        names = [*digests, MANIFEST, *(n for n in UNSEALED if n != MANIFEST and (self.folder / n).is_file())]
        files = {name: self.folder / name for name in names}
        adapters = self.folder / ADAPTERS
        if adapters.is_dir():
            files |= {p.relative_to(self.folder).as_posix(): p for p in sorted(adapters.rglob("*"))
                      if p.is_file() and not any(part.startswith(".") for part in p.relative_to(adapters).parts)}
        folder.mkdir(parents=True, exist_ok=True)
        card = ModelCard(files["README.md"].read_text()) if "README.md" in files else None
        if card is not None and (not card.data.to_dict() or license not in (None, card.data.license)):
            del files["README.md"]
            if not card.data.to_dict():
                card.data = ModelCardData(**self.card_metadata(license=license))
            card.data.license = license or card.data.license
            write_atomic(folder / "README.md", str(card))
        hub.stage(files, folder)
        return folder

    def push_to_hub(self, repo_id: str, *, license: str | None = None, branch: str | None = None,
                    commit_message: str | None = None, private: bool | None = None, token: str | None = None,
                    create_pr: bool = False, step: int | None = None, figures: dict | None = None):
        """Upload the policy to the Hub repository ``repo_id`` (created if need be), as one commit.

        The repository then holds exactly :meth:`hub_folder`'s files: the policy folder
        as :meth:`save_pretrained` wrote it (one built in memory is written first).
        ``WorldAgenPolicy.from_pretrained(repo_id, revision=info.oid)`` loads it back,
        every file checked against the manifest.

        Returns:
            ``huggingface_hub``'s ``CommitInfo`` (``.oid``: the commit's sha; ``.commit_url``).
        """
        with tempfile.TemporaryDirectory() as tmp:
            folder = self.hub_folder(Path(tmp) / "policy", license=license, step=step, figures=figures)
            return hub.upload(folder, repo_id, branch=branch, commit_message=commit_message, private=private,
                              token=token, create_pr=create_pr)

    def push_adapter_to_hub(self, adapter: str | Path, repo_id: str, *, base: str | None = None,
                            license: str | None = None, branch: str | None = None, commit_message: str | None = None,
                            private: bool | None = None, token: str | None = None, create_pr: bool = False):
        """Upload one of the policy's adapters alone, with a card naming this policy as its base.

        Args:
            adapter: an adapter file, or a name in ``adapters/`` (:meth:`adapter_file`).
            repo_id: the adapter's repository.
            base: how the card and the peft copy's ``base_model_name_or_path`` name the base
                policy. Defaults to ``None``: the repository (and commit) it was loaded from,
                else its folder.

        The adapter must be bound to this policy's weights (:attr:`weights_digest`).
        See :func:`~worldagen_rl.models.adapters.push_adapter` for what is uploaded.
        """
        src = self.hub_source
        name = base or (src.repo_id if src is not None else str(self.folder or "a policy built in memory"))
        revision = src.revision if src is not None and base in (None, src.repo_id) else None
        return push_adapter(self.adapter_file(adapter), repo_id, base=name, base_revision=revision,
                            base_digest=self.weights_digest, license=license, branch=branch,
                            commit_message=commit_message, private=private, token=token, create_pr=create_pr)

    @classmethod
    def add_manifest(cls, folder: str | Path) -> bool:
        """Migrate a policy folder written before manifests: record what it is, so that every later load checks it.

        The folder is loaded first (every check of :meth:`from_pretrained`); then the
        envs it was trained on are written to ``trained_on.json`` (from ``recipe.yaml``,
        when it names them and the file is not there), and ``manifest.json`` last. A
        folder that has a manifest is verified against it and left as it is.
        ``worldagen manifest DIR`` runs this.

        Returns:
            whether a manifest was written (``False``: the folder had one, and it checks).

        Examples:
            >>> import tempfile
            >>> from worldagen_rl.models import WorldAgen
            >>> from worldagen_rl.models.config import tiny
            >>> stats = {k: {"min": -torch.ones(7), "max": torch.ones(7), "mean": torch.zeros(7), "std": torch.ones(7)}
            ...          for k in ("observation/state", "action")}
            >>> model = WorldAgen(tiny(instruction_dim=3, depth=1, width=32, heads=2, kv_heads=2, head_dim=16))
            >>> policy = WorldAgenPolicy(model, stats=stats, vocabulary=["lift"], recipe={"env": {"name": "robosuite/Lift"}})
            >>> folder = policy.save_pretrained(tempfile.mkdtemp())
            >>> WorldAgenPolicy.add_manifest(folder)  # save_pretrained wrote one already
            False
            >>> (folder / "manifest.json").unlink(); (folder / "trained_on.json").unlink()  # as an old folder
            >>> WorldAgenPolicy.add_manifest(folder), json.loads((folder / "trained_on.json").read_text())
            (True, {'envs': ['robosuite/Lift']})
        """
        folder = Path(folder)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the notice of a folder without a manifest: this writes one
            policy = cls.from_pretrained(folder)
        if (folder / MANIFEST).is_file():
            return False
        if policy.trained_on is not None and not (folder / TRAINED_ON).is_file():
            write_atomic(folder / TRAINED_ON, json.dumps({"envs": policy.trained_on}, indent=1))
        write_atomic(folder / MANIFEST, json.dumps(folder_manifest(folder), indent=1))
        return True

    @classmethod
    def from_pretrained(cls, folder: str | Path, *, revision: str | None = None, cache_dir: str | Path | None = None,
                        token: str | None = None, text_encoder_path: str | None = None,
                        map_location: str = "cpu") -> WorldAgenPolicy:
        """Load a policy folder (a checkpoint of a run is one), or a Hub repository's, every file checked.

        Args:
            folder: a policy folder, or a Hub repository id ``"user/repo"`` (where no
                folder of that name exists, or ``revision`` is given).
            revision: the Hub commit to load (a branch or tag is resolved, and the commit
                it gave logged). Defaults to ``None`` (``main``).
            cache_dir: the Hub cache. Defaults to ``None`` (``HF_HUB_CACHE``).
            token: a Hub token for a private repository. Defaults to ``None`` (the saved login).
            text_encoder_path: the text encoder's local folder on this machine
                (``None``: the one saved in ``vocabulary.json``).

        A repository is fetched into the Hub cache (``HF_HUB_OFFLINE=1``: read from
        it) and its snapshot checked exactly as a local folder; :attr:`hub_source`
        records the repository and the commit it was read at.

        A folder without ``manifest.json`` (written before manifests) loads with a
        one-line notice, its files unchecked, and the envs it was trained on read
        from ``recipe.yaml``; :meth:`add_manifest` migrates it.

        Raises:
            CheckpointError: a missing or unreadable file, a config that does not
                check, weights that do not match it (the file and tensors named),
                a repository or revision not on the Hub or in its cache.
            PolicyFolderError: a file that does not match ``manifest.json``, statistics
                that are not finite or not the model's sizes (the file and key named).
        """
        source = None
        if hub.is_repo_id(folder) and (revision is not None or not Path(folder).is_dir()):
            folder, source = hub.download(str(folder), revision=revision, cache_dir=cache_dir, token=token)
        elif revision is not None:
            raise CheckpointError(f"{folder}: revision={revision!r} is for a Hub repository id (user/repo), "
                                  "not a folder")
        folder = Path(folder)
        if not folder.is_dir():
            raise CheckpointError(f"{folder}: no such policy folder")
        if (folder / LEGACY_FILE).is_file():
            raise CheckpointError(f"{folder}: a checkpoint of the layout before policy folders ({LEGACY_FILE}); "
                                  "convert it: WorldAgenPolicy.from_legacy_checkpoint(folder).save_pretrained(new_folder)")
        config = read_config(folder / "config.json")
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
        _check_stats(folder / "stats.json", stats_data, config)
        model = WorldAgen(config)
        load_state_strict(model, load_model_state(folder), folder / "model.safetensors")
        # after the structural checks, which name the tensor or key at fault: the digests catch the rest
        digests = check_manifest(folder)
        model.to(map_location).eval()
        recipe = None
        if (folder / "recipe.yaml").is_file():
            from omegaconf import OmegaConf

            recipe = OmegaConf.to_container(OmegaConf.load(folder / "recipe.yaml"))
        trained_on = _read_trained_on(folder / TRAINED_ON) if (folder / TRAINED_ON).is_file() else None
        notices = [] if digests is not None else ["no manifest.json (a folder from before manifests): its files "
                                                   "are not checked"]
        if trained_on is None:
            trained_on = recipe_envs(recipe)
            notices.append(f"the envs it was trained on are read from recipe.yaml ({', '.join(trained_on)})"
                           if trained_on else "the envs it was trained on are not recorded, so none is refused")
        if notices:
            fix = f"; `worldagen manifest {folder}` records them" if digests is None else ""
            warnings.warn(f"{folder}: {'; '.join(notices)}{fix}", stacklevel=2)
        policy = cls(model, stats=_stats_from_json(stats_data), vocabulary=vocab["instructions"],
                     text_encoder_path=text_encoder_path or vocab.get("text_encoder_path"), recipe=recipe,
                     folder=folder, trained_on=trained_on)
        policy._weights_digest = (digests or {}).get("model.safetensors") or sha256_file(folder / "model.safetensors")
        policy.hub_source = source
        return policy

    @classmethod
    def from_legacy_checkpoint(cls, folder: str | Path, *, text_encoder_path: str | None = None) -> WorldAgenPolicy:
        """A checkpoint written before policy folders existed (``worldagen.json`` beside the weights, the recipe
        as ``config.json``), as a policy: its model config, stats, vocabulary and recipe, the weights strictly.

        ``save_pretrained`` it to act with it from today's ``eval.policy``; the
        unit layout's causal rule, not in that file, comes from its recipe.
        """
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

__all__ = [
    "MANIFEST", "POLICY_FILES", "TRAINED_ON", "WindowPipeline", "WorldAgenPolicy", "adapter_scene", "check_manifest",
    "folder_manifest", "instruction_vocabulary", "read_config", "recipe_envs", "rollout_windows",
]
