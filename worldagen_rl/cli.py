"""The ``worldagen`` command: ``worldagen VERB [RECIPE.yaml] [key=value ...]``.

``worldagen VERB --help`` lists the recipe keys the verb reads (or, for a verb with
arguments of its own, its arguments); ``--print-config`` prints the resolved recipe
and stops.

Verbs (each one record of :data:`VERBS`, which ``worldagen --help`` lists):

* ``envs``: list the registered environments.
* ``collect``: roll scripted experts out into a trajectory store.
* ``pretrain``: train WorldAgen on the store.
* ``eval``: roll the trained actor out and report success.
* ``ttt``: explore, adapt and evaluate per shifted scene (eval.backend=ray: each scene a Ray task).
* ``detect``: how well the policy's live world-model error detects each shift of ttt.scenes (AUROC, detection at 5% false alarm, units to decide; eval.backend=ray: each group of episodes a Ray task).
* ``ttt-ablations``: the paper's TTT ablations (LoRA rank, TTT data, LoRA vs full) on the recipe's scenes.
* ``quickstart``: collect, pretrain and evaluate in one go (the README's command; with no recipe, recipes/lift/quickstart.yaml).
* ``study STUDY.yaml [--report] [--commit] [--jobs N | --backend ray] [--cells] [--check] [--seal]``: a grid of
  regime x arm x training seed cells, each collected, pretrained and evaluated on validation and test scenes; resumable, one JSON per cell.
* ``model-info PRESET``: parameter counts, tokens and FLOPs per unit.
* ``convert SRC --format libero|lerobot|calvin DEST``: a dataset into our store.
* ``verify STORE``: check every file of a trajectory store against its checksums.
* ``manifest DIR``: check a policy folder and, if it has none (written before manifests), write its manifest.json and trained_on.json (WorldAgenPolicy.add_manifest).
* ``bench [--quick]``: the benchmark suite.
* ``compare A B [--key ...] [--split ...] [--json OUT]``: two evaluation results of the same scenes (our eval.json,
  a study cell or LeRobot's eval_info.json), matched episode by episode: success with Wilson intervals per task and
  pooled, won / lost / ties and the exact McNemar p.

A bad recipe stops before any work with a one-line message and exit code 2, and so does a
``MUJOCO_GL`` that mujoco would refuse (every verb that may start a simulator checks it).

The acting verbs (``eval``, ``ttt``, ``ttt-ablations``, ``detect``) act with a policy folder
(``eval.policy``, else ``eval.checkpoint``, else ``out_dir``'s last checkpoint), and its own
``config.json`` decides the unit layout (n, m, units, the causal rule) and the text encoder: the
checks before work read that file (not the model, which loads later) wherever the folder exists,
and the recipe's ``model`` group only where it does not yet. Their loss settings are the policy's
too (``WorldAgenLoss`` weighs with ``policy.config``'s), so ``loss.*`` is refused rather than ignored:

* a ``loss.*`` override on the command line is always refused: it asks for something the verb
  does not do, whatever its value;
* a recipe file holds every group, so its ``loss`` values are refused only where they say
  something: a value at the schema's default counts as unset (a file shared with ``pretrain``
  that never mentions ``loss``), and a value the policy was trained with is what the policy does;
  one that differs from both is refused, naming the policy's. This is the rule
  :func:`~worldagen_rl.acting.policy_env.check_fits` applies to the ``model`` keys.

Examples:
    >>> main(["pretrain", "model.n=4", "model.m=2"])
    worldagen: <overrides>: model.n: expected n <= m (observation chunk no longer than the action chunk), got n=4, m=2
    2
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from omegaconf import OmegaConf

from worldagen_rl.errors import CheckpointError, RecipeError, SetupError, WorldAgenError

#: the MUJOCO_GL renderers to name, per system, and every value mujoco accepts there
#: (mujoco/rendering/classic/gl_context.py: it raises on import for any other)
_GL_RENDERERS = {"Linux": ("egl", "osmesa", "glfw"), "Darwin": ("cgl", "glfw"), "Windows": ("wgl", "glfw")}
_GL_ACCEPTED = {"Linux": ("glx",), "": ("", "enable", "enabled", "on", "true", "1", "disable", "disabled", "off",
                                        "false", "0")}


def _check_mujoco_gl(value: str | None = None) -> None:
    """Refuse, in one line, a ``MUJOCO_GL`` (``value``, else the environment's) that ``import mujoco`` would meet
    with a traceback."""
    value = os.environ.get("MUJOCO_GL") if value is None else value
    if value is None:
        return
    system = platform.system()
    named = _GL_RENDERERS.get(system, ("glfw",))
    if value.lower().strip() not in (*named, *_GL_ACCEPTED.get(system, ()), *_GL_ACCEPTED[""]):
        raise SetupError(f"MUJOCO_GL={value!r}: not a renderer mujoco knows; expected {', '.join(named[:-1])} or "
                         f"{named[-1]} (e.g. MUJOCO_GL={named[0]}, which renders offscreen without a display)")


def _set_aside_refused_gl() -> str | None:
    """Take a ``MUJOCO_GL`` that mujoco would refuse out of the environment; returns it (``None``: none such)."""
    try:
        _check_mujoco_gl()
    except SetupError:
        return os.environ.pop("MUJOCO_GL")
    return None


#: ``import mujoco`` reads MUJOCO_GL once and raises on a value it does not know, and the verbs' runners import it
#: (through torchrl.envs): such a value is set aside first, so that the verbs that never start a simulator run,
#: and every other verb refuses it in one line (:func:`main`)
_REFUSED_GL = _set_aside_refused_gl()

# light modules only: each verb's runner is imported when that verb runs (the functions below), so that
# `worldagen --help`, `VERB --help` and a bad recipe's one-line refusal do not wait for torch, torchrl and mujoco
# (importing every runner cost 13 s of CPU on this machine, against 0.3 s for --help without them)
from worldagen_rl.models.config import PRESETS, WorldAgenConfig  # noqa: E402
from worldagen_rl.recipe import (  # noqa: E402
    LossConfig, Recipe, check_backend, check_device, check_env, check_logger, check_writable, load_recipe,
    recipe_dict, recipe_keys, recipe_value,
)


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (a :class:`RecipeError`), as a bad recipe's are."""

    def error(self, message: str):
        raise RecipeError(f"{self.prog.removeprefix('worldagen ')}: {message} (see {self.prog} --help)")


@dataclass(frozen=True)
class Verb:
    """One verb of the ``worldagen`` command, declared once: what it does, reads, writes and checks, and what runs it.

    A verb with recipe groups in ``reads`` takes a recipe (``worldagen VERB [RECIPE.yaml] [key=value ...]``),
    checked before any work: the paths of ``writes`` writable, ``logger.backend``'s package where it reads
    ``logger``, ``train.device`` where it ``trains``, then each of ``checks`` in order. Any other verb
    has arguments of its own: those of ``parser()``, or, with no parser, of the command it hands them to.

    Args:
        name: the verb as typed after ``worldagen``.
        help: one line: what it does (the verb list, ``worldagen VERB --help``).
        run: ``run(job)`` for a recipe verb (a :class:`Job`; exit code 0 once it returns), ``run(args)``
            with ``parser``'s namespace, else ``run(argv)``; the latter two return the exit code.
        reads: the recipe groups (``""``: the top-level keys) or single keys it reads. Defaults to ``()``.
        writes: the recipe's path keys it writes under. Defaults to ``()``.
        simulator: whether it may start a simulator (then a bad ``MUJOCO_GL`` is refused). Defaults to ``True``.
        trains: whether it trains a model (on ``train.device``, with ``loss.*``). Defaults to ``False``.
        acts: whether it acts with a trained policy folder, whose config decides its geometry and loss
            settings. Defaults to ``False``.
        checks: ``check(job)`` functions run before any work, cheapest first. Defaults to ``()``.
        parser: builds the argparse parser of a verb with arguments of its own. Defaults to ``None``.

    Examples:
        >>> VERBS["eval"].acts, VERBS["eval"].trains, "loss" in VERBS["eval"].reads, VERBS["pretrain"].writes
        (True, False, False, ('out_dir',))
        >>> [v.name for v in VERBS.values() if not v.simulator]
        ['model-info', 'convert', 'verify', 'manifest', 'compare']
    """

    name: str
    help: str
    run: Callable[[Any], Any]
    reads: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    simulator: bool = True
    trains: bool = False
    acts: bool = False
    checks: tuple[Callable[[Job], None], ...] = ()
    parser: Callable[[], argparse.ArgumentParser] | None = None

    @property
    def takes_recipe(self) -> bool:
        return bool(self.reads)


@dataclass(frozen=True)
class ActingPolicy:
    """What the checks before work read of a policy folder: its ``config.json`` and ``vocabulary.json``, not the weights.

    Args:
        folder: the policy folder (:func:`~worldagen_rl.acting.policy_env.policy_folder`).
        config: its :class:`~worldagen_rl.models.config.WorldAgenConfig`.
        text_encoder_path: the text encoder's local folder saved in ``vocabulary.json`` (``None``: none saved).
    """

    folder: Path
    config: WorldAgenConfig
    text_encoder_path: str | None

    @classmethod
    def read(cls, cfg: Recipe) -> ActingPolicy | None:
        """The policy folder the recipe points at, ``None`` where there is none yet or it cannot be read.

        ``None`` leaves the verdict to the loader (:func:`~worldagen_rl.acting.policy_env.load_policy`), which
        names the missing policy or the unreadable file in one line.
        """
        from worldagen_rl.acting.policy_env import policy_folder
        from worldagen_rl.policy import read_config

        try:
            folder = policy_folder(cfg)
            config = read_config(folder / "config.json")  # the model's fields, LeRobot's layout set aside
            vocabulary = json.loads((folder / "vocabulary.json").read_text())
        except (RecipeError, CheckpointError, OSError, ValueError, TypeError):
            return None
        saved = vocabulary.get("text_encoder_path") if isinstance(vocabulary, dict) else None
        return cls(folder=folder, config=config, text_encoder_path=saved)


@dataclass
class Job:
    """A recipe verb's work: the verb, the resolved recipe, where it came from and the command line's overrides."""

    verb: Verb
    cfg: Recipe
    where: str
    path: str | None = None
    overrides: tuple[str, ...] = ()

    @functools.cached_property
    def policy(self) -> ActingPolicy | None:
        """The policy folder an acting verb acts with (read once), ``None`` for the others or where none exists yet."""
        return ActingPolicy.read(self.cfg) if self.verb.acts else None

    @property
    def model(self):
        """The unit layout and text encoder the verb works with: the policy folder's config, else the recipe's."""
        return self.policy.config if self.policy is not None else self.cfg.model


# -- the checks before work (each ``check(job)``, a RecipeError naming the key) ------------------------------------


def _check_policy_named(job: Job) -> None:
    cfg, where = job.cfg, job.where
    if cfg.eval.checkpoint and not Path(cfg.eval.checkpoint).exists():
        raise RecipeError(f"{where}: eval.checkpoint: no such checkpoint {cfg.eval.checkpoint}")
    if cfg.eval.policy and cfg.eval.checkpoint:
        raise RecipeError(f"{where}: eval.policy={cfg.eval.policy} and eval.checkpoint={cfg.eval.checkpoint} "
                          "both name a policy: give one")


def _check_no_ignored_loss(job: Job) -> None:
    """Refuse the ``loss.*`` settings an acting verb would ignore (see the module docstring for which)."""
    name = job.verb.name
    given = [o for o in job.overrides if o.partition("=")[0].strip().split(".")[0] == "loss"]
    if given:
        trainers = ", ".join(v.name for v in VERBS.values() if "loss" in v.reads)
        raise RecipeError(f"{name}: {given[0]}: {name} acts with the policy's own loss settings and would ignore it "
                          f"(loss.* weighs the losses of training: {trainers})")
    if job.policy is None:
        return
    defaults = LossConfig()
    for key in (f.name for f in dataclasses.fields(LossConfig)):
        value, default, own = getattr(job.cfg.loss, key), getattr(defaults, key), getattr(job.policy.config, key)
        if value != default and value != own:
            raise RecipeError(f"{job.where}: loss.{key}: {value!r}, but the policy {job.policy.folder} was trained "
                              f"with {key}={own!r}; {name} acts with the policy's (leave loss.{key} at its default "
                              f"{default!r})")


def _check_text_encoder(job: Job) -> None:
    if job.model.text_encoder != "clip" or job.cfg.model.text_encoder_path:
        return
    if job.policy is None:
        raise RecipeError(f"{job.where}: model.text_encoder_path: the clip text encoder needs a local CLIP folder, "
                          "got none")
    if not job.policy.text_encoder_path:
        raise RecipeError(f"{job.where}: model.text_encoder_path: the policy {job.policy.folder} reads instructions "
                          "with the clip text encoder, which needs a local CLIP folder: got none, and its "
                          "vocabulary.json saves none")


def _check_causal(job: Job) -> None:
    model = job.model
    if model.n == 1 or model.causal:
        return
    if job.policy is None:
        raise RecipeError(f"{job.where}: model.causal: acting with model.n={model.n} > 1 needs model.causal=true "
                          "(the frames of a chunk do not exist yet when it is planned)")
    # the words of check_fits, which says it once the model has loaded
    raise RecipeError(f"{job.policy.folder}: trained with n={model.n} observations a unit and causal=False: acting "
                      "with n > 1 needs the causal rule (frames from inside the chunk do not exist yet)")


def _check_scenes(job: Job) -> None:
    if not job.cfg.ttt.scenes:
        raise RecipeError(f"{job.where}: ttt.scenes: expected at least one shift (e.g. [{{mass: 2.0}}]), got none")


def _check_exploration_window(job: Job) -> None:
    m, cfg = job.model, job.cfg
    from worldagen_rl.transforms.units import window_length

    need = window_length(m.n, m.m, m.units, causal=m.causal)
    whose = f", the policy {job.policy.folder}'s" if job.policy is not None else ""
    for key, steps in (("ttt.frames", cfg.ttt.frames), ("env.horizon", cfg.env.horizon)):
        if steps is not None and steps < need:
            raise RecipeError(f"{job.where}: {key}: an exploration window of {m.units} units (n={m.n}, m={m.m}"
                              f"{whose}) needs {need} steps of one trajectory, got {key}={steps}")


def _check_env(job: Job) -> None:
    check_env(job.cfg, job.where)  # imports the env modules: last


#: the verbs whose work ``eval.backend=ray`` runs on Ray (the others refuse it in one line): eval's episodes,
#: TTT's scenes, detect's groups of episodes (docs/ray.md)
_RAY_VERBS = ("eval", "quickstart", "ttt", "detect")


def _check_backend(job: Job) -> None:
    if job.cfg.eval.backend != "local" and job.verb.name not in _RAY_VERBS:
        verbs = f"{', '.join(_RAY_VERBS[:-1])} and {_RAY_VERBS[-1]}"
        raise RecipeError(f"{job.where}: eval.backend: {job.cfg.eval.backend} plays the episodes of {verbs}; "
                          f"{job.verb.name} runs locally (eval.backend=local)")
    check_backend(job.cfg, job.where)


def _check_before_work(job: Job) -> None:
    """What a recipe must hold on this machine for the job's verb, cheapest first; a :class:`RecipeError` names the key."""
    verb = job.verb
    check_writable(job.cfg, verb.writes, job.where)
    if "logger" in verb.reads:
        check_logger(job.cfg.logger, job.where)
    if verb.trains:
        check_device(job.cfg, job.where)
    for check in verb.checks:
        check(job)


def _run_recipe_verb(job: Job) -> int:
    job.verb.run(job)  # what it returns is its result (written where the recipe says), not an exit code
    return 0


# -- the verbs' runners ------------------------------------------------------------------------------------------


def _envs(args: argparse.Namespace) -> int:
    from worldagen_rl.envs.registry import list_envs

    rows = [("name", "cameras (default first)", "action", "state", "horizon", "instruction")]
    for info in list_envs():
        cams = ", ".join(info.default_cameras) + (
            " | " + ", ".join(c for c in info.cameras if c not in info.default_cameras)
            if len(info.cameras) > len(info.default_cameras)
            else ""
        )
        instruction = info.instruction if not info.subtasks else " -> ".join(info.subtasks)
        rows.append((info.name, cams, str(info.action_dim), str(info.state_dim), str(info.horizon), instruction))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[-1])
    return 0


