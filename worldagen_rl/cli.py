"""The ``worldagen`` command: ``worldagen VERB [RECIPE.yaml] [key=value ...]``.

``worldagen VERB --help`` lists the recipe keys the verb reads; ``--print-config``
prints the resolved recipe and stops.

Verbs:

* ``envs``: list the registered environments.
* ``collect``: roll scripted experts out into a trajectory store.
* ``pretrain``: train WorldAgen on the store.
* ``eval``: roll the trained actor out and report success.
* ``ttt``: explore, adapt and evaluate per shifted scene.
* ``detect``: how well the policy's live world-model error detects each shift of ttt.scenes (AUROC, detection at 5% false alarm, units to decide).
* ``ttt-ablations``: the paper's TTT ablations (LoRA rank, TTT data, LoRA vs full) on the recipe's scenes.
* ``quickstart``: collect, pretrain and evaluate in one go (the README's command; with no recipe, recipes/lift/quickstart.yaml).
* ``study STUDY.yaml [--report] [--commit] [--jobs N] [--cells] [--check] [--seal]``: a grid of regime x arm x training seed cells,
  each collected, pretrained and evaluated on validation and test scenes; resumable, one JSON per cell.
* ``model-info PRESET``: parameter counts, tokens and FLOPs per unit.
* ``convert SRC --format libero|lerobot|calvin DEST``: a dataset into our store.
* ``verify STORE``: check every file of a trajectory store against its checksums.
* ``manifest DIR``: check a policy folder and, if it has none (written before manifests), write its
  ``manifest.json`` and ``trained_on.json`` (``WorldAgenPolicy.add_manifest``).
* ``bench [--quick]``: the benchmark suite.

A bad recipe stops before any work with a one-line message and exit code 2, and so does a
``MUJOCO_GL`` that mujoco would refuse on import (every verb that may start a simulator checks it).

Examples:
    >>> main(["pretrain", "model.n=4", "model.m=2"])
    worldagen: <overrides>: model.n: expected n <= m (observation chunk no longer than the action chunk), got n=4, m=2
    2
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path
from typing import Sequence

from worldagen_rl.errors import RecipeError, SetupError, WorldAgenError
from worldagen_rl.recipe import load_recipe

RECIPE_VERBS = ("collect", "pretrain", "eval", "ttt", "ttt-ablations", "detect", "quickstart")
#: the recipe's path keys each verb writes under (checked writable before any work)
_WRITES = {
    "collect": ("data.store",),
    "pretrain": ("out_dir",),
    "eval": ("out_dir",),
    "ttt": ("out_dir", "ttt.heldout_dir"),
    "ttt-ablations": ("out_dir",),
    "detect": ("out_dir",),
    "quickstart": ("out_dir", "data.store"),
}


#: the MUJOCO_GL renderers to name, per system, and every value mujoco accepts there
#: (mujoco/rendering/classic/gl_context.py: it raises on import for any other)
_GL_RENDERERS = {"Linux": ("egl", "osmesa", "glfw"), "Darwin": ("cgl", "glfw"), "Windows": ("wgl", "glfw")}
_GL_ACCEPTED = {"Linux": ("glx",), "": ("", "enable", "enabled", "on", "true", "1", "disable", "disabled", "off",
                                        "false", "0")}
#: the verbs that never start a simulator, so never read MUJOCO_GL
_NO_SIMULATOR = ("model-info", "convert", "verify")


def _check_mujoco_gl() -> None:
    """Refuse, in one line, a ``MUJOCO_GL`` that ``import mujoco`` would meet with a traceback."""
    value = os.environ.get("MUJOCO_GL")
    if value is None:
        return
    system = platform.system()
    named = _GL_RENDERERS.get(system, ("glfw",))
    if value.lower().strip() not in (*named, *_GL_ACCEPTED.get(system, ()), *_GL_ACCEPTED[""]):
        raise SetupError(f"MUJOCO_GL={value!r}: not a renderer mujoco knows; expected {', '.join(named[:-1])} or "
                         f"{named[-1]} (e.g. MUJOCO_GL={named[0]}, which renders offscreen without a display)")


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (a :class:`RecipeError`), as a bad recipe's are."""

    def error(self, message: str):
        raise RecipeError(f"{self.prog.removeprefix('worldagen ')}: {message} (see {self.prog} --help)")


