"""``make_*`` factories that turn a recipe into the parts the loops run.

The same pieces build the offline side (store windows -> units -> model ->
loss) and the online side (env -> transforms -> unit history -> actor), so
training and acting read the same TensorDicts.
"""

from __future__ import annotations

import json
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from omegaconf import DictConfig, OmegaConf

from worldagen_rl.keys import ACTION_KEY, CAMERA_KEYS, EXECUTED_ACTION_KEY, NO_LANGUAGE, STATE_KEY, VECTOR_KEY
from worldagen_rl.recipe import RecipeError, store_paths, task_names

#: recipe ``model`` fields that are WorldAgenConfig fields of the same name
_MODEL_FIELDS = (
    "n", "m", "units", "backbone", "backbone_path", "depth", "width", "heads", "kv_heads", "head_dim",
    "mlp_width", "image_encoder", "encoder_path", "freeze_encoder", "encoder_width", "encoder_kernel", "resampler_tokens", "decoder_width",
    "text_encoder", "world_model",
    "mask", "dropout", "attn_implementation",
)
#: what a checkpoint needs besides its weights to act: written beside model.safetensors
WORLDAGEN_JSON = "worldagen.json"


def env_kwargs(cfg: DictConfig) -> dict:
    """The keyword arguments of ``make_env`` that a recipe's ``env`` group sets."""
    kwargs = {"size": cfg.env.size}
    if cfg.env.cameras:
        kwargs["cameras"] = tuple(cfg.env.cameras)
    return kwargs


@dataclass
class Parts:
    """What the loops need, built from one recipe."""

    model: Any
    loss: Any
    tasks: list[str]
    text_encoder: Callable
    vocabulary: list[str]
    stats: dict
    cameras: list[str]
    buffers: list = field(default_factory=list)  # one window buffer per task's store
    context: Any = None  # ContextActions: run on each store's windows before they are concatenated
    transform: Any = None  # windows -> units
    features: bool = False  # the units carry cached encoder tokens instead of pixels
    cfg_logger: Any = None
    checkpoint: Any = None  # the checkpoint folder the weights came from (load_trained)

    def next_batch(self):
        """A batch of units: windows from every task's store, concatenated, then cut into units.

        The units transform runs after sampling (not inside the buffer), since it
        changes the batch shape from ``[B, L]`` steps to ``[B]`` windows of units.
        """
        # object poses are read only as a target of a model with vector_dim; their size differs by task
        unread = () if self.model.config.vector_dim else (VECTOR_KEY,)
        windows = [b.sample().exclude("index", *unread) for b in self.buffers]
        if self.context is not None:
            windows = [self.context(w) for w in windows]
        if self.features:
            from worldagen_rl.data.features import STORE_INDEX_KEY

            # each window reads the feature cache of its own store
            for i, w in enumerate(windows):
                w.set(STORE_INDEX_KEY, torch.full(w.shape, i, dtype=torch.long))
        windows = windows[0] if len(windows) == 1 else torch.cat(windows, 0)
        return self.transform(windows)

    def make_logger(self, out: Path):
        return make_logger(self.cfg_logger, out) if self.cfg_logger is not None else None


def make_logger(logger_cfg: DictConfig, out: Path, experiment: str = "pretrain"):
    """A TorchRL logger (``logger.backend``: csv, tensorboard or wandb) in ``out/logs``, or ``None`` when off.

    The csv logger keeps videos as mp4 where torchcodec is installed, else as ``.pt`` tensors.

    Pretraining, evaluation and TTT each log to their own experiment
    (``out/logs/pretrain``, ``out/logs/eval``, ``out/logs/ttt`` for csv and
    tensorboard; runs of that name in ``logger.project`` for wandb).

    Examples:
        >>> import tempfile
        >>> from omegaconf import OmegaConf
        >>> out = Path(tempfile.mkdtemp())
        >>> logger = make_logger(OmegaConf.create({"backend": "csv", "project": "p"}), out, "eval")
        >>> logger.log_scalar("robosuite/Lift/success", 0.5, step=3)
        >>> (out / "logs" / "eval" / "scalars" / "robosuite" / "Lift" / "success.csv").read_text().strip()
        '3,0.5'
    """
    if not logger_cfg.backend:
        return None
    import importlib.util

    from torchrl.record.loggers import CSVLogger, get_logger

    if logger_cfg.backend == "csv":
        # TorchRL's get_logger asks for mp4, which needs torchcodec; without it the videos are
        # kept as uint8 tensors (.pt), so the logger still holds them (eval writes mp4 files too)
        mp4 = importlib.util.find_spec("torchcodec") is not None
        return CSVLogger(exp_name=experiment, log_dir=str(out / "logs"), video_format="mp4" if mp4 else "pt")
    return get_logger(logger_cfg.backend, logger_name=str(out / "logs"), experiment_name=experiment,
                      **({"project": logger_cfg.project} if logger_cfg.backend == "wandb" else {}))