def _model_info_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldagen model-info", description=VERBS["model-info"].help)
    parser.add_argument("preset", nargs="?", default="tiny", help=f"one of {', '.join(sorted(PRESETS))} (default tiny)")
    return parser


def _model_info(args: argparse.Namespace) -> int:
    if args.preset not in PRESETS:
        raise RecipeError(f"model-info: unknown preset {args.preset!r}; expected one of {', '.join(sorted(PRESETS))}")
    from worldagen_rl.models.info import print_model_info

    print_model_info(args.preset)
    return 0


def _convert_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldagen convert", description=VERBS["convert"].help)
    parser.add_argument("src", help="the dataset's folder or file")
    parser.add_argument("dest", help="the trajectory store to write")
    parser.add_argument("--format", required=True, choices=("libero", "lerobot", "calvin"))
    parser.add_argument("--image-size", type=int, default=None, help="resize the frames to this many pixels a side")
    parser.add_argument("--camera-map", default=None, help="SRC=image,SRC2=wrist_image")
    parser.add_argument("--state-map", default=None, help="columns: i, a:b, fingers(i,j); or 'libero'")
    parser.add_argument("--action-key", default=None, help="the dataset's action column")
    return parser


def _convert(args: argparse.Namespace) -> int:
    if args.image_size is not None and args.image_size < 1:
        raise RecipeError(f"convert: argument --image-size: expected a positive number of pixels, got "
                          f"{args.image_size} (see worldagen convert --help)")
    from worldagen_rl.data.convert import convert, reader_options

    try:
        options = reader_options(args.format, camera_map=args.camera_map, state_map=args.state_map,
                                 action_key=args.action_key)
    except ValueError as err:
        print(f"worldagen: {err}")
        return 2
    convert(args.src, args.format, args.dest, image_size=args.image_size, **options)
    return 0


