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
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from worldagen_rl.envs import make_env
from worldagen_rl.envs.render import render_on_request
from worldagen_rl.envs.runtime import GuardedFactory, close_env, seeded_env
from worldagen_rl.errors import CheckpointError
from worldagen_rl.keys import CAMERA_KEYS, EXECUTED_ACTION_KEY, VECTOR_KEY
from worldagen_rl.recipe import ModelConfig, RecipeError, check_logger, store_paths, task_names

#: the recipe's ``model`` keys that are WorldAgenConfig fields (all but where the preset starts and the text files are)
_MODEL_FIELDS = tuple(k for k in ModelConfig.__dataclass_fields__ if k not in ("preset", "text_encoder_path"))


def env_kwargs(cfg: DictConfig) -> dict:
    """The keyword arguments of ``make_env`` that a recipe's ``env`` group sets."""
    kwargs = {"size": cfg.env.size}
    if cfg.env.cameras:
        kwargs["cameras"] = tuple(cfg.env.cameras)
    return kwargs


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
            from worldagen_rl.data.features import STORE_INDEX_KEY

            # each window reads the feature cache of its own store
            for i, w in enumerate(windows):
                w.set(STORE_INDEX_KEY, torch.full(w.shape, i, dtype=torch.long))
        windows = windows[0] if len(windows) == 1 else torch.cat(windows, 0)
        return self.transform(windows)

    def make_logger(self, out: Path):
        return make_logger(self.cfg_logger, out) if self.cfg_logger is not None else None


def make_logger(logger_cfg: DictConfig, out: Path, experiment: str = "pretrain"):
    """A TorchRL logger (``logger.backend``: csv, tensorboard, wandb or mlflow) in ``out/logs``, or ``None`` when off.

    The csv logger keeps videos as mp4 where torchcodec is installed, else as ``.pt`` tensors.
    mlflow tracks into the SQLite database ``out/logs/mlflow.db`` (mlflow 3.10 takes no
    file store any more), its artifacts under ``out/logs/mlflow``. A backend whose
    package is not installed is a :class:`~worldagen_rl.recipe.RecipeError` naming it
    (:func:`~worldagen_rl.recipe.check_logger`).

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

    from torchrl.record.loggers import CSVLogger, MLFlowLogger, get_logger

    check_logger(logger_cfg, "recipe")

    if logger_cfg.backend == "csv":
        # TorchRL's get_logger asks for mp4, which needs torchcodec; without it the videos are
        # kept as uint8 tensors (.pt), so the logger still holds them (eval writes mp4 files too)
        mp4 = importlib.util.find_spec("torchcodec") is not None
        return CSVLogger(exp_name=experiment, log_dir=str(out / "logs"), video_format="mp4" if mp4 else "pt")
    if logger_cfg.backend == "mlflow":
        logs = (out / "logs").resolve()
        logs.mkdir(parents=True, exist_ok=True)
        return MLFlowLogger(exp_name=experiment, tracking_uri=f"sqlite:///{logs / 'mlflow.db'}",
                            artifact_location=(logs / "mlflow").as_uri())
    return get_logger(logger_cfg.backend, logger_name=str(out / "logs"), experiment_name=experiment,
                      **({"project": logger_cfg.project} if logger_cfg.backend == "wandb" else {}))


_SAID = weakref.WeakSet()  # the loggers that said already that they cannot take videos


def _video_module(logger) -> str | None:
    """The package a logger's ``log_video`` needs (``None``: none)."""
    if type(logger).__name__ == "CSVLogger":
        return "torchcodec" if getattr(logger, "video_format", None) == "mp4" else None
    if type(logger).__name__ == "MLFlowLogger":
        return "torchcodec"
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


def open_stores(cfg: DictConfig, *, fresh: bool = False):
    """The recipe's stores, every file's checksum verified: once per store content (remembered in the store),
    or with ``fresh`` now whatever the store remembers (a run's start: bit rot moves no modification time)."""
    from worldagen_rl.data.store import StoreError, TrajectoryStore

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


def check_stores(cfg: DictConfig, *, fresh: bool = False) -> list:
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
    from worldagen_rl.transforms.units import window_length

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


def _check_resumed_layout(cfg: DictConfig, store) -> None:
    """A resumed run's checkpoint must have been trained on the store's layout (else it fails to load mid-run)."""
    from worldagen_rl.train.checkpoint import CheckpointError, latest_checkpoint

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


