"""Recipes: typed YAML configs checked before any work is done.

A recipe has groups (``env``, ``data``, ``model``, ``loss``, ``optim``,
``train``, ``eval``, ``ttt``, ``logger``); ``base: other.yaml`` at its top
merges another recipe (relative to this file) underneath it. It is merged onto the typed schema
below (OmegaConf structured configs), then ``key=value`` overrides are merged
on top, then the values that no type can check (``n <= m``, a camera the env
lacks, a store that must exist) are checked. Any problem raises a
:class:`RecipeError` whose one-line message names the key, the file and what
was expected; the CLI prints it and exits with code 2.

Examples:
    >>> recipe = load_recipe(None, ["train.steps=3", "model.m=4"])
    >>> recipe.train.steps, recipe.model.m
    (3, 4)
    >>> try:
    ...     load_recipe(None, ["model.n=5", "model.m=3"])
    ... except RecipeError as err:
    ...     print(err)
    <overrides>: model.n: expected n <= m (observation chunk no longer than the action chunk), got n=5, m=3
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException


class RecipeError(ValueError):
    """A recipe that cannot be run; the message is one line."""


@dataclass
class EnvConfig:
    name: str = "robosuite/Lift"  # a registry name (`worldagen envs` lists them)
    tasks: list[str] = field(default_factory=list)  # several env names: one multi-task model
    cameras: list[str] = field(default_factory=list)  # empty: the env's default cameras
    size: int = 64  # image height and width
    shift: dict[str, Any] = field(default_factory=dict)  # {shift name: value}, see envs/shifts.py
    horizon: Optional[int] = None  # None: the task's standard horizon


@dataclass
class DataConfig:
    store: str = "runs/${run_name}/demos"  # the trajectory store (written by collect)
    episodes: int = 100  # expert episodes to collect (per task)
    workers: int = 2  # parallel env workers while collecting
    seed: int = 0  # seed of the first collected episode; episode k uses seed + k
    action_noise: float = 0.1  # std of the noise added to executed expert actions
    missed_grasps: float = 0.0  # share of episodes that first miss the grasp and recover (Lift's expert)
    stop_after_success: int = 8  # steps recorded after the task is solved
    keep_failed: bool = False  # keep unsuccessful expert episodes
    batch_size: int = 64  # windows per training batch
    random_start: bool = False  # each window's unit grid starts at a random step below m (any step starts a unit)
    # the context's past actions in training: "executed" (what the frames followed, where the store
    # has them; else the labels) or "labels" (the targets, as before stores kept executed actions)
    context_actions: str = "executed"
    features: bool = False  # train on the frozen image encoder's cached tokens (data/features.py), not pixels


@dataclass
class ModelConfig:
    """The model group: a preset, and any WorldAgenConfig field to override it (None: the preset's).

    Cameras, image size, state and action sizes come from the store.
    """

    preset: str = "tiny"  # "tiny" or "paper"
    n: int = 1  # observation chunk length
    m: int = 5  # action chunk length
    units: int = 3  # trajectory units per window (N)
    causal: bool = False  # DESIGN.md "Decisions": frames never from inside the chunk
    backbone: Optional[str] = None  # "qwen3" or "gpt2"
    backbone_path: Optional[str] = None  # a local folder of pretrained transformers weights
    depth: Optional[int] = None
    width: Optional[int] = None
    heads: Optional[int] = None
    kv_heads: Optional[int] = None
    head_dim: Optional[int] = None
    mlp_width: Optional[int] = None
    image_encoder: Optional[str] = None  # "conv" or "vit"
    encoder_path: Optional[str] = None  # a local frozen ViT checkpoint
    freeze_encoder: Optional[bool] = None  # freeze the ViT patch encoder (always so with encoder_path)
    encoder_width: Optional[int] = None  # width of the image encoder's patch tokens
    encoder_kernel: Optional[int] = None  # conv stem kernel: 2 (disjoint patches), 3 or 4 (overlapping)
    resampler_tokens: Optional[int] = None
    decoder_width: Optional[int] = None  # width of the world head's ViT decoder
    text_encoder: str = "learned"  # "learned", "minilm" or "clip"
    text_encoder_path: Optional[str] = None  # CLIP: a local folder with the text tower
    world_model: bool = True  # False: the paper's "without world modelling" ablation
    mask: str = "strict"  # "strict" or "reference" (the authors' layout)
    dropout: Optional[float] = None
    attn_implementation: Optional[str] = None  # "sdpa" (the preset's), "eager" or "flex_attention"


@dataclass
class LossConfig:
    arm_weight: float = 1.0
    gripper_weight: float = 0.01
    obs_weight: float = 0.1
    obs_norm: str = "raw"  # "raw" or "patch" (per-patch normalised targets)


@dataclass
class OptimConfig:
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 50
    min_lr_ratio: float = 0.1  # cosine decays to lr * min_lr_ratio
    clip_grad: float = 1.0


@dataclass
class TrainConfig:
    steps: int = 1000  # optimiser steps (a fixed number, never a time budget)
    seed: int = 0
    checkpoint_every: int = 250
    log_every: int = 10
    resume: bool = False
    device: str = "cpu"
    bf16: bool = False  # autocast on a GPU
    compile: bool = False  # torch.compile the model
    threads: int = 0  # torch threads; 0 keeps torch's default
    max_bad_steps: int = 5  # stop after this many non-finite losses
    distributed: str = "ddp"  # under torchrun: "ddp" (replicas) or "fsdp" (parameters, gradients, moments sharded)


@dataclass
class EvalConfig:
    episodes: int = 50
    workers: int = 1
    # scene seeds: episode k of task (or TTT scene seed) i is seed first + 1000 i + k, whatever eval.workers,
    # where first is the split's seed. Settings are chosen on validation scenes, figures reported on test scenes.
    split: str = "validation"  # "validation" or "test"
    validation_seed: int = 100_000  # first validation scene (never used for demonstrations)
    test_seed: int = 500_000  # first test scene: a disjoint range, for reported figures only
    seed: Optional[int] = None  # an explicit first scene, overriding the split's (None: the split's seed)
    replan_interval: Optional[int] = None  # 1..m; None: m, open loop over each unit's chunk
    temporal_ensemble: Optional[float] = None  # ACT's k: re-plan every step, average the chunks' predictions
    history: Optional[int] = None  # past units kept when acting; None: units - 1
    videos: int = 2  # mp4 of the first episodes
    world_step: bool = True  # run the world step and report its prediction error
    checkpoint: str = ""  # empty: the run's last checkpoint


@dataclass
class TTTConfig:
    # "paper": the paper's TTT, whatever the fields below say of what it fixes (one AdamW step of
    # lr 5e-4 over every window into LoRA r64; TTT_PRESETS); empty: the fields as they are set
    preset: str = ""
    scenes: list[dict[str, Any]] = field(default_factory=list)  # one shift each
    explore: str = "random"  # "random", "noisy_policy" or "policy"
    explore_noise: float = 0.3
    frames: int = 60  # frames per exploration
    windows: int = 6  # windows sampled per exploration
    explorations: int = 6  # explorations (seeds) per scene
    mode: str = "lora"  # "lora" or "full"
    rank: int = 64
    alpha: int = 32
    dropout: float = 0.0
    lr: float = 5e-4
    weight_decay: float = 0.01
    clip_grad: float = 0.1
    steps: int = 1  # "single-epoch single-step"; with val_fraction > 0, the most steps early stopping may take
    optimizer: str = "adamw"  # "adamw" or "sgd"
    momentum: float = 0.0  # SGD's momentum
    val_fraction: float = 0.0  # share of the exploration's own windows held out to stop early on (0: off)
    patience: int = 2  # steps without a lower held-out loss_obs before early stopping stops
    heldout_episodes: int = 4  # shifted expert episodes for the world-model loss
    evaluate: bool = True  # roll the policy out before/after; false: the world-model loss alone (ablations)
    heldout_dir: str = ""  # where the held-out episodes are kept (empty: <out_dir>/ttt/heldout); runs may share it
    ablations: list[str] = field(default_factory=list)  # `worldagen ttt-ablations` groups (empty: all)
    seeds: list[int] = field(default_factory=lambda: [0])
    grid_frames: int = 4  # columns of the predicted-vs-real frame grid


@dataclass
class LoggerConfig:
    backend: Optional[str] = "csv"  # "csv", "tensorboard", "wandb", or empty (`logger.backend=`): off
    project: str = "worldagen"


@dataclass
class Recipe:
    run_name: str = "lift"
    out_dir: str = "runs/${run_name}"
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ttt: TTTConfig = field(default_factory=TTTConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


_CHOICES = {
    "model.preset": ("tiny", "paper"),
    "model.backbone": ("qwen3", "gpt2", None),
    "model.text_encoder": ("learned", "minilm", "clip"),
    "model.image_encoder": ("conv", "vit", None),
    "model.mask": ("strict", "reference"),
    "model.attn_implementation": ("sdpa", "eager", "flex_attention", None),
    "loss.obs_norm": ("raw", "patch"),
    "data.context_actions": ("executed", "labels"),
    "ttt.explore": ("random", "noisy_policy", "policy"),
    "train.distributed": ("ddp", "fsdp"),
    "ttt.mode": ("lora", "full"),
    "ttt.preset": ("", "paper"),
    "ttt.optimizer": ("adamw", "sgd"),
    "logger.backend": ("csv", "tensorboard", "wandb", "", None),
    "eval.split": ("validation", "test"),
}
#: what a TTT preset fixes; a recipe that sets one of these keys to another value is refused
TTT_PRESETS = {
    "paper": {"steps": 1, "lr": 5e-4, "optimizer": "adamw", "weight_decay": 0.01, "clip_grad": 0.1,
              "mode": "lora", "rank": 64, "alpha": 32, "dropout": 0.0, "val_fraction": 0.0},
}
_POSITIVE = (
    "env.size", "data.episodes", "data.workers", "data.batch_size", "model.n", "model.m",
    "model.units", "train.steps", "train.checkpoint_every", "train.log_every", "eval.episodes",
    "eval.workers", "ttt.frames", "ttt.windows", "ttt.explorations", "ttt.rank", "ttt.steps",
)


def _select(cfg: DictConfig, key: str):
    return OmegaConf.select(cfg, key)


def _check_values(cfg: DictConfig, where: str) -> None:
    def fail(key: str, msg: str):
        raise RecipeError(f"{where}: {key}: {msg}")

    for key, choices in _CHOICES.items():
        value = _select(cfg, key)
        if value not in choices:
            fail(key, f"expected one of {[c for c in choices if c is not None]}, got {value!r}")
    for key in _POSITIVE:
        value = _select(cfg, key)
        if value < 1:
            fail(key, f"expected a positive integer, got {value}")
    n, m = cfg.model.n, cfg.model.m
    if n > m:
        fail("model.n", f"expected n <= m (observation chunk no longer than the action chunk), got n={n}, m={m}")
    for key in ("data.action_noise", "optim.lr", "ttt.lr", "optim.clip_grad", "ttt.clip_grad"):
        if _select(cfg, key) < 0:
            fail(key, f"expected a non-negative number, got {_select(cfg, key)}")
    if not 0.0 <= cfg.data.missed_grasps <= 1.0:
        fail("data.missed_grasps", f"expected a share in [0, 1], got {cfg.data.missed_grasps}")
    interval = cfg.eval.replan_interval
    if interval is not None and not 1 <= interval <= m:
        fail("eval.replan_interval", f"expected null or an integer in [1, m={m}], got {interval}")
    if cfg.eval.temporal_ensemble is not None:
        if cfg.eval.temporal_ensemble < 0:
            fail("eval.temporal_ensemble", f"expected null or a number >= 0, got {cfg.eval.temporal_ensemble}")
        if interval not in (None, 1):
            fail("eval.temporal_ensemble", f"re-plans every step: eval.replan_interval must be null or 1, got {interval}")
    _check_seeds(cfg, fail)
    if not 0.0 <= cfg.ttt.val_fraction < 1.0:
        fail("ttt.val_fraction", f"expected a share in [0, 1), got {cfg.ttt.val_fraction}")
    if cfg.ttt.patience < 1:
        fail("ttt.patience", f"expected a positive integer, got {cfg.ttt.patience}")
    if cfg.ttt.preset:
        default = TTTConfig()
        for key, value in TTT_PRESETS[cfg.ttt.preset].items():
            set_to = cfg.ttt[key]
            if set_to != value and set_to != getattr(default, key):
                fail(f"ttt.{key}", f"ttt.preset={cfg.ttt.preset} fixes it to {value!r}, the recipe sets {set_to!r}; "
                                   "drop one of the two")


#: scene seeds a split spans per task (or TTT scene seed): episode k < 1000 of task i is first + 1000 i + k
SCENES_PER_TASK = 1000


def eval_seed(cfg: DictConfig) -> int:
    """The first evaluation scene: ``eval.seed`` if set, else the seed of ``eval.split``.

    Examples:
        >>> eval_seed(load_recipe(None)), eval_seed(load_recipe(None, ["eval.split=test"]))
        (100000, 500000)
    """
    if cfg.eval.seed is not None:
        return cfg.eval.seed
    return cfg.eval.validation_seed if cfg.eval.split == "validation" else cfg.eval.test_seed


def _split_span(cfg: DictConfig) -> int:
    """How many scene seeds one split spans: 1000 per task or TTT scene seed."""
    blocks = max(len(task_names(cfg)), max(cfg.ttt.seeds, default=0) + 1)
    return SCENES_PER_TASK * blocks


def _check_seeds(cfg: DictConfig, fail) -> None:
    """Validation, test and demonstration seeds never meet."""
    if cfg.eval.episodes > SCENES_PER_TASK:
        fail("eval.episodes", f"expected at most {SCENES_PER_TASK} (task i's scenes start 1000 after task i-1's), "
                              f"got {cfg.eval.episodes}")
    span = _split_span(cfg)
    val, test = cfg.eval.validation_seed, cfg.eval.test_seed
    if val < 0 or test < 0:
        fail("eval.validation_seed" if val < 0 else "eval.test_seed", "expected a non-negative seed")
    if val < test + span and test < val + span:
        fail("eval.test_seed", f"the test scenes [{test}, {test + span}) overlap the validation scenes "
                               f"[{val}, {val + span}); expected disjoint ranges")
    # demonstrations of task i: data.seed + 1,000,000 i + k, k below the collection's attempts (3x + 2 workers)
    attempts = 3 * cfg.data.episodes + 2 * cfg.data.workers
    for i in range(len(task_names(cfg))):
        low = cfg.data.seed + 1_000_000 * i
        for key, first in (("eval.validation_seed", val), ("eval.test_seed", test)):
            if low < first + span and first < low + attempts:
                fail("data.seed", f"task {i}'s demonstrations [{low}, {low + attempts}) may use the scenes of "
                                  f"{key.split('.')[1].split('_')[0]} [{first}, {first + span}); expected disjoint seeds")


def check_env(cfg: DictConfig, where: str) -> None:
    """Check the env names and cameras against the registry (imports the env modules)."""
    from worldagen_rl.envs.experts import takes_missed_grasps
    from worldagen_rl.envs.registry import env_info

    for i, name in enumerate(task_names(cfg)):
        key = f"env.tasks[{i}]" if cfg.env.tasks else "env.name"
        try:
            info = env_info(name)
        except ValueError as err:
            raise RecipeError(f"{where}: {key}: {err}") from None
        if cfg.data.missed_grasps > 0 and not takes_missed_grasps(name):
            raise RecipeError(
                f"{where}: data.missed_grasps: the {name} expert cannot show a missed grasp "
                f"(only robosuite/Lift's can); expected 0, got {cfg.data.missed_grasps}"
            )
        for cam in cfg.env.cameras:
            if cam not in info.cameras:
                raise RecipeError(
                    f"{where}: env.cameras: {name} has no camera {cam!r}; expected some of {list(info.cameras)}"
                )


def task_names(cfg: DictConfig) -> list[str]:
    """The env names a recipe trains on: ``env.tasks`` or ``[env.name]``."""
    return list(cfg.env.tasks) or [cfg.env.name]


def store_paths(cfg: DictConfig) -> list[Path]:
    """The trajectory store of each task: ``data.store`` itself for one task, ``data.store/<task>`` for several."""
    names = task_names(cfg)
    root = Path(cfg.data.store)
    return [root] if len(names) == 1 else [root / name.replace("/", "_") for name in names]


def check_store(cfg: DictConfig, where: str) -> None:
    """Check that the recipe's trajectory store exists (before pretraining); one per task for several tasks."""
    for path in store_paths(cfg):
        if not (path / "meta.json").is_file():
            raise RecipeError(
                f"{where}: data.store: expected an existing trajectory store (run `worldagen collect` first), "
                f"no {path / 'meta.json'}"
            )


def _read_layers(path: Path, seen: tuple = ()) -> list[DictConfig]:
    """The YAML files of a recipe, its ``base:`` chain first (each tagged with its file)."""
    if path.resolve() in seen:
        raise RecipeError(f"{path}: base: the chain of base recipes loops")
    if not path.is_file():
        raise RecipeError(f"{path}: no such recipe file")
    try:
        loaded = OmegaConf.load(path)
    except Exception as err:  # yaml errors come in many types
        raise RecipeError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(loaded, DictConfig):
        raise RecipeError(f"{path}: expected a mapping of groups at the top level")
    layers = []
    base = loaded.pop("base", None)
    if base is not None:
        layers = _read_layers(path.parent / str(base), seen + (path.resolve(),))
    loaded["__file__"] = str(path)
    return layers + [loaded]


def load_recipe(path: str | Path | None, overrides: list[str] = ()) -> DictConfig:
    """Load, merge and check a recipe.

    Args:
        path: a YAML file, or ``None`` for the embedded defaults (the quickstart).
        overrides: ``key=value`` strings, applied after the file.

    Returns:
        the resolved recipe (a read-only :class:`~omegaconf.DictConfig`).

    Raises:
        RecipeError: with a one-line message naming the key and the file.
    """
    where = str(path) if path is not None else "<defaults>"
    cfg = OmegaConf.structured(Recipe)
    try:
        if path is not None:
            for layer in _read_layers(Path(path)):
                where = layer.pop("__file__")
                cfg = OmegaConf.merge(cfg, layer)
            where = str(path)
        if overrides:
            where = "<overrides>" if path is None else f"{where} (with overrides)"
            bad = [o for o in overrides if "=" not in o]
            if bad:
                raise RecipeError(f"{where}: {bad[0]!r}: expected key=value")
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as err:
        # a merge error (e.g. a value where a section belongs) carries its text in str(err), not err.msg
        text = err.msg or str(err) or type(err).__name__
        raise RecipeError(f"{where}: {err.full_key or '?'}: {text.splitlines()[0]}") from None
    _check_values(cfg, where)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def save_recipe(cfg: DictConfig, path: str | Path) -> None:
    """Write the resolved recipe as JSON (atomically) beside a checkpoint or result."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(OmegaConf.to_container(cfg, resolve=True), indent=2))
    tmp.replace(path)


def recipe_from_json(path: str | Path) -> DictConfig:
    """Read back a recipe saved by :func:`save_recipe` (checked again)."""
    data = json.loads(Path(path).read_text())
    cfg = OmegaConf.merge(OmegaConf.structured(Recipe), OmegaConf.create(data))
    _check_values(cfg, str(path))
    return cfg