_SAID = weakref.WeakSet()  # the loggers that said already that they cannot take videos


def _video_module(logger) -> str | None:
    """The package a logger's ``log_video`` needs (``None``: none)."""
    if type(logger).__name__ == "CSVLogger":
        return "torchcodec" if getattr(logger, "video_format", None) == "mp4" else None
    return "moviepy"  # tensorboard and wandb encode with it


def log_clips(logger, name: str, clips, step: int | None = None, fps: int = 20) -> int:
    """Log episode clips (uint8 ``[T, H, W, 3]`` arrays) as videos ``<name>/episode_<i>`` (``Logger.log_video``).

    The csv logger writes them under ``videos/`` (mp4 through torchcodec);
    tensorboard and wandb need moviepy. Without the package the clips are left
    out of the logger, said once (the mp4 files of ``save_videos`` do not need it).

    Returns:
        the number of clips logged.

    Examples:
        >>> import tempfile, numpy as np
        >>> from torchrl.record.loggers import CSVLogger
        >>> logger = CSVLogger("eval", log_dir=tempfile.mkdtemp(), video_format="pt")
        >>> log_clips(logger, "toy/Reach", [np.zeros((4, 8, 8, 3), np.uint8)], step=2)
        1
    """
    import importlib.util

    if logger is None or not clips:
        return 0
    needed = _video_module(logger)
    if needed is not None and importlib.util.find_spec(needed) is None:
        if logger not in _SAID:
            _SAID.add(logger)
            print(f"{type(logger).__name__}: videos not logged ({needed} is not installed)")
        return 0
    for i, clip in enumerate(clips):
        video = torch.as_tensor(clip).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
        logger.log_video(f"{name}/episode_{i}", video, step=step, fps=fps)
    return len(clips)


def open_stores(cfg: DictConfig):
    from worldagen_rl.data.store import StoreError, TrajectoryStore

    stores = []
    for path in store_paths(cfg):
        try:
            # every file's checksum, once per store content (remembered in the store)
            stores.append(TrajectoryStore.open(path, verify="once"))
        except (StoreError, FileNotFoundError) as err:
            raise RecipeError(f"recipe: data.store: {err}") from None
        if stores[-1].num_episodes == 0:
            raise RecipeError(f"recipe: data.store: {path} holds no episodes (did `worldagen collect` succeed?)")
    return stores


def _size(store, key: str) -> int | None:
    spec = store.schema.get(key)
    return int(spec["shape"][-1]) if spec and spec["shape"] else None


def check_stores(cfg: DictConfig) -> list:
    """Open the recipe's stores (checksums verified once) and check them against the recipe; return them.

    Run before any work: a store collected from another env than the recipe's
    (converted stores are named after their source folder and skip this) or
    from other cameras than ``env.cameras``, of another image size than
    ``env.size``, without an action or a state, whose episodes are all shorter
    than the window ``model.n``, ``model.m`` and ``model.units`` need, or
    (several tasks) whose action / state sizes or cameras differ from the first
    store's, is a :class:`~worldagen_rl.recipe.RecipeError` naming the key and
    the store. Episodes shorter than the window (never sampled) are warned about.
    """
    from worldagen_rl.transforms.units import window_length

    stores = open_stores(cfg)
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