def model_config(cfg: DictConfig, *, cameras, state_dim: int, action_dim: int, instruction_dim: int):
    """The :class:`~worldagen_rl.models.config.WorldAgenConfig` a recipe asks for (its model group, the store's sizes)."""
    from worldagen_rl.models.config import WorldAgenConfig

    values = {k: cfg.model[k] for k in _MODEL_FIELDS}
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
        if why and (name in _MODEL_FIELDS or recipe_key != f"model.{name}"):
            raise RecipeError(f"recipe: {recipe_key}: {why}") from None
        raise RecipeError(f"recipe: model: {err}") from None


def text_encoder_for(cfg: DictConfig, vocabulary: list[str]):
    from worldagen_rl.models.text import make_text_encoder
    from worldagen_rl.policy import instruction_vocabulary

    vocab = instruction_vocabulary(vocabulary)
    return make_text_encoder(cfg.model.text_encoder, vocabulary=vocab, path=cfg.model.text_encoder_path), vocab


def build_training(cfg: DictConfig) -> Parts:
    """Store windows -> units -> model -> loss, as the recipe says."""
    from torchrl.data import ReplayBuffer  # noqa: F401  (the buffer type users get)
    from torchrl.envs import Compose

    from worldagen_rl.models import WorldAgen
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.policy import WorldAgenPolicy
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
    policy = WorldAgenPolicy(model, stats=stats, vocabulary=vocab, text_encoder=text_encoder,
                             text_encoder_path=cfg.model.text_encoder_path,
                             recipe=OmegaConf.to_container(cfg, resolve=True))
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
        from worldagen_rl.data.features import FeatureCache, UnitFeatures, cache_features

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


#: the recipe's model keys that name what the policy is (every other model key only builds a new one)
_GEOMETRY = ("n", "m", "units", "causal", "text_encoder")


def _model_defaults(preset: str) -> dict:
    """The model keys' values a recipe of ``preset`` has when it sets none of them."""
    from worldagen_rl.models.config import PRESET_VALUES

    defaults = {f: getattr(ModelConfig(), f) for f in ModelConfig.__dataclass_fields__}
    return {**defaults, **{k: v for k, v in PRESET_VALUES.get(preset, {}).items() if k in defaults}}


def check_fits(cfg: DictConfig, policy, where: str | Path) -> None:
    """Refuse a policy that the recipe's envs or model keys disagree with, in one line.

    The policy's own config is its unit layout (``n``, ``m``, ``units``, the
    causal rule), text encoder and architecture: a recipe that leaves its
    ``model`` keys at their defaults acts with the policy's; one that sets a
    key to another value than the policy's is refused, naming the key and both
    values. An env whose action or state size or image size differs from the
    policy's is refused too (a FetchReach policy on Lift would otherwise fail
    deep inside the rollout), and so is an ``eval.history`` longer than the
    policy's context.
    """
    from worldagen_rl.recipe import task_infos

    config = policy.config
    for key, task, info in task_infos(cfg, "recipe"):
        if (info.action_dim, info.state_dim) != (config.action_dim, config.state_dim):
            raise RecipeError(
                f"{where}: trained with {config.action_dim}-d actions and {config.state_dim}-d states; "
                f"{key} {task} has {info.action_dim}-d actions and {info.state_dim}-d states"
            )
    if config.image_size != cfg.env.size:
        raise RecipeError(f"{where}: trained on {config.image_size} px images; env.size is {cfg.env.size}")
    defaults = _model_defaults(cfg.model.preset)
    for key in (*_GEOMETRY, *(k for k in _MODEL_FIELDS if k not in _GEOMETRY)):
        asked, default = cfg.model[key], defaults[key]
        if asked is None or asked == default:
            continue  # not set by the recipe: the policy's own
        if asked != getattr(config, key):
            raise RecipeError(f"recipe: model.{key}: {asked!r}, but the policy {where} has {key}="
                              f"{getattr(config, key)!r} (leave model.{key} unset to act with the policy's)")
    if config.n > 1 and not config.causal:
        raise RecipeError(f"{where}: trained with n={config.n} observations a unit and causal=False: acting with "
                          "n > 1 needs the causal rule (frames from inside the chunk do not exist yet)")
    history = cfg.eval.history
    if history is not None and history + 1 > config.units:
        raise RecipeError(f"{where}: trained on windows of {config.units} units; acting would keep {history + 1} "
                          f"(eval.history={history}), at most {config.units}")
    check_trained_envs(cfg, policy, where)