def _verify_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldagen verify", description=VERBS["verify"].help)
    parser.add_argument("store", help="the trajectory store's folder")
    return parser


def _verify(args: argparse.Namespace) -> int:
    from worldagen_rl.data.store import StoreError, TrajectoryStore

    try:
        store = TrajectoryStore.open(args.store)
        files = store.verify()
    except StoreError as err:
        print(f"worldagen: {err}")
        return 2
    print(f"{args.store}: {store.num_episodes} episodes, {store.num_steps} steps, {files} files: sizes and crc32 match")
    return 0


def _manifest_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldagen manifest", description=VERBS["manifest"].help)
    parser.add_argument("folder", help="the policy folder")
    return parser


def _manifest(args: argparse.Namespace) -> int:
    from worldagen_rl.policy import WorldAgenPolicy

    written = WorldAgenPolicy.add_manifest(args.folder)
    print(f"{args.folder}: "
          f"{'manifest.json written' if written else 'every file matches its manifest.json (left as it is)'}")
    return 0


def _compare_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="worldagen compare", description=VERBS["compare"].help)
    parser.add_argument("a", help="the first result: an eval.json (or a run or eval folder holding one), a study "
                        "cell or a LeRobot eval_info.json")
    parser.add_argument("b", help="the second result, of the same scenes")
    parser.add_argument("--key", default=None, help="the comma-separated fields an episode is matched on, among "
                        "env, task, seed, episode, init_state (default env,task,seed: task where a side names "
                        "tasks within its envs, episode in place of seed where a side keeps no seeds)")
    parser.add_argument("--split", default=None, help="the scenes of a study cell (validation or test)")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the figures to this JSON file")
    return parser