def _check_resumed_layout(cfg: DictConfig, store) -> None:
    """A resumed run's checkpoint must have been trained on the store's layout (else it fails to load mid-run)."""
    from worldagen_rl.train.checkpoint import CheckpointError, latest_checkpoint

    try:
        ckpt = latest_checkpoint(cfg.out_dir)
    except CheckpointError:
        return  # the loader names the broken pointer
    if ckpt is None or not (ckpt / WORLDAGEN_JSON).is_file():
        return
    try:
        saved = json.loads((ckpt / WORLDAGEN_JSON).read_text())["model"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # the loader names the unreadable file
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


def model_config(cfg: DictConfig, *, cameras, state_dim: int, action_dim: int, instruction_dim: int):
    """The :class:`~worldagen_rl.models.config.WorldAgenConfig` a recipe asks for."""
    from worldagen_rl.models.config import preset

    overrides = {k: cfg.model[k] for k in _MODEL_FIELDS if cfg.model[k] is not None}
    overrides.update(
        cameras=tuple(cameras), image_size=cfg.env.size, state_dim=state_dim, action_dim=action_dim,
        instruction_dim=instruction_dim, arm_weight=cfg.loss.arm_weight,
        gripper_weight=cfg.loss.gripper_weight, obs_weight=cfg.loss.obs_weight, obs_norm=cfg.loss.obs_norm,
    )
    try:
        return preset(cfg.model.preset, **overrides)
    except ValueError as err:
        # WorldAgenConfig names its field: point at the recipe key that sets it (a preset's own field: model)
        name, _, why = str(err).removeprefix("WorldAgenConfig.").partition(": ")
        recipe_key = {"image_size": "env.size", "arm_weight": "loss.arm_weight", "gripper_weight": "loss.gripper_weight",
                      "obs_weight": "loss.obs_weight", "obs_norm": "loss.obs_norm"}.get(name, f"model.{name}")
        if why and (name in _MODEL_FIELDS or recipe_key != f"model.{name}"):
            raise RecipeError(f"recipe: {recipe_key}: {why}") from None
        raise RecipeError(f"recipe: model: {err}") from None


def text_encoder_for(cfg: DictConfig, vocabulary: list[str]):
    from worldagen_rl.models.text import make_text_encoder

    vocab = sorted(set(vocabulary) | {NO_LANGUAGE})
    return make_text_encoder(cfg.model.text_encoder, vocabulary=vocab, path=cfg.model.text_encoder_path), vocab


def scaling_transforms(stats: dict, *, env: bool, executed: bool = False) -> list:
    """Arm actions to [-1, 1] from the store's min/max and the state to zero mean, unit std.

    On an env (``env=True``) the action scaling runs in reverse: the policy acts
    in the scaled space and the env receives its own units. On windows,
    ``executed=True`` scales ``"executed_action"`` with the labels' statistics too.
    """
    from worldagen_rl.transforms.scaling import StateNormalization, action_scaling

    keys = [ACTION_KEY, EXECUTED_ACTION_KEY] if executed else [ACTION_KEY]
    return [
        action_scaling(stats) if env else action_scaling(stats, in_keys=keys, in_keys_inv=[]),
        StateNormalization.from_stats(stats),
    ]


def window_transforms(cfg: DictConfig, stats: dict, text_encoder) -> list:
    """Window-level transforms, in order: the context's actions, scaling, instruction encoding, units."""
    from worldagen_rl.transforms.context import ContextActions
    from worldagen_rl.transforms.instruction import EncodeInstruction
    from worldagen_rl.transforms.units import TrajectoryUnits

    source = cfg.data.context_actions
    return [
        ContextActions(source),
        *scaling_transforms(stats, env=False, executed=source == "executed"),
        EncodeInstruction(text_encoder),
        TrajectoryUnits(cfg.model.n, cfg.model.m, cfg.model.units, causal=cfg.model.causal,
                        random_start=cfg.data.random_start),
    ]


def build_training(cfg: DictConfig) -> Parts:
    """Store windows -> units -> model -> loss, as the recipe says."""
    from torchrl.data import ReplayBuffer  # noqa: F401  (the buffer type users get)
    from torchrl.envs import Compose

    from worldagen_rl.models import WorldAgen
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.transforms.units import window_length

    stores = open_stores(cfg)
    cameras = list(stores[0].info["cameras"])
    stats = merged_stats(stores)
    vocabulary = sorted({text for s in stores for text in s.instructions})
    text_encoder, vocab = text_encoder_for(cfg, vocabulary)
    state_dim = int(stats["observation/state"]["mean"].numel())
    action_dim = int(stats["action"]["mean"].numel())
    config = model_config(cfg, cameras=cameras, state_dim=state_dim, action_dim=action_dim,
                          instruction_dim=text_encoder.dim)
    model = WorldAgen(config)
    loss = WorldAgenLoss(model)
    slice_len = window_length(cfg.model.n, cfg.model.m, cfg.model.units, causal=cfg.model.causal)
    context, *step_transforms, units = window_transforms(cfg, stats, text_encoder)
    if context.source == "executed":
        for store in stores:
            # our own collections label with the clean action and execute it noisy: a store from
            # before the executed actions were kept trains the context on the labels
            if EXECUTED_ACTION_KEY not in store.schema and "collect" in (store.info["extra"] or {}):
                warnings.warn(f"{store.path}: no {EXECUTED_ACTION_KEY!r} (collected before it was kept): "
                              "the context's past actions are its labels", stacklevel=2)
    if cfg.data.features:
        from worldagen_rl.data.features import FeatureCache, UnitFeatures, cache_features

        if not config.freeze_encoder:
            raise RecipeError("recipe: data.features: needs a frozen image encoder (model.image_encoder=vit with "
                              "model.encoder_path or model.freeze_encoder=true)")
        # incremental: only episodes without cached tokens are encoded
        for store in stores:
            cache_features(store.path, model, progress=True)
        units = UnitFeatures(units, [FeatureCache.open(store.path, model) for store in stores])
    transform = Compose(*step_transforms, units)
    buffers = [s.window_buffer(slice_len, cfg.data.batch_size // len(stores) or 1) for s in stores]
    return Parts(model=model, loss=loss, tasks=task_names(cfg), text_encoder=text_encoder, vocabulary=vocab,
                 stats=stats, cameras=cameras, buffers=buffers, context=context, transform=transform,
                 cfg_logger=cfg.logger,
                 features=bool(cfg.data.features))


def acting_state(parts: Parts) -> dict:
    """What acting needs besides the weights (saved as ``worldagen.json`` in each checkpoint)."""
    return {
        "model": parts.model.config.to_dict(),
        "vocabulary": parts.vocabulary,
        "cameras": parts.cameras,
        "stats": {k: {s: v.tolist() for s, v in d.items() if torch.is_tensor(v)} for k, d in parts.stats.items()},
    }


def check_fits(cfg: DictConfig, ckpt: Path, config) -> None:
    """Refuse a checkpoint whose action / state sizes or image size the recipe's envs do not have.

    A FetchReach checkpoint (4-d actions) evaluated on Lift (7-d) would
    otherwise fail deep inside the rollout; the message names the checkpoint,
    the env and both sizes.
    """
    from worldagen_rl.recipe import task_infos

    for key, task, info in task_infos(cfg, "recipe"):
        if (info.action_dim, info.state_dim) != (config.action_dim, config.state_dim):
            raise RecipeError(
                f"{ckpt}: trained with {config.action_dim}-d actions and {config.state_dim}-d states; "
                f"{key} {task} has {info.action_dim}-d actions and {info.state_dim}-d states"
            )
    if config.image_size != cfg.env.size:
        raise RecipeError(f"{ckpt}: trained on {config.image_size} px images; env.size is {cfg.env.size}")
    for key in ("n", "m", "text_encoder"):  # the shapes of what the model reads
        if cfg.model[key] != getattr(config, key):
            raise RecipeError(f"{ckpt}: trained with model.{key}={getattr(config, key)}; the recipe has "
                              f"model.{key}={cfg.model[key]}")
    history = cfg.eval.history if cfg.eval.history is not None else cfg.model.units - 1
    if history + 1 > config.units:
        key = "eval.history" if cfg.eval.history is not None else "model.units"
        raise RecipeError(f"{ckpt}: trained on windows of {config.units} units; acting would keep {history + 1} "
                          f"({key}={cfg.eval.history if cfg.eval.history is not None else cfg.model.units}), "
                          f"at most {config.units}")


def load_trained(cfg: DictConfig, checkpoint: str | None = None):
    """The trained model of a run (its ``last`` checkpoint, or the one given) and its parts."""
    from worldagen_rl.models import WorldAgen
    from worldagen_rl.models.config import WorldAgenConfig
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.train.checkpoint import (
        CheckpointError,
        latest_checkpoint,
        load_model_state,
        load_state_strict,
        resolve_checkpoint,
    )

    ckpt = resolve_checkpoint(checkpoint) if checkpoint else latest_checkpoint(cfg.out_dir)
    if ckpt is None:
        raise RecipeError(f"recipe: eval.checkpoint: no checkpoint in {cfg.out_dir} (run `worldagen pretrain` first)")
    meta_file = ckpt / WORLDAGEN_JSON
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{meta_file}: unreadable ({err})") from None
    missing = [k for k in ("model", "vocabulary", "cameras", "stats") if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise CheckpointError(f"{meta_file}: no {missing[0]!r} key (expected model, vocabulary, cameras and stats)")
    try:
        config = WorldAgenConfig.from_dict(meta["model"])
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{meta_file}: model: {err}") from None
    check_fits(cfg, ckpt, config)  # before the weights load or an env is built
    model = WorldAgen(config)
    load_state_strict(model, load_model_state(ckpt), ckpt / "model.safetensors")  # names a truncated file itself
    model.eval()
    text_encoder, vocab = text_encoder_for(cfg, meta["vocabulary"])
    stats = {k: {s: torch.tensor(v) for s, v in d.items()} for k, d in meta["stats"].items()}
    parts = Parts(model=model, loss=WorldAgenLoss(model), tasks=task_names(cfg), text_encoder=text_encoder,
                  vocabulary=vocab, stats=stats, cameras=meta["cameras"], checkpoint=ckpt)
    return model, parts


def acting_parts(parts: Parts) -> Parts:
    """The parts of acting with a CPU copy of ``parts.model``'s current weights (evaluation during training).

    What :func:`load_trained` gives from a checkpoint, built from the model in
    memory instead: a fresh model of the same config in eval mode, so acting
    never touches the training model's device, mode or graph.
    """
    from worldagen_rl.models import WorldAgen
    from worldagen_rl.objectives import WorldAgenLoss

    model = WorldAgen(parts.model.config)
    model.load_state_dict({k: v.detach().cpu() for k, v in parts.model.state_dict().items()}, strict=True)
    model.eval()
    return Parts(model=model, loss=WorldAgenLoss(model), tasks=parts.tasks, text_encoder=parts.text_encoder,
                 vocabulary=parts.vocabulary, stats=parts.stats, cameras=parts.cameras)


def make_policy_env(cfg: DictConfig, parts: Parts, task: str, *, seed: int, shift=None, workers: int | None = None):
    """The env the actor acts in (batched over ``eval.workers``) and the chunk-executing policy.

    Episode ``k`` is played from seed ``seed + k`` (worker ``w`` of ``W`` plays
    ``k = w, w + W, ...``, :func:`~worldagen_rl.data.collect.seeded_env`), so the
    episodes ``seed .. seed + N - 1`` are the same scenes whatever the number of
    workers; each step carries its episode's seed under
    :data:`~worldagen_rl.data.collect.SEED_KEY` for
    :func:`~worldagen_rl.train.evaluate.rollout_episodes` to pick them by.
    """
    from functools import partial

    from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

    from worldagen_rl.envs.runtime import GuardedFactory, close_env, seeded_env
    from worldagen_rl.envs import make_env
    from worldagen_rl.transforms.history import UnitHistory
    from worldagen_rl.transforms.instruction import EncodeInstruction
    from worldagen_rl.transforms.multistep import UnitChunkExecutor

    workers = workers or cfg.eval.workers
    kwargs = env_kwargs(cfg)
    shift = shift if shift is not None else (OmegaConf.to_container(cfg.env.shift) or None)
    if shift:
        kwargs["shift"] = shift
    # every worker built from one seed: a shift with a range samples one scene for all of them
    factories = [
        partial(seeded_env, partial(make_env, task, seed=seed, **kwargs), seed, offset=w, stride=workers)
        for w in range(workers)
    ]
    if workers > 1:
        # MuJoCo's warnings are readable only inside a worker: each guards its own physics
        factories = [GuardedFactory(f) for f in factories]
    base = ParallelEnv(workers, factories) if workers > 1 else SerialEnv(1, factories)
    # the model reads camera slots ("image", "wrist_image"): refuse an env that renders fewer before rolling out
    rendered = set(base.observation_spec.keys(True, True))
    lacking = [cam for cam in parts.cameras if CAMERA_KEYS[cam] not in rendered]
    if lacking:
        close_env(base)
        cameras = list(cfg.env.cameras) or "its default cameras"
        raise RecipeError(f"recipe: env.cameras: the model reads the cameras {list(parts.cameras)}; {task} with "
                          f"{cameras} renders no {', '.join(map(repr, lacking))}")
    history = cfg.eval.history if cfg.eval.history is not None else cfg.model.units - 1
    interval = cfg.eval.replan_interval or cfg.model.m
    # re-planning inside a unit needs a grid that starts a unit wherever it re-plans
    sliding = interval < cfg.model.m or cfg.eval.temporal_ensemble is not None
    env = TransformedEnv(
        base,
        Compose(
            InitTracker(),
            StepCounter(max_steps=cfg.env.horizon),  # None: the env's own horizon
            *scaling_transforms(parts.stats, env=True),
            EncodeInstruction(parts.text_encoder),
            UnitHistory(cfg.model.n, cfg.model.m, history, causal=cfg.model.causal, cameras=parts.cameras,
                        anchor="current" if sliding else "episode"),
        ),
    )
    # a sliding grid changes every unit of the context at every step: nothing to cache
    # a model trained without world modelling (the ablation) has no world step to run
    world_step = cfg.eval.world_step and parts.model.config.world_model
    actor = parts.model.actor(world_step=world_step, cache=not sliding)
    policy = UnitChunkExecutor(actor, n=cfg.model.n, m=cfg.model.m, replan_interval=cfg.eval.replan_interval,
                               temporal_ensemble=cfg.eval.temporal_ensemble)
    return env, policy


def rollout_windows(rollouts: list, n: int, m: int, units: int, causal: bool = False):
    """Cut finished rollouts (step TensorDicts ``[T]``) into windows of ``units`` whole units each.

    Windows start at the episode's unit boundaries ``0, N, 2N, ...`` and are
    as long as :func:`~worldagen_rl.transforms.window_length` says; windows
    that would run past an episode's end are dropped.
    """
    from worldagen_rl.transforms.units import window_length
    from worldagen_rl.transforms.units import unit_start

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


@torch.no_grad()
def world_model_error(cfg: DictConfig, parts: Parts, rollouts: list, *, return_grid: bool = False):
    """The world model's unweighted pixel MSE on units cut from finished rollouts.

    The rollouts hold the observations the env gave and the actions that were
    executed, so this is the teacher-forced prediction error of the next
    observation chunk on the evaluation's own trajectories.

    Returns:
        ``(error, figure)``: the MSE (``None`` when no whole window fits, or the
        model has no world head) and, with ``return_grid``, a matplotlib figure of
        real and predicted next frames of the primary camera (else ``None``).
    """
    from worldagen_rl.models.heads import unpatchify
    from worldagen_rl.transforms.units import TrajectoryUnits

    model = parts.model
    if not model.config.world_model:
        return None, None
    keep = [ACTION_KEY, STATE_KEY, "step_count", "instruction_embedding", "language_instruction",
            *[CAMERA_KEYS[c] for c in parts.cameras]]
    batch = rollout_windows([r.select(*keep, strict=False) for r in rollouts], cfg.model.n, cfg.model.m,
                            cfg.model.units, cfg.model.causal)
    if batch is None:
        return None, None
    units = TrajectoryUnits(cfg.model.n, cfg.model.m, cfg.model.units, causal=cfg.model.causal)(batch)
    was_training = model.training
    model.eval()
    units = model(units)  # the loss reuses predictions already in the batch
    out = parts.loss(units)
    model.train(was_training)
    error = float(out["loss_obs"] / model.config.obs_weight)
    if not return_grid:
        return error, None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = parts.cameras[0]
    size, patch = model.config.image_size, model.config.patch_size
    real = units.get(("unit", "target", cam))[:, :, 0].flatten(0, 1)  # [W*N, 3, H, W] uint8
    pred = unpatchify(units.get(("unit", "pred", cam))[:, :, 0].flatten(0, 1), patch, size).clamp(0, 1)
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
    return error, fig


__all__ = [
    "Parts", "acting_parts", "build_training", "env_kwargs", "load_trained", "log_clips", "make_logger",
    "make_policy_env", "model_config",
]