#: LIBERO-PRO's perturbed suites are named after the suite they perturb: ``libero/<suite>_<perturbation>``
_LIBERO = "libero/"


def trained_env_of(name: str, trained_on) -> str | None:
    """The trained env that ``name`` is, or is a shift of; ``None`` when it is another env.

    A shift of a trained env keeps its name (``env.shift``, ``ttt.scenes``); a
    LIBERO-PRO perturbation of a trained suite is ``libero/<suite>_<perturbation>``.

    Examples:
        >>> trained_env_of("robosuite/Lift", ["robosuite/Lift"]), trained_env_of("gym/FetchPush", ["gym/FetchReach"])
        ('robosuite/Lift', None)
        >>> trained_env_of("libero/libero_goal_swap", ["libero/libero_goal"]), trained_env_of("libero/libero_10", ["libero/libero_1"])
        ('libero/libero_goal', None)
    """
    if name in trained_on:
        return name
    if name.startswith(_LIBERO):
        return next((t for t in trained_on if t.startswith(_LIBERO) and name.startswith(t + "_")), None)
    return None


def check_trained_envs(cfg: DictConfig, policy, where: str | Path) -> dict:
    """Refuse an env the policy was not trained on, unless ``eval.allow_other_env``; returns what to record.

    The one check of ``worldagen eval``, ``ttt`` and ``detect`` (:func:`check_fits`, through
    :func:`load_policy`): each of the recipe's envs must be one of the policy's
    ``trained_on`` or a shift of one (:func:`trained_env_of`). A policy that does not
    record them (a folder from before ``trained_on.json`` without a recipe naming
    them) is not refused.

    Returns:
        ``{"trained_on": [...] or None, "allow_other_env": bool, "other_envs": [...]}``,
        the fields each result row records.

    Raises:
        RecipeError: one line naming the key, the env and the envs the policy was trained on.
    """
    trained = policy.trained_on
    other = [] if trained is None else [name for name in task_names(cfg) if trained_env_of(name, trained) is None]
    if other and not cfg.eval.allow_other_env:
        names = task_names(cfg)
        key = f"env.tasks[{names.index(other[0])}]" if cfg.env.tasks else "env.name"
        raise RecipeError(f"recipe: {key}: {other[0]}, but the policy {where} was trained on {', '.join(trained)} "
                          "(a shift of those is not another env); set eval.allow_other_env=true to act there anyway")
    return {"trained_on": trained, "allow_other_env": bool(cfg.eval.allow_other_env), "other_envs": other}


def policy_folder(cfg: DictConfig, checkpoint: str | None = None) -> Path:
    """The policy folder a recipe points at: ``checkpoint``, else ``eval.policy``, ``eval.checkpoint``, ``out_dir``.

    ``eval.policy`` is a policy folder or a run folder (its ``last`` checkpoint).
    """
    from worldagen_rl.train.checkpoint import latest_checkpoint, resolve_checkpoint

    if not checkpoint and cfg.eval.policy and cfg.eval.checkpoint:
        # eval and TTT each read the recipe: one of the two must say which policy, or they could act on different ones
        raise RecipeError(f"recipe: eval.policy={cfg.eval.policy} and eval.checkpoint={cfg.eval.checkpoint} "
                          "both name a policy: give one")
    given = checkpoint or cfg.eval.policy or cfg.eval.checkpoint or None
    key = "eval.policy" if not checkpoint and cfg.eval.policy else "eval.checkpoint"
    if given:
        path = Path(given)
        if not path.exists():
            raise RecipeError(f"recipe: {key}: {path}: no such policy folder")
        if (path / "checkpoints").is_dir() and not (path / "model.safetensors").exists():
            found = latest_checkpoint(path)
            if found is None:
                raise RecipeError(f"recipe: {key}: the run {path} has no checkpoint (run `worldagen pretrain` first)")
            return found
        return resolve_checkpoint(path)
    found = latest_checkpoint(cfg.out_dir)
    if found is None:
        raise RecipeError(f"recipe: eval.policy: no checkpoint in {cfg.out_dir} (run `worldagen pretrain` first, "
                          "or give eval.policy=DIR)")
    return found