#: the eval keys pretraining reads when it evaluates as it trains (``train.eval_every``)
_EVAL_WHILE_TRAINING = ("eval.split", "eval.seed", "eval.validation_seed", "eval.test_seed", "eval.workers",
                        "eval.replan_interval", "eval.temporal_ensemble", "eval.history", "eval.world_step",
                        "eval.approximate_slide")
#: the recipe groups (or single keys) each verb reads ("" for the top-level keys), for ``worldagen VERB --help``;
#: a verb with "logger" logs to ``logger.backend``, whose package is checked before any work
_GROUPS = {
    "collect": ("", "env", "data"),
    "pretrain": ("", "env", "data", "model", "loss", "optim", "train", "logger", *_EVAL_WHILE_TRAINING),
    "eval": ("", "env", "model", "eval", "logger"),
    "ttt": ("", "env", "data", "model", "eval", "ttt", "logger"),
    "ttt-ablations": ("", "env", "data", "model", "eval", "ttt", "logger"),
    "detect": ("", "env", "model", "eval", "ttt", "logger"),
    "quickstart": ("", "env", "data", "model", "loss", "optim", "train", "eval", "logger"),
}
_FLAGS = ("-h", "--help", "--print-config")


def _verb_help(verb: str) -> str:
    """``worldagen VERB --help``: what the verb does and the recipe keys it reads, one line each."""
    import re

    from worldagen_rl.recipe import recipe_keys

    what = re.search(rf"^\* ``{re.escape(verb)}``: (.*)$", __doc__, re.M)
    rows = [r for r in recipe_keys() if (r[0].split(".")[0] if "." in r[0] else "") in _GROUPS[verb]
            or r[0] in _GROUPS[verb]]
    column = "default"
    if verb == "quickstart":  # its defaults are its recipe's values
        rows, column = _quickstart_rows(rows)
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [
        f"usage: worldagen {verb} [RECIPE.yaml] [key=value ...] [--print-config]",
        "",
        f"{what.group(1) if what else verb}",
        "--print-config prints the resolved recipe (YAML) and stops.",
        "",
        f"recipe keys (key, type, {column}, meaning):",
    ]
    lines += ["  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3] for r in rows]
    return "\n".join(lines)


def _quickstart_recipe() -> str:
    """``recipes/lift/quickstart.yaml``, as a path relative to the current folder where it lies below it."""
    from worldagen_rl.train.jobs import quickstart_recipe

    path = quickstart_recipe()
    return str(path.relative_to(Path.cwd().resolve()) if path.is_relative_to(Path.cwd().resolve()) else path)


def _quickstart_rows(rows: list) -> tuple[list, str]:
    """``--help``'s rows with the quickstart recipe's values in the default column (the schema's without a checkout)."""
    import json

    from omegaconf import Container, OmegaConf

    try:
        path = _quickstart_recipe()
    except RecipeError:  # no checkout beside the package: the schema's defaults
        return rows, "default"
    cfg = load_recipe(path)
    shown = []
    for key, kind, _, text in rows:
        value = OmegaConf.select(cfg, key)
        value = OmegaConf.to_container(value) if isinstance(value, Container) else value
        shown.append((key, kind, (value or "''") if isinstance(value, str) else json.dumps(value), text))
    return shown, f"default (from {path})"


def _split(args: Sequence[str]) -> tuple[str | None, list[str]]:
    path = None
    overrides = []
    for arg in args:
        if "=" not in arg and path is None and (arg.endswith((".yaml", ".yml")) or not overrides):
            path = arg
        else:
            overrides.append(arg)
    return path, overrides


def _envs() -> int:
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


def _check_before_work(verb: str, cfg, where: str) -> None:
    """What a recipe must hold on this machine for ``verb``, cheapest first; a :class:`RecipeError` names the key."""
    from worldagen_rl.recipe import check_device, check_env, check_logger, check_writable

    check_writable(cfg, _WRITES[verb], where)
    if "logger" in _GROUPS[verb]:
        check_logger(cfg.logger, where)
    if verb in ("pretrain", "quickstart"):  # the verbs that train on train.device
        check_device(cfg, where)
    if verb in ("eval", "ttt", "ttt-ablations", "detect"):
        if cfg.eval.checkpoint and not Path(cfg.eval.checkpoint).exists():
            raise RecipeError(f"{where}: eval.checkpoint: no such checkpoint {cfg.eval.checkpoint}")
        if cfg.eval.policy and cfg.eval.checkpoint:
            raise RecipeError(f"{where}: eval.policy={cfg.eval.policy} and eval.checkpoint={cfg.eval.checkpoint} "
                              "both name a policy: give one")
    if verb != "collect" and cfg.model.text_encoder == "clip" and not cfg.model.text_encoder_path:
        raise RecipeError(f"{where}: model.text_encoder_path: the clip text encoder needs a local CLIP folder, got none")
    if verb in ("eval", "ttt", "ttt-ablations", "detect", "quickstart") and cfg.model.n > 1 and not cfg.model.causal:
        raise RecipeError(f"{where}: model.causal: acting with model.n={cfg.model.n} > 1 needs model.causal=true "
                          "(the frames of a chunk do not exist yet when it is planned)")
    if verb in ("ttt", "ttt-ablations", "detect"):  # before the model loads
        if not cfg.ttt.scenes:
            raise RecipeError(f"{where}: ttt.scenes: expected at least one shift (e.g. [{{mass: 2.0}}]), got none")
    if verb in ("ttt", "ttt-ablations"):
        from worldagen_rl.transforms.units import window_length

        m = cfg.model
        need = window_length(m.n, m.m, m.units, causal=m.causal)
        for key, steps in (("ttt.frames", cfg.ttt.frames), ("env.horizon", cfg.env.horizon)):
            if steps is not None and steps < need:
                raise RecipeError(f"{where}: {key}: an exploration window of {m.units} units (n={m.n}, m={m.m}) "
                                  f"needs {need} steps of one trajectory, got {key}={steps}")
    if verb != "pretrain":  # pretraining reads the store, not the env (imports the env modules: last)
        check_env(cfg, where)


def _verify(rest: Sequence[str]) -> int:
    from worldagen_rl.data.store import StoreError, TrajectoryStore

    parser = argparse.ArgumentParser(prog="worldagen verify")
    parser.add_argument("store")
    path = parser.parse_args(rest).store
    try:
        store = TrajectoryStore.open(path)
        files = store.verify()
    except StoreError as err:
        print(f"worldagen: {err}")
        return 2
    print(f"{path}: {store.num_episodes} episodes, {store.num_steps} steps, {files} files: sizes and crc32 match")
    return 0


def _manifest(rest: Sequence[str]) -> int:
    from worldagen_rl.policy import WorldAgenPolicy

    parser = _Parser(prog="worldagen manifest")
    parser.add_argument("folder")
    folder = parser.parse_args(rest).folder
    written = WorldAgenPolicy.add_manifest(folder)
    print(f"{folder}: {'manifest.json written' if written else 'every file matches its manifest.json (left as it is)'}")
    return 0


def _run_recipe_verb(verb: str, cfg, path: str | None = None, overrides: Sequence[str] = ()) -> int:
    if verb == "collect":
        from worldagen_rl.train.jobs import run_collect

        run_collect(cfg)
    elif verb == "pretrain":
        from worldagen_rl.train.pretrain import pretrain

        pretrain(cfg)
    elif verb == "eval":
        from worldagen_rl.acting.evaluate import run_eval

        run_eval(cfg)
    elif verb == "ttt":
        from worldagen_rl.ttt.loop import run_ttt

        run_ttt(cfg)
    elif verb == "ttt-ablations":
        from worldagen_rl.ttt.ablations import run_ablations

        run_ablations(cfg, list(overrides), recipe_path=path)
    elif verb == "detect":
        from worldagen_rl.ttt.detect import run_detect

        run_detect(cfg)
    elif verb == "quickstart":
        from worldagen_rl.train.jobs import quickstart

        quickstart(cfg)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbs = RECIPE_VERBS + ("envs", "model-info", "convert", "verify", "manifest", "bench", "study")
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in verbs:
        print(__doc__.split("Examples:")[0].strip())
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nworldagen: unknown verb {argv[0]!r}; expected one of {', '.join(verbs)}")
            return 2
        return 0
    verb, rest = argv[0], argv[1:]
    try:
        if verb not in _NO_SIMULATOR and not {"-h", "--help"} & set(rest):
            _check_mujoco_gl()  # before anything imports mujoco, which raises on a value it does not know
        if verb == "envs":
            return _envs()
        if verb == "model-info":
            from worldagen_rl.models.config import PRESETS
            from worldagen_rl.models.info import print_model_info

            parser = _Parser(prog="worldagen model-info")
            parser.add_argument("preset", nargs="?", default="tiny")
            preset = parser.parse_args(rest).preset
            if preset not in PRESETS:
                raise RecipeError(f"model-info: unknown preset {preset!r}; expected one of {', '.join(sorted(PRESETS))}")
            print_model_info(preset)
            return 0
        if verb == "convert":
            from worldagen_rl.data.convert import convert

            parser = _Parser(prog="worldagen convert")
            parser.add_argument("src")
            parser.add_argument("dest")
            parser.add_argument("--format", required=True, choices=("libero", "lerobot", "calvin"))
            parser.add_argument("--image-size", type=int, default=None)
            parser.add_argument("--camera-map", default=None, help="SRC=image,SRC2=wrist_image")
            parser.add_argument("--state-map", default=None, help="columns: i, a:b, fingers(i,j); or 'libero'")
            parser.add_argument("--action-key", default=None)
            args = parser.parse_args(rest)
            if args.image_size is not None and args.image_size < 1:
                parser.error(f"argument --image-size: expected a positive number of pixels, got {args.image_size}")
            from worldagen_rl.data.convert import reader_options

            try:
                options = reader_options(args.format, camera_map=args.camera_map, state_map=args.state_map,
                                         action_key=args.action_key)
            except ValueError as err:
                print(f"worldagen: {err}")
                return 2
            convert(args.src, args.format, args.dest, image_size=args.image_size, **options)
            return 0
        if verb == "verify":
            return _verify(rest)
        if verb == "manifest":
            return _manifest(rest)
        if verb == "study":
            from worldagen_rl.train.study import main as study_main

            return study_main(rest)
        if verb == "bench":
            # the benchmarks live beside the package in a checkout, not inside it
            sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
            from benchmarks.__main__ import main as bench_main

            return bench_main(rest)
        flags = [a for a in rest if a in _FLAGS]
        rest = [a for a in rest if a not in _FLAGS]
        if "-h" in flags or "--help" in flags:
            print(_verb_help(verb))
            return 0
        unknown = [a for a in rest if a.startswith("-") and "=" not in a]
        if unknown:
            raise RecipeError(f"{verb}: unknown option {unknown[0]!r}; expected a recipe, key=value, "
                              f"--help or --print-config")
        path, overrides = _split(rest)
        if verb == "quickstart" and path is None:  # the shipped recipe
            path = _quickstart_recipe()
        cfg = load_recipe(path, overrides)
        where = path or ("<overrides>" if overrides else "<defaults>")  # as load_recipe names it
        if "--print-config" in flags:
            from omegaconf import OmegaConf

            print(OmegaConf.to_yaml(cfg), end="")
            return 0
        _check_before_work(verb, cfg, where)
        return _run_recipe_verb(verb, cfg, path, overrides)
    except WorldAgenError as err:
        # our own errors already name the file, key or step: one line, no traceback
        print(f"worldagen: {type(err).__name__ + ': ' if err.named else ''}{err}")
        return err.exit_code
    except (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError) as err:
        # a path the checks before the run could not foresee: the OS names it in one line
        print(f"worldagen: {err}")
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
