"""The policy in an env: which policy folder a recipe acts with, whether it fits the recipe, and the env it acts in.

:func:`load_policy` opens the folder a recipe points at (:func:`policy_folder`)
and refuses one that the recipe's envs or model keys disagree with
(:func:`check_fits`, :func:`check_trained_envs`); :func:`make_policy_env` wraps
the env in the policy's own transforms (the same scaling, instruction encoding
and unit history as training's) and gives the actor that executes its chunks.
Evaluation, TTT and shift detection all act through these.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

from worldagen_rl.acting.run_folder import latest_checkpoint, resolve_checkpoint
from worldagen_rl.envs.registry import start_kwargs
from worldagen_rl.envs import make_env
from worldagen_rl.envs.render import render_on_request
from worldagen_rl.envs.runtime import GuardedFactory, close_env, seeded_env
from worldagen_rl.errors import CheckpointError
from worldagen_rl.keys import CAMERA_KEYS
from worldagen_rl.models.config import PRESET_VALUES
from worldagen_rl.policy import WorldAgenPolicy
from worldagen_rl.recipe import EnvConfig, ModelConfig, Recipe, RecipeError, scene_kwargs, task_infos, task_names

#: the recipe's ``model`` keys that are WorldAgenConfig fields (all but where the preset starts and the text files are)
MODEL_FIELDS = tuple(k for k in ModelConfig.__dataclass_fields__ if k not in ("preset", "text_encoder_path"))


def env_kwargs(env: EnvConfig) -> dict:
    """The keyword arguments of ``make_env`` that a recipe's ``env`` group sets."""
    kwargs = {"size": env.size, **scene_kwargs(env)}
    if env.cameras:
        kwargs["cameras"] = tuple(env.cameras)
    return kwargs


#: the recipe's model keys that name what the policy is (every other model key only builds a new one)
_GEOMETRY = ("n", "m", "units", "causal", "text_encoder")


def _model_defaults(preset: str) -> dict:
    """The model keys' values a recipe of ``preset`` has when it sets none of them."""
    defaults = {f: getattr(ModelConfig(), f) for f in ModelConfig.__dataclass_fields__}
    return {**defaults, **{k: v for k, v in PRESET_VALUES.get(preset, {}).items() if k in defaults}}


def check_fits(cfg: Recipe, policy, where: str | Path) -> dict:
    """Refuse a policy that the recipe's envs or model keys disagree with, in one line; returns the envs' record.

    The policy's own config is its unit layout (``n``, ``m``, ``units``, the
    causal rule), text encoder and architecture: a recipe that leaves its
    ``model`` keys at their defaults acts with the policy's; one that sets a
    key to another value than the policy's is refused, naming the key and both
    values. An env whose action or state size or image size differs from the
    policy's is refused too (a FetchReach policy on Lift would otherwise fail
    deep inside the rollout), and so is an ``eval.history`` longer than the
    policy's context.

    Returns:
        :func:`check_trained_envs`' record (which envs the policy was trained on, which of the recipe's are others).
    """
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
    for key in (*_GEOMETRY, *(k for k in MODEL_FIELDS if k not in _GEOMETRY)):
        asked, default = getattr(cfg.model, key), defaults[key]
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
    return check_trained_envs(cfg, policy, where)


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


def check_trained_envs(cfg: Recipe, policy, where: str | Path) -> dict:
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


def policy_folder(cfg: Recipe, checkpoint: str | None = None) -> Path:
    """The policy folder a recipe points at: ``checkpoint``, else ``eval.policy``, ``eval.checkpoint``, ``out_dir``.

    ``eval.policy`` is a policy folder or a run folder (its ``last`` checkpoint).
    """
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


def load_policy(cfg: Recipe, checkpoint: str | None = None):
    """The trained :class:`~worldagen_rl.policy.WorldAgenPolicy` a recipe evaluates or adapts, checked against it.

    :func:`load_checked_policy` without the envs' record.
    """
    return load_checked_policy(cfg, checkpoint)[0]


def load_checked_policy(cfg: Recipe, checkpoint: str | None = None) -> tuple[WorldAgenPolicy, dict]:
    """The policy :func:`load_policy` gives and the record of its one :func:`check_trained_envs`.

    For a caller that records which envs the policy was trained on (``worldagen eval``'s rows): the check
    ran once, inside :func:`check_fits`, and its record is returned rather than computed again.

    With ``eval.adapter`` (a file, or a name in the policy's ``adapters/``, else in
    ``<out_dir>/ttt/adapters/``, resolved as
    :meth:`~worldagen_rl.policy.WorldAgenPolicy.adapter_file` says: the full
    ``<scene>--<settings12>`` stem, or a scene with one adapter) the adapter is put on
    the backbone and active; it must be bound to this policy's weights.
    """
    folder = policy_folder(cfg, checkpoint)
    policy = WorldAgenPolicy.from_pretrained(folder, text_encoder_path=cfg.model.text_encoder_path)
    envs = check_fits(cfg, policy, folder)
    if cfg.eval.adapter:
        try:
            adapter = policy.adapter_file(cfg.eval.adapter, also=[Path(cfg.out_dir) / "ttt" / "adapters"])
        except CheckpointError as err:
            raise RecipeError(f"recipe: eval.adapter: {err}") from None
        policy.load_adapter(adapter)
    return policy, envs


def make_policy_env(cfg: Recipe, policy, task: str, *, seed: int, shift=None, workers: int | None = None,
                    render_all: bool = True, scene_seed: int | None = None, starts: dict | None = None):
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
    :func:`~worldagen_rl.acting.rollout.rollout_episodes` to pick them by.

    With ``render_all=False`` the env renders only the frames the policy reads
    (the executor's ``"render"`` flag, :mod:`worldagen_rl.envs.render`); keep
    the default wherever every frame is kept (videos, exploration, online TTT).

    ``scene_seed`` is the seed the env is built from (a shift with a range samples its one scene from
    it). Defaults to ``seed``; a shard of a task's seeds (``eval.backend=ray``) gives the task's first
    seed, so that it plays the same scene as the whole task.

    ``starts`` says how a benchmark with official initial states starts its
    episodes (:func:`~worldagen_rl.envs.registry.start_kwargs`); by default
    from seeded draws, never an official state.
    """
    workers = workers or cfg.eval.workers
    kwargs = {**env_kwargs(cfg.env), **(starts if starts is not None else start_kwargs(task))}
    shift = shift if shift is not None else (dict(cfg.env.shift) or None)
    if shift:
        kwargs["shift"] = shift
    # every worker built from one seed: a shift with a range samples one scene for all of them
    factories = [
        partial(seeded_env, partial(make_env, task, seed=seed if scene_seed is None else scene_seed, **kwargs), seed,
                offset=w, stride=workers)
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
    "MODEL_FIELDS", "check_fits", "check_trained_envs", "env_kwargs", "load_checked_policy", "load_policy", "make_policy_env",
    "policy_folder", "trained_env_of",
]