def load_policy(cfg: DictConfig, checkpoint: str | None = None):
    """The trained :class:`~worldagen_rl.policy.WorldAgenPolicy` a recipe evaluates or adapts, checked against it.

    With ``eval.adapter`` (a file, or a name in the policy's ``adapters/``, else in
    ``<out_dir>/ttt/adapters/``, resolved as
    :meth:`~worldagen_rl.policy.WorldAgenPolicy.adapter_file` says: the full
    ``<scene>--<settings12>`` stem, or a scene with one adapter) the adapter is put on
    the backbone and active; it must be bound to this policy's weights.
    """
    from worldagen_rl.policy import WorldAgenPolicy

    folder = policy_folder(cfg, checkpoint)
    policy = WorldAgenPolicy.from_pretrained(folder, text_encoder_path=cfg.model.text_encoder_path)
    check_fits(cfg, policy, folder)
    if cfg.eval.adapter:
        try:
            adapter = policy.adapter_file(cfg.eval.adapter, also=[Path(cfg.out_dir) / "ttt" / "adapters"])
        except CheckpointError as err:
            raise RecipeError(f"recipe: eval.adapter: {err}") from None
        policy.load_adapter(adapter)
    return policy


def make_policy_env(cfg: DictConfig, policy, task: str, *, seed: int, shift=None, workers: int | None = None,
                    render_all: bool = True):
    """The env the policy acts in (batched over ``eval.workers``) and its chunk-executing actor.

    The unit layout, scaling and instruction encoding are the policy's
    (:meth:`~worldagen_rl.policy.WorldAgenPolicy.env_transforms`); the recipe
    says where it acts (``env``) and how (``eval.replan_interval``,
    ``eval.temporal_ensemble``, ``eval.history``, ``eval.world_step``).

    Episode ``k`` is played from seed ``seed + k`` (worker ``w`` of ``W`` plays
    ``k = w, w + W, ...``, :func:`~worldagen_rl.envs.runtime.seeded_env`), so the
    episodes ``seed .. seed + N - 1`` are the same scenes whatever the number of
    workers; each step carries its episode's seed under
    :data:`~worldagen_rl.envs.runtime.SEED_KEY` for
    :func:`~worldagen_rl.train.evaluate.rollout_episodes` to pick them by.

    With ``render_all=False`` the env renders only the frames the policy reads
    (the executor's ``"render"`` flag, :mod:`worldagen_rl.envs.render`); keep
    the default wherever every frame is kept (videos, exploration, online TTT).
    """
    from functools import partial

    from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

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
    if not render_all:  # each worker declares the flag: a ParallelEnv hands its workers only the keys they declare
        factories = [partial(render_on_request, f) for f in factories]
    if workers > 1:
        # MuJoCo's warnings are readable only inside a worker: each guards its own physics
        factories = [GuardedFactory(f) for f in factories]
    base = ParallelEnv(workers, factories) if workers > 1 else SerialEnv(1, factories)
    # the model reads camera slots ("image", "wrist_image"): refuse an env that renders fewer before rolling out
    rendered = set(base.observation_spec.keys(True, True))
    lacking = [cam for cam in policy.cameras if CAMERA_KEYS[cam] not in rendered]
    if lacking:
        close_env(base)
        cameras = list(cfg.env.cameras) or "its default cameras"
        raise RecipeError(f"recipe: env.cameras: the model reads the cameras {list(policy.cameras)}; {task} with "
                          f"{cameras} renders no {', '.join(map(repr, lacking))}")
    replan, ensemble = cfg.eval.replan_interval, cfg.eval.temporal_ensemble
    env = TransformedEnv(
        base,
        Compose(
            InitTracker(),
            StepCounter(max_steps=cfg.env.horizon),  # None: the env's own horizon
            *policy.env_transforms(history=cfg.eval.history, sliding=policy.sliding(replan, ensemble)),
        ),
    )
    actor = policy.executor(replan_interval=replan, temporal_ensemble=ensemble, world_step=cfg.eval.world_step,
                            approximate_slide=cfg.eval.approximate_slide)
    if not render_all:  # the executor flags the steps whose observation the policy's unit history will read
        actor.set_reads(env.transform[-1])
    return env, actor


__all__ = [
    "Parts", "build_training", "check_fits", "check_trained_envs", "env_kwargs", "load_policy", "log_clips",
    "make_logger", "make_policy_env", "model_config", "policy_folder", "trained_env_of",
]
