"""Recipes: typed YAML configs checked before any work is done.

A recipe has groups (``env``, ``data``, ``model``, ``loss``, ``optim``,
``train``, ``eval``, ``ttt``, ``logger``); ``base: other.yaml`` at its top
merges another recipe (relative to this file) underneath it, and ``base: [a.yaml, b.yaml]``
several, each over the ones before it (each relative to the file naming it). It is merged onto the typed schema
below (OmegaConf structured configs), then ``key=value`` overrides are merged
on top, then the values that no type can check (``n <= m``, a camera the env
lacks, a store that must exist) are checked. Any problem raises a
:class:`RecipeError` whose one-line message names the key, the file and what
was expected; the CLI prints it and exits with code 2. What comes out is a
frozen :class:`Recipe` of frozen groups: the typed objects the runtime takes
(a function that reads one group takes that group), resolved once at the
edge; :func:`with_values` makes a variant, :func:`recipe_dict` the plain
mapping a result records.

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

import functools
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from worldagen_rl.errors import RecipeError
from worldagen_rl.io import write_atomic
from worldagen_rl.models.config import PRESET_VALUES


#: the results a TTT run keeps and reuses (:mod:`worldagen_rl.ttt.identity`): a scene's figures before TTT, its
#: exploration and adaptation, its online adaptation, whether it adapts, its shift detection, a run's calibration
KEPT_RESULTS = ("before", "adaptation", "online", "trigger", "detection", "calibration")


def read_by(*kinds: str, added: bool = False) -> dict[str, Any]:
    """The metadata of a recipe field that kept TTT results read: which of :data:`KEPT_RESULTS` (none: ``()``).

    A result kept under other values of a setting it reads is refused, one of settings it never reads is kept
    (:func:`worldagen_rl.ttt.identity.depends`). On a group's field (``Recipe.env``) the kinds stand for every
    key of the group that declares none of its own. ``added``: a setting newer than results already kept, which
    at its default leaves their keys as they were (it enters a key only where it is set to another value).

    Examples:
        >>> read_by("before", "calibration")
        {'read_by': ('before', 'calibration')}
        >>> read_by("before", added=True)
        {'read_by': ('before',), 'added': True}
    """
    unknown = [k for k in kinds if k not in KEPT_RESULTS]
    if unknown:
        raise ValueError(f"read_by: {unknown[0]!r} is not a kept TTT result; expected some of {', '.join(KEPT_RESULTS)}")
    return {"read_by": kinds, "added": True} if added else {"read_by": kinds}


@dataclass(frozen=True)
class EnvConfig:
    name: str = "robosuite/Lift"  # a registry name (`worldagen envs` lists them)
    tasks: list[str] = field(default_factory=list)  # several env names: one multi-task model
    cameras: list[str] = field(default_factory=list)  # empty: the env's default cameras
    size: int = 64  # image height and width
    shift: dict[str, Any] = field(default_factory=dict)  # {shift name: value}, see envs/shifts.py
    horizon: Optional[int] = None  # None: the task's standard horizon
    # LIBERO scenes: draw the visual meshes with fewer triangles (vertex clustering on a grid of this many cells,
    # envs/render.py cluster_visual_meshes); None: the meshes as they ship. Physics untouched
    mesh_cells: Optional[int] = field(default=None, metadata=read_by("before", "calibration", added=True))


@dataclass(frozen=True)
class DataConfig:
    store: str = "runs/${run_name}/demos"  # the trajectory store (written by collect)
    episodes: int = 100  # expert episodes to collect (per task)
    workers: int = 2  # parallel env workers while collecting
    seed: int = 0  # seed of the first collected episode; episode k uses seed + k
    # std of the noise added to executed expert actions
    action_noise: float = field(default=0.1, metadata=read_by("before"))
    missed_grasps: float = 0.0  # share of episodes that first miss the grasp and recover (Lift's expert)
    stop_after_success: int = field(default=8, metadata=read_by("before"))  # steps recorded after the task is solved
    keep_failed: bool = False  # keep unsuccessful expert episodes
    batch_size: int = 64  # windows per training batch
    random_start: bool = False  # each window's unit grid starts at a random step below m (any step starts a unit)
    # the context's past actions in training: "executed" (what the frames followed, where the store
    # has them; else the labels) or "labels" (the targets, as before stores kept executed actions)
    context_actions: str = field(default="executed", metadata=read_by("before"))
    features: bool = False  # train on the frozen image encoder's cached tokens (data/features.py), not pixels


#: WorldAgenConfig fields no recipe sets: the stores and envs give the sizes and cameras, the loss group its weights
MODEL_FROM_DATA = ("cameras", "image_size", "instruction_dim", "state_dim", "vector_dim", "action_dim", "gripper",
                   "arm_weight", "gripper_weight", "obs_weight", "obs_norm")


def _model_group():
    """The recipe's ``model`` group: :class:`~worldagen_rl.models.config.WorldAgenConfig`'s own fields and defaults.

    One schema, one place for defaults: every field a recipe may set is the
    config's field of the same name, type and default (the tiny preset's), its
    help the config's docstring; ``preset`` starts from another preset's values
    (:data:`~worldagen_rl.models.config.PRESET_VALUES`, applied under the
    recipe's own), ``text_encoder_path`` is where this machine keeps the text
    encoder's files. Cameras, sizes and the loss weights are not here
    (:data:`MODEL_FROM_DATA`).
    """
    import dataclasses
    import types
    import typing

    from worldagen_rl.models.config import WorldAgenConfig

    hints = typing.get_type_hints(WorldAgenConfig)
    fields = [("preset", str, field(default="tiny"))]
    for f in dataclasses.fields(WorldAgenConfig):
        if f.name.startswith("_") or f.name in MODEL_FROM_DATA:
            continue
        hint = hints[f.name]
        if isinstance(hint, types.UnionType):  # OmegaConf reads Optional[X], not X | None
            hint = Optional[next(a for a in typing.get_args(hint) if a is not type(None))]
        fields.append((f.name, hint, field(default=f.default)))
    fields.append(("text_encoder_path", Optional[str], field(default=None)))
    return dataclasses.make_dataclass("ModelConfig", fields, frozen=True,
                                      namespace={"__doc__": _model_group.__doc__.split("\n\n")[1], "__module__": __name__})


ModelConfig = _model_group()
#: help of the model keys that are not WorldAgenConfig fields
_MODEL_HELP = {"preset": '"tiny" or "paper": the preset whose values the recipe starts from (its own keys win)',
               "text_encoder_path": "CLIP or MiniLM: a local folder with the text encoder on this machine"}


@dataclass(frozen=True)
class LossConfig:
    arm_weight: float = 1.0  # weight of the arm-action loss
    gripper_weight: float = 0.01  # weight of the gripper-action loss
    obs_weight: float = 0.1  # weight of the world-model (predicted frames) loss
    obs_norm: str = "raw"  # "raw" or "patch" (per-patch normalised targets)


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-3  # peak AdamW learning rate (after the warm-up)
    weight_decay: float = 0.01  # AdamW weight decay
    warmup_steps: int = 50  # linear warm-up steps
    min_lr_ratio: float = 0.1  # cosine decays to lr * min_lr_ratio
    clip_grad: float = 1.0  # gradient-norm clip (> 0)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000  # optimiser steps (a fixed number, never a time budget)
    seed: int = 0  # torch seed of the initial weights and the batches (plus the rank)
    checkpoint_every: int = 250  # optimiser steps between checkpoints
    log_every: int = 10  # optimiser steps between logged losses
    resume: bool = False  # go on from out_dir's last checkpoint
    device: str = "cpu"  # the torch device to train on: "cpu", "cuda", "cuda:1", "mps"
    bf16: bool = False  # autocast on a GPU
    compile: bool = False  # torch.compile the model
    threads: int = 0  # torch threads; 0 keeps torch's default
    peak_flops: Optional[float] = None  # FLOP/s that MFU is measured against; None: the card's table or a CPU probe
    max_bad_steps: int = 5  # stop after this many non-finite losses
    distributed: str = "ddp"  # under torchrun: "ddp" (replicas) or "fsdp" (parameters, gradients, moments sharded)
    eval_every: int = 0  # evaluate the current weights in the env every this many steps (0: never); keeps checkpoints/best
    eval_episodes: int = 4  # episodes per task of each such evaluation (eval.seed's seeds)


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 50  # episodes per task
    workers: int = field(default=1, metadata=read_by())  # parallel env workers while evaluating
    # scene seeds: episode k of task (or TTT scene seed) i is seed first + 1000 i + k, whatever eval.workers,
    # where first is the split's seed. Settings are chosen on validation scenes, figures reported on test scenes.
    split: str = "validation"  # "validation" or "test"
    validation_seed: int = 100_000  # first validation scene (never used for demonstrations)
    test_seed: int = 500_000  # first test scene: a disjoint range, for reported figures only
    seed: Optional[int] = None  # an explicit first scene, overriding the split's (None: the split's seed)
    # a benchmark with official initial states (LIBERO's 50 per task): the test split plays these, in order
    # (empty: the first eval.episodes of them); the validation split plays seeded placements, never these
    init_states: list[int] = field(default_factory=list, metadata=read_by())  # TTT and detection play placements
    replan_interval: Optional[int] = None  # 1..m; None: m, open loop over each unit's chunk
    temporal_ensemble: Optional[float] = None  # ACT's k: re-plan every step, average the chunks' predictions
    history: Optional[int] = None  # past units kept when acting; None: units - 1
    videos: int = field(default=2, metadata=read_by())  # mp4 of the first episodes
    world_step: bool = True  # run the world step and report its prediction error
    # keep the key/value cache when the context slides (oldest unit dropped, positions re-based): one unit's
    # compute per step instead of a full recompute, but approximate: on 150 Lift test scenes of three quickstart
    # policies 145 solved against 147 exact, 0 won, 2 lost (benchmarks/sliding_cache.py); qwen3 only
    approximate_slide: bool = False
    # a checkpoint folder of the run; empty: the run's last checkpoint
    checkpoint: str = field(default="", metadata=read_by())
    # a policy folder, or a run folder (its last checkpoint); empty: out_dir's; the model group is then unneeded
    policy: str = field(default="", metadata=read_by())
    # a saved LoRA adapter to act with: a .safetensors file, or a name in the policy's adapters/: the full
    # <scene>--<settings12> stem, or a scene's name where that scene has exactly one adapter
    adapter: str = field(default="", metadata=read_by())
    # act in an env the policy was not trained on (its trained_on.json); a shift of a trained env (env.shift,
    # a LIBERO-PRO perturbation libero/<suite>_<perturbation> of a trained libero/<suite>) is not another env
    allow_other_env: bool = False
    # where the episodes are played: "local" (this process and its eval.workers env workers) or "ray" (shards of
    # ray.shard_episodes seeds, each a Ray task; the ray group); the same seeds give the same episodes either way,
    # so no kept result reads it
    backend: str = field(default="local", metadata=read_by())


@dataclass(frozen=True)
class TTTConfig:
    # "paper": the paper's TTT, whatever the fields below say of what it fixes (random exploration, one AdamW
    # step of lr 5e-4 over every window into LoRA r64; TTT_PRESETS); empty: the fields as they are set
    preset: str = field(default="", metadata=read_by())
    scenes: list[dict[str, Any]] = field(default_factory=list, metadata=read_by())  # one shift each
    # how a scene is explored: "policy" (the pretrained actor itself, chosen on Lift validation scenes,
    # docs/results/ttt_lift), "noisy_policy" (its actions plus Gaussian noise) or "random" (the paper's)
    explore: str = field(default="policy", metadata=read_by("adaptation"))
    # std of the noise on the policy's actions (explore: noisy_policy)
    explore_noise: float = field(default=0.3, metadata=read_by("adaptation"))
    frames: int = field(default=60, metadata=read_by("before", "adaptation"))  # frames per exploration
    windows: int = field(default=10, metadata=read_by("adaptation"))  # windows sampled per exploration (the paper: 6)
    explorations: int = field(default=6, metadata=read_by("adaptation"))  # explorations (seeds) per scene
    # "lora", "full" (every backbone weight) or "obs_query" (only the world model's query embeddings)
    mode: str = field(default="lora", metadata=read_by("adaptation", "online"))
    rank: int = field(default=64, metadata=read_by("adaptation", "online"))  # LoRA rank
    # LoRA alpha (the update is scaled by alpha / rank)
    alpha: int = field(default=32, metadata=read_by("adaptation", "online"))
    dropout: float = field(default=0.0, metadata=read_by("adaptation", "online"))  # LoRA dropout, in [0, 1)
    lr: float = field(default=5e-4, metadata=read_by("adaptation", "online"))  # learning rate of the adaptation (> 0)
    # weight decay of the adaptation
    weight_decay: float = field(default=0.01, metadata=read_by("adaptation", "online"))
    # gradient-norm clip of the adaptation (> 0)
    clip_grad: float = field(default=0.1, metadata=read_by("adaptation", "online"))
    # up to 10 steps, stopped early on a quarter of the exploration's windows (chosen on Lift validation scenes,
    # docs/results/ttt_lift; ttt.preset=paper is the paper's "single-epoch single-step")
    steps: int = field(  # with val_fraction > 0, the most steps early stopping may take
        default=10, metadata=read_by("adaptation"))
    optimizer: str = field(default="adamw", metadata=read_by("adaptation", "online"))  # "adamw" or "sgd"
    momentum: float = field(default=0.0, metadata=read_by("adaptation", "online"))  # SGD's momentum
    # share of the exploration's own windows held out to stop early on (0: off)
    val_fraction: float = field(default=0.25, metadata=read_by("adaptation"))
    # steps without a lower held-out loss_obs before early stopping stops
    patience: int = field(default=2, metadata=read_by("adaptation"))
    # share of the exploration's windows (the last explorations', after early stopping's) that judge whether a
    # scene's adaptation is kept: undone (the policy as pretrained, the figures after are the ones before) unless
    # its loss_obs there fell (0: off; issue 35's guard)
    guard_fraction: float = field(default=0.0, metadata=read_by("adaptation", added=True))
    # shifted expert episodes for the world-model loss
    heldout_episodes: int = field(default=4, metadata=read_by("before"))
    # the pretrained policy's own episodes in the scene (ttt.frames steps each), the second world-model loss (0: off)
    rollout_episodes: int = field(default=4, metadata=read_by("before"))
    # roll the policy out before/after; false: the world-model loss alone (ablations)
    evaluate: bool = field(default=True, metadata=read_by("before"))
    # where the held-out episodes are kept (empty: <out_dir>/ttt/heldout); runs may share it
    heldout_dir: str = field(default="", metadata=read_by())
    # `worldagen ttt-ablations` groups (empty: all)
    ablations: list[str] = field(default_factory=list, metadata=read_by())
    # each samples the scene (a range shift) and seeds its exploration
    seeds: list[int] = field(default_factory=lambda: [0], metadata=read_by())
    grid_frames: int = field(default=4, metadata=read_by())  # columns of the predicted-vs-real frame grid
    # per scene: "always" explore and adapt; "never" no TTT (after = before); "auto" act ttt.detect_units units
    # in ttt.explorations episodes and adapt only where the shift detector (calibrated on unshifted validation
    # episodes) fires
    trigger: str = field(default="always", metadata=read_by("trigger"))
    # units of acting the shift detector judges a scene on (ttt.trigger=auto, worldagen detect)
    detect_units: int = field(default=4, metadata=read_by("detection", "calibration"))
    # adapt while acting: one ttt.lr step of loss_obs after each executed unit, on its latest units
    online: bool = field(default=False, metadata=read_by("online"))


@dataclass(frozen=True)
class LoggerConfig:
    backend: Optional[str] = "csv"  # "csv", "tensorboard", "wandb", "mlflow" (TorchRL's loggers), or empty (`logger.backend=`): off
    project: str = "worldagen"  # the wandb project


@dataclass(frozen=True)
class RayConfig:
    """Where and how Ray runs the tasks of ``eval.backend=ray`` (docs/ray.md)."""

    # the cluster to join ("auto", "ray://head:10001"); null: RAY_ADDRESS where it is set, else a local cluster
    address: Optional[str] = None
    num_cpus: float = 1.0  # CPUs each Ray task reserves (set it to eval.workers where a shard runs env workers)
    num_gpus: float = 0.0  # GPUs each Ray task reserves
    shard_episodes: int = 10  # episodes per Ray task: more spends less on env and policy start-up, fewer balances better
    max_retries: int = 3  # times Ray runs a task again whose worker process died (a shard is replayed whole)


@dataclass(frozen=True)
class Recipe:
    run_name: str = "lift"  # names the run: out_dir and data.store default to runs/<run_name>
    out_dir: str = "runs/${run_name}"  # the run folder: checkpoints, logs, eval and ttt results
    env: EnvConfig = field(default_factory=EnvConfig, metadata=read_by("before", "calibration"))
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig, metadata=read_by("before", "calibration"))
    ttt: TTTConfig = field(default_factory=TTTConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    ray: RayConfig = field(default_factory=RayConfig)


_CHOICES = {
    "model.preset": ("tiny", "paper"),
    "model.backbone": ("qwen3", "gpt2"),
    "model.text_encoder": ("learned", "minilm", "clip"),
    "model.image_encoder": ("conv", "vit"),
    "model.encoder_kernel": (2, 3, 4),
    "model.mask": ("strict", "reference"),
    "model.attn_implementation": ("sdpa", "eager", "flex_attention"),
    "loss.obs_norm": ("raw", "patch"),
    "data.context_actions": ("executed", "labels"),
    "ttt.explore": ("random", "noisy_policy", "policy"),
    "train.distributed": ("ddp", "fsdp"),
    "ttt.mode": ("lora", "full", "obs_query"),
    "ttt.preset": ("", "paper"),
    "ttt.optimizer": ("adamw", "sgd"),
    "ttt.trigger": ("always", "never", "auto"),
    "logger.backend": ("csv", "tensorboard", "wandb", "mlflow", "", None),
    "eval.split": ("validation", "test"),
    "eval.backend": ("local", "ray"),
}
#: the groups of ``worldagen ttt-ablations`` (the keys of :data:`worldagen_rl.ttt.ablations.ABLATIONS`,
#: listed here as every choice key repeats its owner's values: the recipe module imports no runner)
TTT_ABLATION_GROUPS = ("rank", "samples", "mode", "explore", "adaptation", "optimizer", "trigger", "online")
#: what a TTT preset fixes; a recipe that sets one of these keys to another value is refused
TTT_PRESETS = {
    "paper": {"explore": "random", "steps": 1, "lr": 5e-4, "optimizer": "adamw", "weight_decay": 0.01, "clip_grad": 0.1,
              "mode": "lora", "rank": 64, "alpha": 32, "dropout": 0.0, "val_fraction": 0.0},
}
#: integers >= 1 (None passes where the schema allows it: the preset's or the task's value)
_POSITIVE = (
    "env.size", "env.horizon", "data.episodes", "data.workers", "data.batch_size", "model.n", "model.m",
    "model.units", "model.depth", "model.width", "model.heads", "model.kv_heads", "model.head_dim",
    "model.mlp_width", "model.encoder_width", "model.resampler_tokens", "model.decoder_width", "model.patch_size",
    "model.encoder_depth", "model.encoder_heads", "model.encoder_patch_size", "model.resampler_depth",
    "model.decoder_depth", "model.decoder_heads",
    "train.steps", "train.checkpoint_every", "train.log_every", "eval.episodes", "eval.workers",
    "train.eval_episodes",
    "ttt.frames", "ttt.windows", "ttt.explorations", "ttt.rank", "ttt.steps", "ttt.patience",
    "ttt.detect_units", "ray.shard_episodes", "env.mesh_cells",
)
#: numbers > 0 (a zero learning rate or clip leaves the weights unchanged)
_POSITIVE_NUMBERS = ("optim.lr", "optim.clip_grad", "ttt.lr", "ttt.clip_grad", "ttt.alpha")
#: integers or numbers >= 0
_NON_NEGATIVE = (
    "data.seed", "data.action_noise", "data.stop_after_success", "loss.arm_weight", "loss.gripper_weight",
    "loss.obs_weight", "optim.weight_decay", "optim.warmup_steps", "train.seed", "train.threads",
    "train.max_bad_steps", "eval.seed", "eval.validation_seed", "eval.test_seed", "eval.temporal_ensemble", "eval.history", "eval.videos",
    "ttt.explore_noise", "ttt.weight_decay", "ttt.heldout_episodes", "ttt.rollout_episodes", "ttt.grid_frames",
    "ttt.momentum", "ray.num_cpus", "ray.num_gpus", "ray.max_retries",
)
#: shares in [0, 1]
_SHARES = ("data.missed_grasps", "optim.min_lr_ratio")
#: dropout probabilities in [0, 1)
_DROPOUTS = ("model.dropout", "ttt.dropout")
#: numeric keys checked elsewhere in :func:`_check_values` (``model.encoder_kernel`` is a choice)
_OTHER_NUMBERS = ("model.encoder_kernel", "eval.replan_interval", "ttt.seeds", "eval.init_states", "ttt.val_fraction", "ttt.guard_fraction", "train.eval_every",
                  "train.peak_flops")


def recipe_value(cfg, key: str):
    """The value of a dotted key (``"ttt.lr"``) in a recipe.

    Examples:
        >>> recipe_value(load_recipe(None), "ttt.lr")
        0.0005
    """
    return functools.reduce(getattr, key.split("."), cfg)


def _float_keys(schema=Recipe, prefix: str = "") -> list[str]:
    """Every key of the schema typed ``float`` (or ``Optional[float]``)."""
    import dataclasses
    import typing

    keys = []
    for name, hint in typing.get_type_hints(schema).items():
        if dataclasses.is_dataclass(hint):
            keys += _float_keys(hint, f"{prefix}{name}.")
        elif hint is float or float in typing.get_args(hint):
            keys.append(prefix + name)
    return keys


def check_shift(spec, key: str, where: str) -> None:
    """Check one shift mapping (``env.shift``, ``ttt.scenes[i]``) against the shift registry, name by name.

    Examples:
        >>> check_shift({"mass": 2.0, "light": [0.2, 0.5]}, "env.shift", "lift.yaml")
        >>> try:
        ...     check_shift({"mass": -3}, "ttt.scenes[0]", "lift.yaml")
        ... except RecipeError as err:
        ...     print(err)
        lift.yaml: ttt.scenes[0].mass: shift 'mass': value -3.0 is outside (0.0, 100.0]
    """
    if not spec:
        return
    from worldagen_rl.envs.shifts import make_shift  # imports mujoco: only for a recipe that shifts

    for name, value in spec.items():
        try:
            make_shift({name: value}, seed=0)
        except (ValueError, TypeError) as err:
            raise RecipeError(f"{where}: {key}.{name}: {err}") from None


def _check_values(cfg: Recipe, where: str) -> None:
    def fail(key: str, msg: str):
        raise RecipeError(f"{where}: {key}: {msg}")

    for key in _float_keys():  # NaN passes every comparison below: refuse it (and infinities) first
        value = recipe_value(cfg, key)
        if value is not None and not math.isfinite(value):
            fail(key, f"expected a finite number, got {value}")
    for key, choices in _CHOICES.items():
        value = recipe_value(cfg, key)
        if value not in choices:
            fail(key, f"expected one of {[c for c in choices if c is not None]}, got {value!r}")
    for keys, ok, expected in (
        (_POSITIVE, lambda v: v >= 1, "a positive integer"),
        (_POSITIVE_NUMBERS, lambda v: v > 0, "a positive number"),
        (_NON_NEGATIVE, lambda v: v >= 0, "a non-negative number"),
        (_SHARES, lambda v: 0 <= v <= 1, "a share in [0, 1]"),
        (_DROPOUTS, lambda v: 0 <= v < 1, "a probability in [0, 1)"),
    ):
        for key in keys:
            value = recipe_value(cfg, key)
            if value is not None and not ok(value):
                kind = expected.replace("number", "integer") if isinstance(value, int) else expected
                fail(key, f"expected {kind}, got {value}")
    n, m = cfg.model.n, cfg.model.m
    if n > m:
        fail("model.n", f"expected n <= m (observation chunk no longer than the action chunk), got n={n}, m={m}")
    if cfg.train.eval_every < 0:
        fail("train.eval_every", f"expected 0 (off) or a positive number of steps, got {cfg.train.eval_every}")
    if cfg.train.peak_flops is not None and not cfg.train.peak_flops > 0:
        fail("train.peak_flops", f"expected null or a positive FLOP/s, got {cfg.train.peak_flops}")
    states = list(cfg.eval.init_states)
    if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in states) or len(set(states)) < len(states):
        fail("eval.init_states", f"expected distinct official initial-state indices (0, 1, ...), got {states}")
    interval = cfg.eval.replan_interval
    if interval is not None and not 1 <= interval <= m:
        fail("eval.replan_interval", f"expected null or an integer in [1, m={m}], got {interval}")
    if cfg.eval.temporal_ensemble is not None and interval not in (None, 1):
        fail("eval.temporal_ensemble", f"re-plans every step: eval.replan_interval must be null or 1, got {interval}")
    if cfg.eval.approximate_slide and ((interval or m) < m or cfg.eval.temporal_ensemble is not None):
        fail("eval.approximate_slide", "keeps the cache of a full context, but re-planning inside a unit "
             "(eval.replan_interval < m or eval.temporal_ensemble) acts without a cache")
    for key in ("out_dir", "data.store"):
        if not str(recipe_value(cfg, key)).strip():
            fail(key, "expected a path, got an empty string")
    for key in ("env.tasks", "env.cameras"):
        values = list(recipe_value(cfg, key))
        repeated = sorted({v for v in values if values.count(v) > 1})
        if repeated:
            fail(key, f"{repeated[0]!r} is given more than once")
    tasks = len(cfg.env.tasks) or 1
    if cfg.data.batch_size % tasks:  # each task's store gives batch_size / tasks windows
        fail("data.batch_size", f"expected a multiple of the {tasks} tasks (each gives an equal share), "
                                f"got {cfg.data.batch_size}")
    if not cfg.ttt.seeds:
        fail("ttt.seeds", "expected at least one seed, got []")
    for i, seed in enumerate(cfg.ttt.seeds):
        if seed < 0:
            fail(f"ttt.seeds[{i}]", f"expected a non-negative integer, got {seed}")
    for i, group in enumerate(cfg.ttt.ablations):
        if group not in TTT_ABLATION_GROUPS:
            fail(f"ttt.ablations[{i}]", f"expected one of {list(TTT_ABLATION_GROUPS)}, got {group!r}")
    if _parse_device(cfg.train.device) is None:
        fail("train.device", f"{cfg.train.device!r} is not a device torch knows (e.g. cpu, cuda, cuda:1, mps)")
    check_shift(cfg.env.shift, "env.shift", where)
    for i, scene in enumerate(cfg.ttt.scenes):
        check_shift(scene, f"ttt.scenes[{i}]", where)
    _check_seeds(cfg, fail)
    if not 0.0 <= cfg.ttt.val_fraction < 1.0:
        fail("ttt.val_fraction", f"expected a share in [0, 1), got {cfg.ttt.val_fraction}")
    if not 0.0 <= cfg.ttt.guard_fraction < 1.0 or cfg.ttt.val_fraction + cfg.ttt.guard_fraction >= 1.0:
        fail("ttt.guard_fraction", f"expected a share in [0, 1) that leaves windows to train on beside "
                                   f"ttt.val_fraction={cfg.ttt.val_fraction}, got {cfg.ttt.guard_fraction}")
    if cfg.ttt.guard_fraction > 0 and cfg.ttt.online:
        fail("ttt.guard_fraction", "the guard judges an adaptation made before acting; ttt.online adapts while "
                                   "acting (set one of them off)")
    if cfg.ttt.patience < 1:
        fail("ttt.patience", f"expected a positive integer, got {cfg.ttt.patience}")
    if cfg.ttt.online and cfg.ttt.trigger == "never":
        fail("ttt.online", "adapts while acting, and ttt.trigger=never never adapts; drop one of the two")
    if cfg.ttt.online and cfg.ttt.mode != "lora":
        fail("ttt.online", f"steps a fresh LoRA adapter per scene; ttt.mode={cfg.ttt.mode} trains no adapter")
    if cfg.ttt.online and not cfg.ttt.evaluate:
        fail("ttt.online", "adapts during the evaluation episodes; ttt.evaluate=false rolls none out")
    if cfg.ttt.preset:
        default = TTTConfig()
        for key, value in TTT_PRESETS[cfg.ttt.preset].items():
            set_to = getattr(cfg.ttt, key)
            if set_to != value and set_to != getattr(default, key):
                fail(f"ttt.{key}", f"ttt.preset={cfg.ttt.preset} fixes it to {value!r}, the recipe sets {set_to!r}; "
                                   "drop one of the two")


#: scene seeds a split spans per task (or TTT scene seed): episode k < 1000 of task i is first + 1000 i + k
SCENES_PER_TASK = 1000


def eval_seed(cfg: Recipe) -> int:
    """The first evaluation scene: ``eval.seed`` if set, else the seed of ``eval.split``.

    Examples:
        >>> eval_seed(load_recipe(None)), eval_seed(load_recipe(None, ["eval.split=test"]))
        (100000, 500000)
    """
    if cfg.eval.seed is not None:
        return cfg.eval.seed
    return cfg.eval.validation_seed if cfg.eval.split == "validation" else cfg.eval.test_seed


def _split_span(cfg: Recipe) -> int:
    """How many scene seeds one split spans: 1000 per task or TTT scene seed."""
    blocks = max(len(task_names(cfg)), max(cfg.ttt.seeds, default=0) + 1)
    return SCENES_PER_TASK * blocks


def _check_seeds(cfg: Recipe, fail) -> None:
    """Validation, test and demonstration seeds never meet."""
    if cfg.eval.episodes > SCENES_PER_TASK:
        fail("eval.episodes", f"expected at most {SCENES_PER_TASK} (task i's scenes start 1000 after task i-1's), "
                              f"got {cfg.eval.episodes}")
    span = _split_span(cfg)
    val, test = cfg.eval.validation_seed, cfg.eval.test_seed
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


def _parse_device(text: str):
    import torch

    try:
        return torch.device(text)
    except (RuntimeError, ValueError):
        return None


def check_device(cfg: Recipe, where: str) -> None:
    """Check that this machine has ``train.device`` (before training; a recipe read back elsewhere is not).

    Examples:
        >>> check_device(load_recipe(None), "<defaults>")  # cpu
        >>> try:
        ...     check_device(load_recipe(None, ["train.device=cuda:9"]), "<overrides>")
        ... except RecipeError as err:
        ...     print(err)  # doctest: +ELLIPSIS
        <overrides>: train.device: this machine has ...
    """
    import torch

    text = cfg.train.device
    device = _parse_device(text)
    if device is None or device.type == "cpu":
        return  # an unreadable name is refused with the recipe's values
    backend = getattr(torch, device.type, None)
    if backend is None or not hasattr(backend, "is_available") or not backend.is_available():
        raise RecipeError(f"{where}: train.device: this machine has no {device.type} device; expected cpu, got {text!r}")
    count = backend.device_count() if hasattr(backend, "device_count") else 1
    if device.index is not None and device.index >= count:
        raise RecipeError(
            f"{where}: train.device: this machine has {count} {device.type} device(s) (0..{count - 1}), got {text!r}"
        )


#: the package each ``logger.backend`` needs beyond TorchRL (csv needs none)
LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}


def check_logger(logger_cfg: LoggerConfig, where: str) -> None:
    """Check that this machine has the package ``logger.backend`` needs (before any work), naming what to install.

    Args:
        logger_cfg: the recipe's ``logger`` group.

    Examples:
        >>> check_logger(load_recipe(None).logger, "<defaults>")  # csv: TorchRL's own
        >>> LOGGER_PACKAGES["mlflow"]
        'mlflow'
    """
    import importlib.util

    backend = logger_cfg.backend
    package = LOGGER_PACKAGES.get(backend or "")
    if package is not None and importlib.util.find_spec(package) is None:
        raise RecipeError(f"{where}: logger.backend: {backend} needs the {package} package, which is not installed "
                          f"here: pip install {package} (or logger.backend=csv, or logger.backend= for no logger)")


def check_backend(cfg: Recipe, where: str) -> None:
    """Check that this machine can run ``eval.backend`` (before any work): ``ray`` needs the ``ray`` extra.

    Examples:
        >>> check_backend(load_recipe(None), "<defaults>")  # local: nothing to install
    """
    import importlib.util

    if cfg.eval.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise RecipeError(f"{where}: eval.backend: ray needs the ray package, which is not installed here: "
                          "pip install -e \".[ray]\" (or eval.backend=local)")


def check_writable(cfg: Recipe, keys, where: str) -> None:
    """Check that each path key (``out_dir``, ``data.store``...) is, or can be made, a folder this process writes in.

    The path itself, or else its nearest existing parent, must be a writable
    folder (a symbolic link loop or a link to nothing is not one); an empty
    value is skipped (its default applies).

    Examples:
        >>> import tempfile, pathlib
        >>> file = pathlib.Path(tempfile.mkdtemp()) / "taken"
        >>> _ = file.write_text("")
        >>> try:
        ...     check_writable(load_recipe(None, [f"out_dir={file}/run"]), ["out_dir"], "lift.yaml")
        ... except RecipeError as err:
        ...     print(str(err).replace(str(file), "FILE"))
        lift.yaml: out_dir: FILE/run: FILE is a file, expected a folder
    """
    import errno
    import os

    for key in keys:
        text = recipe_value(cfg, key)
        if not text:
            continue
        path = Path(text).absolute()
        # lexists: a symlink loop or a dangling link "does not exist" for exists(), and mkdir then fails on it
        nearest = next(p for p in (path, *path.parents) if os.path.lexists(p) or p == p.parent)
        try:
            os.stat(nearest)
        except OSError as err:
            what = ("is a symbolic link loop" if err.errno == errno.ELOOP else
                    f"is a symbolic link to {os.readlink(nearest)}, which does not exist" if err.errno == errno.ENOENT
                    else f"cannot be read ({err.strerror})")
            raise RecipeError(f"{where}: {key}: {text}: {nearest} {what}, expected a folder") from None
        if not nearest.is_dir():
            what = "is a file" if nearest.is_file() else "is not a folder"
            raise RecipeError(f"{where}: {key}: {text}: {nearest} {what}, expected a folder")
        if not os.access(nearest, os.W_OK | os.X_OK):
            raise RecipeError(f"{where}: {key}: {text}: cannot write in {nearest} (permission denied)")


def task_infos(cfg: Recipe, where: str) -> list[tuple[str, str, Any]]:
    """``(recipe key, env name, EnvInfo)`` of every task; an unknown env is a :class:`RecipeError` naming its key."""
    from worldagen_rl.envs.registry import env_info

    out = []
    for i, name in enumerate(task_names(cfg)):
        key = f"env.tasks[{i}]" if cfg.env.tasks else "env.name"
        try:
            out.append((key, name, env_info(name)))
        except ValueError as err:
            raise RecipeError(f"{where}: {key}: {err}") from None
    return out


def check_env(cfg: Recipe, where: str) -> None:
    """Check the env names and cameras against the registry (imports the env modules)."""
    from worldagen_rl.envs.experts import takes_missed_grasps

    for key, name, info in task_infos(cfg, where):
        if cfg.env.mesh_cells is not None and not name.startswith("libero/"):
            raise RecipeError(f"{where}: env.mesh_cells: only LIBERO scenes draw clustered meshes; {name} is not one "
                              f"(leave env.mesh_cells unset)")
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
        if cfg.env.cameras and info.check_cameras is not None:  # e.g. two cameras for one image slot
            try:
                info.check_cameras(tuple(cfg.env.cameras))
            except ValueError as err:
                raise RecipeError(f"{where}: env.cameras: {err}") from None


def scene_kwargs(env: EnvConfig, shift=None) -> dict:
    """The env factory's keyword arguments for how the recipe's scenes are drawn (``env.mesh_cells`` where set)
    and the shift they are played under (``shift``, where given).

    Examples:
        >>> scene_kwargs(load_recipe(None).env), scene_kwargs(load_recipe(None, ["env.name=libero/libero_object/0",
        ...                                                                       "env.mesh_cells=32"]).env)
        ({}, {'mesh_cells': 32})
        >>> scene_kwargs(load_recipe(None).env, shift="a scene")
        {'shift': 'a scene'}
    """
    drawn = {} if env.mesh_cells is None else {"mesh_cells": int(env.mesh_cells)}
    return drawn if shift is None else {**drawn, "shift": shift}


def task_names(cfg: Recipe) -> list[str]:
    """The env names a recipe trains on: ``env.tasks`` or ``[env.name]``."""
    return list(cfg.env.tasks) or [cfg.env.name]


def store_paths(cfg: Recipe) -> list[Path]:
    """The trajectory store of each task: ``data.store`` itself for one task, ``data.store/<task>`` for several."""
    names = task_names(cfg)
    root = Path(cfg.data.store)
    return [root] if len(names) == 1 else [root / name.replace("/", "_") for name in names]


def check_store(cfg: Recipe, where: str) -> None:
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
    if path.is_dir():
        raise RecipeError(f"{path}: a folder, expected a recipe file (.yaml)")
    if not path.is_file():
        raise RecipeError(f"{path}: no such recipe file")
    try:
        loaded = OmegaConf.load(path)
    except OSError as err:  # before the YAML errors: a file this process may not read
        raise RecipeError(f"{path}: cannot read the recipe ({err.strerror or err})") from None
    except Exception as err:  # yaml errors come in many types
        raise RecipeError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(loaded, DictConfig):
        raise RecipeError(f"{path}: expected a mapping of groups at the top level")
    if not loaded:  # an empty (or comment-only) file would silently run the full defaults
        raise RecipeError(f"{path}: empty recipe; expected groups such as env:, data:, model: (or base: another.yaml)")
    layers = []
    base = loaded.pop("base", None)
    names = list(base) if isinstance(base, ListConfig) else [] if base is None else [base]
    if base is not None and not names or not all(isinstance(name, str) and name for name in names):
        shown = OmegaConf.to_container(base) if isinstance(base, (DictConfig, ListConfig)) else base
        raise RecipeError(f"{path}: base: expected a recipe file or a list of them, got {shown!r}")
    for name in names:  # each under the ones before it, all under this file
        if not (path.parent / name).is_file() and not (path.parent / name).is_dir():
            raise RecipeError(f"{path}: base: no such recipe file {path.parent / name}")
        layers += _read_layers(path.parent / name, seen + (path.resolve(),))
    loaded["__file__"] = str(path)
    return layers + [loaded]


def load_recipe(path: str | Path | None, overrides: list[str] = ()) -> Recipe:
    """Load, merge and check a recipe: the edge where YAML becomes the typed objects the runtime takes.

    Args:
        path: a YAML file, or ``None`` for the schema's defaults.
        overrides: ``key=value`` strings, applied after the file.

    Returns:
        the resolved recipe: a frozen :class:`Recipe` of frozen groups (:class:`EnvConfig`, :class:`EvalConfig`,
        :class:`TTTConfig`...), its values checked and its interpolations resolved.

    Raises:
        RecipeError: with a one-line message naming the key and the file.
    """
    where = str(path) if path is not None else "<defaults>"
    cfg = OmegaConf.structured(Recipe)
    layers = []
    try:
        if path is not None:
            for layer in _read_layers(Path(path)):
                where = layer.pop("__file__")
                cfg = OmegaConf.merge(cfg, layer)
                layers.append(layer)
            where = str(path)
        if overrides:
            where = "<overrides>" if path is None else f"{where} (with overrides)"
            bad = [o for o in overrides if "=" not in o]
            if bad:
                raise RecipeError(f"{where}: {bad[0]!r}: expected key=value")
            layers.append(OmegaConf.from_dotlist(list(overrides)))
            cfg = OmegaConf.merge(cfg, layers[-1])
        values = PRESET_VALUES.get(cfg.model.preset)
        if values:  # the preset's values under the recipe's own keys
            preset_model = {k: v for k, v in values.items() if k in ModelConfig.__dataclass_fields__}
            cfg = OmegaConf.merge(OmegaConf.structured(Recipe), {"model": preset_model}, *layers)
        recipe = OmegaConf.to_object(cfg)  # resolves the interpolations: one that cannot fails here, naming its key
    except OmegaConfBaseException as err:
        raise _recipe_error(err, where) from None
    _check_values(recipe, where)
    for key in ("model.backbone_path", "model.encoder_path", "model.text_encoder_path"):  # this machine's files
        if recipe_value(recipe, key) and not Path(recipe_value(recipe, key)).exists():
            raise RecipeError(f"{where}: {key}: no such file or folder {recipe_value(recipe, key)}")
    return recipe


def _recipe_error(err: OmegaConfBaseException, where: str) -> RecipeError:
    """OmegaConf's refusal as one line naming the file and the key."""
    # a merge error (e.g. a value where a section belongs) carries its text in str(err), not err.msg
    text = err.msg or str(err) or type(err).__name__
    return RecipeError(f"{where}: {err.full_key or '?'}: {text.splitlines()[0]}")


def with_values(cfg: Recipe, values: dict | list[str]) -> Recipe:
    """The recipe with some values replaced, typed and checked as a file's are.

    Args:
        cfg: a resolved recipe (:func:`load_recipe`).
        values: nested ``{group: {key: value}}``, or ``key=value`` strings as on the command line.

    Examples:
        >>> recipe = with_values(load_recipe(None), {"train": {"resume": True}})
        >>> recipe.train.resume, load_recipe(None).train.resume
        (True, False)
        >>> with_values(recipe, ["eval.episodes=3"]).eval.episodes
        3
        >>> try:
        ...     with_values(recipe, {"train": {"steps": "many"}})
        ... except RecipeError as err:
        ...     print(err)  # doctest: +ELLIPSIS
        <recipe>: train.steps: Value 'many' of type 'str' could not be converted to Integer
    """
    try:
        merged = OmegaConf.to_object(OmegaConf.merge(
            OmegaConf.structured(cfg), OmegaConf.from_dotlist(list(values)) if isinstance(values, list) else values))
    except OmegaConfBaseException as err:
        raise _recipe_error(err, "<recipe>") from None
    _check_values(merged, "<recipe>")
    return merged


def recipe_dict(cfg) -> dict:
    """A recipe, or one of its groups, as plain nested dicts and lists (what results record and hash).

    Examples:
        >>> recipe_dict(load_recipe(None).optim)
        {'lr': 0.001, 'weight_decay': 0.01, 'warmup_steps': 50, 'min_lr_ratio': 0.1, 'clip_grad': 1.0}
    """
    return asdict(cfg)


def flat_keys(data: dict, prefix: str = "") -> dict:
    """A recipe's nested groups as dotted keys; lists and empty groups are values.

    What a result compares a recipe on, key by key (an evaluation's
    ``measured_with``, a study cell's identity).

    Examples:
        >>> flat_keys({"eval": {"episodes": 50, "shift": {}}, "seeds": [0, 1]})
        {'eval.episodes': 50, 'eval.shift': {}, 'seeds': [0, 1]}
    """
    out = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flat_keys(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@functools.lru_cache(maxsize=1)
def _schema_defaults() -> tuple:
    return tuple(flat_keys(OmegaConf.to_container(OmegaConf.structured(Recipe), resolve=True)).items())


def changed_keys(stored: dict, current: dict) -> list[str]:
    """The dotted keys where a recorded recipe (:func:`flat_keys`) and today's differ, sorted.

    A key the schema gained since the record was written is unchanged where
    today's value is the schema's default, so a new option does not void the
    results written before it; a key today's recipe no longer has is changed.

    Examples:
        >>> changed_keys({"eval.episodes": 50}, {"eval.episodes": 50, "eval.world_step": True})
        []
        >>> changed_keys({"eval.episodes": 50}, {"eval.episodes": 3, "eval.world_step": False})
        ['eval.episodes', 'eval.world_step']
    """
    defaults = dict(_schema_defaults())
    return [key for key in sorted(stored.keys() | current.keys())
            if key not in current
            or (key not in stored and current[key] != defaults.get(key))
            or (key in stored and stored[key] != current[key])]


def save_recipe(cfg: Recipe, path: str | Path) -> None:
    """Write the resolved recipe as JSON (atomically) beside a checkpoint or result."""
    write_atomic(path, json.dumps(recipe_dict(cfg), indent=2))


def recipe_keys(schema=Recipe, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Every key of the recipe schema: ``(key, type, default, help)``, in the schema's order.

    The help is the schema's own comment on the field (the one at the end of
    its line, else the comment lines just above it, else the group's
    docstring's first line for a group), so the schema stays the one place
    that says what a key means.

    Examples:
        >>> rows = {key: (kind, default, text) for key, kind, default, text in recipe_keys()}
        >>> rows["env.size"]
        ('int', '64', 'image height and width')
        >>> rows["env.horizon"][:2]
        ('int or null', 'null')
    """
    import dataclasses
    import typing

    comments = _field_comments(schema)
    hints = typing.get_type_hints(schema)
    rows = []
    for f in dataclasses.fields(schema):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            rows += recipe_keys(hint, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        shown = json.dumps(default) if not isinstance(default, str) else default or "''"  # YAML's spelling
        rows.append((prefix + f.name, _type_name(hint), shown, comments.get(f.name, "")))
    return rows


def _type_name(hint) -> str:
    import typing

    args = typing.get_args(hint)
    if type(None) in args:  # Optional[X]
        return f"{_type_name(next(a for a in args if a is not type(None)))} or null"
    if typing.get_origin(hint) is not None:
        inner = ", ".join(_type_name(a) for a in args)
        return f"{typing.get_origin(hint).__name__}[{inner}]"
    return "any" if hint is Any else getattr(hint, "__name__", str(hint))


def _field_comments(schema) -> dict[str, str]:
    """``{field: comment}`` read from a schema dataclass's source (its end-of-line or preceding comments).

    The model group is :class:`~worldagen_rl.models.config.WorldAgenConfig`'s fields: their help is
    that class's docstring (plain text, without its reST markup).
    """
    import inspect
    import io
    import re
    import tokenize

    if schema is ModelConfig:
        from worldagen_rl.models.config import field_help

        def plain(text: str) -> str:
            return re.sub(r":\w+:`~?(?:[\w.]+\.)?(\w+)`", r"\1", text).replace("``", "")

        return {**{k: plain(v) for k, v in field_help().items()}, **_MODEL_HELP}
    try:
        source = inspect.getsource(schema)
    except (OSError, TypeError):  # no source (a frozen install): no help, the keys still list
        return {}
    tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    comments, above, line_start = {}, [], True
    for i, tok in enumerate(tokens):
        if tok.type == tokenize.COMMENT and line_start:
            above.append(tok.string.lstrip("#").strip())
        elif tok.type == tokenize.NAME and line_start and tok.start[1] == 4 and i + 1 < len(tokens) \
                and tokens[i + 1].string == ":":
            trailing = next((t.string for t in tokens[i:] if t.start[0] == tok.start[0] and t.type == tokenize.COMMENT), None)
            text = trailing.lstrip("#").strip() if trailing else " ".join(above)
            if text:
                comments[tok.string] = text
            above = []
        if tok.type in (tokenize.NEWLINE, tokenize.NL):
            line_start = True
        elif tok.type not in (tokenize.INDENT, tokenize.DEDENT, tokenize.COMMENT):
            if line_start and tok.type != tokenize.NAME:
                above = []
            line_start = False
    return comments