def _compare(args: argparse.Namespace) -> int:
    from worldagen_rl.acting.outcomes import compare_results, read_outcomes

    key = [f.strip() for f in args.key.split(",") if f.strip()] if args.key is not None else None
    if key is not None and not key:
        raise RecipeError("compare: argument --key: expected fields, got none (see worldagen compare --help)")
    comparison = compare_results(read_outcomes(args.a, args.split), read_outcomes(args.b, args.split), key)
    print(comparison.report())
    if args.json:
        comparison.write(args.json)
        print(f"figures written to {args.json}")
    return 0


def _envs_parser() -> argparse.ArgumentParser:
    return _Parser(prog="worldagen envs", description=VERBS["envs"].help)


def _bench(argv: list[str]) -> int:
    # the benchmarks live beside the package in a checkout, not inside it: imported only when asked for
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.__main__ import main as bench_main

    return bench_main(argv)


def _collect(job: Job) -> None:
    from worldagen_rl.app import jobs

    jobs.run_collect(job.cfg)


def _pretrain(job: Job) -> None:
    from worldagen_rl.train import pretrain

    pretrain.pretrain(job.cfg)


def _eval(job: Job) -> None:
    from worldagen_rl.acting import evaluate

    evaluate.run_eval(job.cfg)


def _ttt(job: Job) -> None:
    from worldagen_rl.ttt import loop

    loop.run_ttt(job.cfg)


