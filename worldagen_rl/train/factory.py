"""``make_*`` factories that turn a recipe into the parts pretraining runs: store windows -> units -> model -> loss.

The online side (env -> transforms -> unit history -> actor) is acting's,
:mod:`worldagen_rl.acting.policy_env`; both read the policy's own
transforms, so training and acting read the same TensorDicts.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import Compose

from worldagen_rl.acting.loggers import make_logger
from worldagen_rl.acting.policy_env import MODEL_FIELDS
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.data.features import STORE_INDEX_KEY, FeatureCache, UnitFeatures, cache_features
from worldagen_rl.data.store import StoreError, TrajectoryStore
from worldagen_rl.errors import CheckpointError
from worldagen_rl.keys import EXECUTED_ACTION_KEY, VECTOR_KEY
from worldagen_rl.models import WorldAgen
from worldagen_rl.models.config import WorldAgenConfig
from worldagen_rl.models.text import make_text_encoder
from worldagen_rl.objectives import WorldAgenLoss
from worldagen_rl.policy import WorldAgenPolicy, instruction_vocabulary
from worldagen_rl.recipe import ModelConfig, Recipe, RecipeError, recipe_dict, store_paths, task_names
from worldagen_rl.transforms.units import window_length


@dataclass
class Parts:
    """What pretraining needs, built from one recipe: the policy it trains, its loss and its data.

    The acting side needs the policy alone (:class:`~worldagen_rl.policy.WorldAgenPolicy`).
    """

    policy: Any  # WorldAgenPolicy: the model, stats, vocabulary, text encoder, cameras
    loss: Any
    tasks: list[str]
    buffers: list = field(default_factory=list)  # one window buffer per task's store
    windows: Any = None  # WindowPipeline: context actions per store, then scaling, instructions, units
    features: bool = False  # the units carry cached encoder tokens instead of pixels
    cfg_logger: Any = None
    transform: Any = None  # the pipeline's step transforms and units (or their feature cache), composed

    @property
    def model(self):
        return self.policy.model

    @property
    def stats(self) -> dict:
        return self.policy.stats

    @property
    def cameras(self) -> list[str]:
        return self.policy.cameras

    def next_batch(self):
        """A batch of units: windows from every task's store, concatenated, then cut into units.

        The units transform runs after sampling (not inside the buffer), since it
        changes the batch shape from ``[B, L]`` steps to ``[B]`` windows of units.
        """
        # object poses are read only as a target of a model with vector_dim; their size differs by task
        unread = () if self.model.config.vector_dim else (VECTOR_KEY,)
        windows = [b.sample().exclude("index", *unread) for b in self.buffers]
        if self.windows is not None and self.windows.context is not None:
            windows = [self.windows.context(w) for w in windows]
        if self.features:
            # each window reads the feature cache of its own store
            for i, w in enumerate(windows):
                w.set(STORE_INDEX_KEY, torch.full(w.shape, i, dtype=torch.long))
        windows = windows[0] if len(windows) == 1 else torch.cat(windows, 0)
        return self.transform(windows)

    def make_logger(self, out: Path):
        return make_logger(self.cfg_logger, out) if self.cfg_logger is not None else None


def open_stores(cfg: Recipe, *, fresh: bool = False):
    """The recipe's stores, every file's checksum verified: once per store content (remembered in the store),
    or with ``fresh`` now whatever the store remembers (a run's start: bit rot moves no modification time)."""
    stores = []
    for path in store_paths(cfg):
        try:
            store = TrajectoryStore.open(path)
            store.verify(force=fresh)  # a pass is remembered, so the next opening skips it
            stores.append(store)
        except (StoreError, FileNotFoundError) as err:
            raise RecipeError(f"recipe: data.store: {err}") from None
        if stores[-1].num_episodes == 0:
            raise RecipeError(f"recipe: data.store: {path} holds no episodes (did `worldagen collect` succeed?)")
    return stores


def _size(store, key: str) -> int | None:
    spec = store.schema.get(key)
    return int(spec["shape"][-1]) if spec and spec["shape"] else None


def check_stores(cfg: Recipe, *, fresh: bool = False) -> list:
    """Open the recipe's stores (checksums verified as :func:`open_stores` does) and check them against the
    recipe; return them.

    Run before any work: a store collected from another env than the recipe's
    (converted stores are named after their source folder and skip this) or
    from other cameras than ``env.cameras``, of another image size than
    ``env.size``, without an action or a state, whose episodes are all shorter
    than the window ``model.n``, ``model.m`` and ``model.units`` need, or
    (several tasks) whose action / state sizes or cameras differ from the first
    store's, is a :class:`~worldagen_rl.recipe.RecipeError` naming the key and
    the store. Episodes shorter than the window (never sampled) are warned about.
    """
    stores = open_stores(cfg, fresh=fresh)
    names = task_names(cfg)
    key = "env.tasks" if cfg.env.tasks else "env.name"
    need = window_length(cfg.model.n, cfg.model.m, cfg.model.units, causal=cfg.model.causal)
    first = stores[0]
    for name, store in zip(names, stores):
        env = store.info["env"]
        extra = store.info["extra"] or {}
        if env != name and "source" not in extra:
            raise RecipeError(f"recipe: {key}: {name!r}, but the store {store.path} holds episodes of {env!r}")
        for needed in ("action", "observation/state"):
            if needed not in store.schema:
                raise RecipeError(f"recipe: data.store: the store {store.path} has no {needed!r}; the model acts "
                                  f"from a state and predicts actions (stored keys: {sorted(store.schema)})")
        collected = extra.get("collect") or {}
        asked = list(cfg.env.cameras) or None
        if "cameras" in collected and collected["cameras"] != asked:
            # the policy acts from the cameras it was trained on: evaluation renders env.cameras
            raise RecipeError(f"recipe: env.cameras: {asked or 'the env defaults'}, but the store {store.path} "
                              f"was collected from {collected['cameras'] or 'the env defaults'}")
        size = store.info["image_size"]
        if size and list(size) != [cfg.env.size, cfg.env.size]:
            raise RecipeError(f"recipe: env.size: {cfg.env.size} px, but the store {store.path} holds "
                              f"{size[0]}x{size[1]} images (set env.size={size[0]} or make a {cfg.env.size} px store)")
        longest = max(store.episode_lengths)
        if longest < need:
            raise RecipeError(
                f"recipe: model.units: {cfg.model.units} units of n={cfg.model.n}, m={cfg.model.m} need episodes of "
                f"{need} steps, but the longest in {store.path} has {longest} (lower model.units or model.m)"
            )
        short = sum(length < need for length in store.episode_lengths)
        if short:  # the window sampler never draws from them
            warnings.warn(f"{store.path}: {short} of its {store.num_episodes} episodes are shorter than the {need} "
                          f"steps model.units={cfg.model.units} (n={cfg.model.n}, m={cfg.model.m}) needs and are "
                          "never trained on", stacklevel=2)
        for what, a, b in (("action size", _size(store, "action"), _size(first, "action")),
                           ("state size", _size(store, "observation/state"), _size(first, "observation/state")),
                           ("cameras", store.info["cameras"], first.info["cameras"])):
            if a != b:
                raise RecipeError(f"recipe: {key}: the store {store.path} has {what} {a}, but {first.path} has {b}; "
                                  "one model trains on one layout")
    if cfg.train.resume:
        _check_resumed_layout(cfg, first)
    return stores


def _check_resumed_layout(cfg: Recipe, store) -> None:
    """A resumed run's checkpoint must have been trained on the store's layout (else it fails to load mid-run)."""
    try:
        ckpt = latest_checkpoint(cfg.out_dir)
    except CheckpointError:
        return  # the loader names the broken pointer
    if ckpt is None or not (ckpt / "config.json").is_file():
        return
    try:
        saved = json.loads((ckpt / "config.json").read_text())  # the policy's model config
    except (OSError, ValueError):
        return  # the loader names the unreadable file
    if not isinstance(saved, dict):
        return
    now = {"action_dim": _size(store, "action"), "state_dim": _size(store, "observation/state"),
           "cameras": list(store.info["cameras"]), "image_size": cfg.env.size}
    for field, value in now.items():
        if field in saved and saved[field] != value:
            raise RecipeError(f"recipe: train.resume: the checkpoint {ckpt} has {field} {saved[field]}, the store "
                              f"{store.path} and recipe give {value}; use another out_dir or train.resume=false")


def merged_stats(stores) -> dict:
    """Per-dimension min/max/mean/std of state and action over every store."""
    out = {}
    for key in ("observation/state", "action"):
        parts = [s.stats[key] for s in stores if key in s.stats]
        if not parts:
            continue
        count = sum(p["count"] for p in parts)
        mean = sum(p["mean"] * p["count"] for p in parts) / count
        var = sum((p["std"] ** 2 + (p["mean"] - mean) ** 2) * p["count"] for p in parts) / count
        out[key] = {
            "min": torch.stack([p["min"] for p in parts]).amin(0),
            "max": torch.stack([p["max"] for p in parts]).amax(0),
            "mean": mean,
            "std": var.sqrt(),
        }
    return out


def model_config(cfg: Recipe, *, cameras, state_dim: int, action_dim: int, instruction_dim: int):
    """The :class:`~worldagen_rl.models.config.WorldAgenConfig` a recipe asks for (its model group, the store's sizes)."""
    values = {k: getattr(cfg.model, k) for k in MODEL_FIELDS}
    values.update(
        cameras=tuple(cameras), image_size=cfg.env.size, state_dim=state_dim, action_dim=action_dim,
        instruction_dim=instruction_dim, arm_weight=cfg.loss.arm_weight,
        gripper_weight=cfg.loss.gripper_weight, obs_weight=cfg.loss.obs_weight, obs_norm=cfg.loss.obs_norm,
    )
    try:
        return WorldAgenConfig(**values)
    except ValueError as err:
        # WorldAgenConfig names its field: point at the recipe key that sets it
        name, _, why = str(err).removeprefix("WorldAgenConfig.").partition(": ")
        recipe_key = {"image_size": "env.size", "arm_weight": "loss.arm_weight", "gripper_weight": "loss.gripper_weight",
                      "obs_weight": "loss.obs_weight", "obs_norm": "loss.obs_norm"}.get(name, f"model.{name}")
        if why and (name in MODEL_FIELDS or recipe_key != f"model.{name}"):
            raise RecipeError(f"recipe: {recipe_key}: {why}") from None
        raise RecipeError(f"recipe: model: {err}") from None


def text_encoder_for(model: ModelConfig, vocabulary: list[str]):
    """The recipe's text encoder (``model.text_encoder``, ``model.text_encoder_path``) and the vocabulary it was
    given."""
    vocab = instruction_vocabulary(vocabulary)
    return make_text_encoder(model.text_encoder, vocabulary=vocab, path=model.text_encoder_path), vocab


def build_training(cfg: Recipe) -> Parts:
    """Store windows -> units -> model -> loss, as the recipe says."""
    stores = open_stores(cfg)
    cameras = list(stores[0].info["cameras"])
    stats = merged_stats(stores)
    vocabulary = sorted({text for s in stores for text in s.instructions})
    text_encoder, vocab = text_encoder_for(cfg.model, vocabulary)
    state_dim = int(stats["observation/state"]["mean"].numel())
    action_dim = int(stats["action"]["mean"].numel())
    config = model_config(cfg, cameras=cameras, state_dim=state_dim, action_dim=action_dim,
                          instruction_dim=text_encoder.dim)
    model = WorldAgen(config)
    policy = WorldAgenPolicy(model, stats=stats, vocabulary=vocab, text_encoder=text_encoder,
                             text_encoder_path=cfg.model.text_encoder_path,
                             recipe=recipe_dict(cfg))
    loss = WorldAgenLoss(model)
    slice_len = window_length(config.n, config.m, config.units, causal=config.causal)
    windows = policy.window_transforms(context_actions=cfg.data.context_actions, random_start=cfg.data.random_start)
    if windows.context.source == "executed":
        for store in stores:
            # our own collections label with the clean action and execute it noisy: a store from
            # before the executed actions were kept trains the context on the labels
            if EXECUTED_ACTION_KEY not in store.schema and "collect" in (store.info["extra"] or {}):
                warnings.warn(f"{store.path}: no {EXECUTED_ACTION_KEY!r} (collected before it was kept): "
                              "the context's past actions are its labels", stacklevel=2)
    units = windows.units
    if cfg.data.features:
        if not config.freeze_encoder:
            raise RecipeError("recipe: data.features: needs a frozen image encoder (model.image_encoder=vit with "
                              "model.encoder_path or model.freeze_encoder=true)")
        # incremental: only episodes without cached tokens are encoded
        for store in stores:
            cache_features(store.path, model, progress=True)
        units = UnitFeatures(units, [FeatureCache.open(store.path, model) for store in stores])
    # the context runs per store in next_batch (before the stores' windows are concatenated)
    transform = Compose(*windows.scaling, windows.encode, units)
    buffers = [s.window_buffer(slice_len, cfg.data.batch_size // len(stores) or 1) for s in stores]
    return Parts(policy=policy, loss=loss, tasks=task_names(cfg), buffers=buffers, windows=windows,
                 transform=transform, cfg_logger=cfg.logger, features=bool(cfg.data.features))


__all__ = ["Parts", "build_training", "check_stores", "merged_stats", "model_config", "open_stores", "text_encoder_for"]