def _detect(job: Job) -> None:
    from worldagen_rl.ttt import detect

    detect.run_detect(job.cfg)


def _ablate(job: Job) -> None:
    from worldagen_rl.ttt import ablations

    ablations.run_ablations(job.cfg)


def _quickstart(job: Job) -> None:
    from worldagen_rl.app import jobs

    jobs.quickstart(job.cfg)


def _study(argv: list[str]) -> int:
    from worldagen_rl.app import study

    return study.main(argv)


#: the eval keys pretraining reads when it evaluates as it trains (``train.eval_every``)
_EVAL_WHILE_TRAINING = ("eval.split", "eval.seed", "eval.validation_seed", "eval.test_seed", "eval.workers",
                        "eval.replan_interval", "eval.temporal_ensemble", "eval.history", "eval.world_step",
                        "eval.approximate_slide")
#: the checks of every verb that acts with a trained policy, before its own
_ACTING = (_check_backend, _check_policy_named, _check_no_ignored_loss, _check_text_encoder, _check_causal)
_ACTING_READS = ("", "env", "model", "eval", "logger")
_TTT_READS = ("", "env", "data", "model", "eval", "ttt", "logger")

#: every verb, in the order ``worldagen --help`` lists them
VERBS: dict[str, Verb] = {v.name: v for v in (
    Verb("envs", "list the registered environments.", _envs, parser=_envs_parser),
    Verb("collect", "roll scripted experts out into a trajectory store.", _collect,
         reads=("", "env", "data"), writes=("data.store",), checks=(_check_env,)),
    # pretraining reads the store, not the env (its evaluation while training builds envs as eval's)
    Verb("pretrain", "train WorldAgen on the store.", _pretrain,
         reads=("", "env", "data", "model", "loss", "optim", "train", "logger", *_EVAL_WHILE_TRAINING),
         writes=("out_dir",), trains=True, checks=(_check_text_encoder,)),
    Verb("eval", "roll the trained actor out and report success.", _eval,
         reads=(*_ACTING_READS, "ray", "train.threads"), writes=("out_dir",), acts=True, checks=(*_ACTING, _check_env)),
    Verb("ttt", "explore, adapt and evaluate per shifted scene (eval.backend=ray: each scene a Ray task).", _ttt,
         reads=(*_TTT_READS, "ray", "train.threads"), writes=("out_dir", "ttt.heldout_dir"), acts=True,
         checks=(*_ACTING, _check_scenes, _check_exploration_window, _check_env)),
    Verb("detect", "how well the policy's live world-model error detects each shift of ttt.scenes (AUROC, "
         "detection at 5% false alarm, units to decide; eval.backend=ray: each group of episodes a Ray task).",
         _detect, reads=("", "env", "model", "eval", "ttt", "logger", "ray", "train.threads"), writes=("out_dir",),
         acts=True,
         checks=(*_ACTING, _check_scenes, _check_env)),
    Verb("ttt-ablations", "the paper's TTT ablations (LoRA rank, TTT data, LoRA vs full) on the recipe's scenes.",
         _ablate, reads=_TTT_READS, writes=("out_dir",), acts=True,
         checks=(*_ACTING, _check_scenes, _check_exploration_window, _check_env)),
    # trains the policy it then evaluates: the recipe's model group is its geometry
    Verb("quickstart", "collect, pretrain and evaluate in one go (the README's command; with no recipe, "
         "recipes/lift/quickstart.yaml).", _quickstart,
         reads=("", "env", "data", "model", "loss", "optim", "train", "eval", "logger", "ray"),
         writes=("out_dir", "data.store"), trains=True,
         checks=(_check_backend, _check_text_encoder, _check_causal, _check_env)),
    Verb("study", "a grid of regime x arm x training seed cells, each collected, pretrained and evaluated on "
         "validation and test scenes; resumable, one JSON per cell.", _study),
    Verb("model-info", "parameter counts, tokens and FLOPs per unit.", _model_info, simulator=False,
         parser=_model_info_parser),
    Verb("convert", "a dataset into our store.", _convert, simulator=False, parser=_convert_parser),
    Verb("verify", "check every file of a trajectory store against its checksums.", _verify, simulator=False,
         parser=_verify_parser),
    Verb("manifest", "check a policy folder and, if it has none (written before manifests), write its "
         "manifest.json and trained_on.json (WorldAgenPolicy.add_manifest).", _manifest, simulator=False,
         parser=_manifest_parser),
    Verb("bench", "the benchmark suite.", _bench),
    Verb("compare", "two evaluation results of the same scenes (our eval.json, a study cell or LeRobot's "
         "eval_info.json), matched episode by episode: success with Wilson intervals per task and pooled, "
         "won / lost / ties and the exact McNemar p.", _compare, simulator=False, parser=_compare_parser),
)}


# -- help -------------------------------------------------------------------------------------------------------

_FLAGS = ("-h", "--help", "--print-config")
_USAGE = "usage: worldagen VERB [RECIPE.yaml] [key=value ...] [--print-config]   (worldagen VERB --help: its keys)"


def _command_help() -> str:
    """``worldagen --help``: the usage, then every verb of :data:`VERBS` with its line of help."""
    width = max(len(name) for name in VERBS)
    lines = [_USAGE, "", "verbs:"] + [f"  {v.name.ljust(width)}  {v.help}" for v in VERBS.values()]
    closing = next(p for p in __doc__.split("\n\n") if p.startswith("A bad recipe"))
    return "\n".join([*lines, "", closing])


def _verb_help(verb: Verb) -> str:
    """``worldagen VERB --help``: what the verb does and the recipe keys it reads, one line each."""
    rows = [r for r in recipe_keys() if (r[0].split(".")[0] if "." in r[0] else "") in verb.reads or r[0] in verb.reads]
    column = "default"
    if verb.name == "quickstart":  # its defaults are its recipe's values
        rows, column = _quickstart_rows(rows)
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [
        f"usage: worldagen {verb.name} [RECIPE.yaml] [key=value ...] [--print-config]",
        "",
        verb.help,
        "--print-config prints the resolved recipe (YAML) and stops.",
    ]
    if verb.writes:
        lines.append(f"writes under {', '.join(verb.writes)} (checked writable before any work).")
    if verb.acts:
        lines.append("acts with a policy folder (eval.policy, else eval.checkpoint, else out_dir's last checkpoint): "
                     "its config.json decides the model keys, and loss.* is refused (the policy's own is used).")
    lines += ["", f"recipe keys (key, type, {column}, meaning):"]
    lines += ["  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows]
    return "\n".join(lines)


def _quickstart_recipe() -> str:
    """``recipes/lift/quickstart.yaml``, as a path relative to the current folder where it lies below it."""
    from worldagen_rl.app import jobs

    path = jobs.quickstart_recipe()
    return str(path.relative_to(Path.cwd().resolve()) if path.is_relative_to(Path.cwd().resolve()) else path)


def _quickstart_rows(rows: list) -> tuple[list, str]:
    """``--help``'s rows with the quickstart recipe's values in the default column (the schema's without a checkout)."""
    try:
        path = _quickstart_recipe()
    except RecipeError:  # no checkout beside the package: the schema's defaults
        return rows, "default"
    cfg = load_recipe(path)
    shown = []
    for key, kind, _, text in rows:
        value = recipe_value(cfg, key)
        value = recipe_dict(value) if dataclasses.is_dataclass(value) else value
        shown.append((key, kind, (value or "''") if isinstance(value, str) else json.dumps(value), text))
    return shown, f"default (from {path})"


# -- the command ------------------------------------------------------------------------------------------------


def _split(args: Sequence[str]) -> tuple[str | None, list[str]]:
    path = None
    overrides = []
    for arg in args:
        if "=" not in arg and path is None and (arg.endswith((".yaml", ".yml")) or not overrides):
            path = arg
        else:
            overrides.append(arg)
    return path, overrides


def _run_recipe(verb: Verb, rest: list[str]) -> int:
    flags = [a for a in rest if a in _FLAGS]
    rest = [a for a in rest if a not in _FLAGS]
    if "-h" in flags or "--help" in flags:
        print(_verb_help(verb))
        return 0
    unknown = [a for a in rest if a.startswith("-") and "=" not in a]
    if unknown:
        raise RecipeError(f"{verb.name}: unknown option {unknown[0]!r}; expected a recipe, key=value, "
                          f"--help or --print-config")
    path, overrides = _split(rest)
    if verb.name == "quickstart" and path is None:  # the shipped recipe
        path = _quickstart_recipe()
    cfg = load_recipe(path, overrides)
    if "--print-config" in flags:
        print(OmegaConf.to_yaml(recipe_dict(cfg)), end="")
        return 0
    where = path or ("<overrides>" if overrides else "<defaults>")  # as load_recipe names it
    job = Job(verb, cfg, where, path, tuple(overrides))
    _check_before_work(job)
    return _run_recipe_verb(job)


def _run_own_arguments(verb: Verb, rest: list[str]) -> int:
    if verb.parser is None:  # the command it hands them to parses them (and prints its --help)
        return verb.run(rest)
    parser = verb.parser()
    if {"-h", "--help"} & set(rest):
        print(parser.format_help(), end="")
        return 0
    return verb.run(parser.parse_args(rest))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in VERBS:
        print(_command_help())
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nworldagen: unknown verb {argv[0]!r}; expected one of {', '.join(VERBS)}")
            return 2
        return 0
    verb, rest = VERBS[argv[0]], argv[1:]
    try:
        if verb.simulator and not {"-h", "--help"} & set(rest):
            if _REFUSED_GL is not None:  # set aside before mujoco was imported
                _check_mujoco_gl(_REFUSED_GL)
            _check_mujoco_gl()
        return _run_recipe(verb, rest) if verb.takes_recipe else _run_own_arguments(verb, rest)
    except WorldAgenError as err:
        # our own errors already name the file, key or step: one line, no traceback
        print(f"worldagen: {type(err).__name__ + ': ' if err.named else ''}{err}")
        return err.exit_code
    except (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as err:
        # a path the checks before the run could not foresee: the OS names it in one line
        print(f"worldagen: {err}")
        return 2
    except SystemExit as stop:  # a command the verb hands its arguments to (study, bench) exits on --help or misuse
        return stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
