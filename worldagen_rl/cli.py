"""The ``worldagen`` command: ``worldagen VERB [RECIPE.yaml] [key=value ...]``.

Verbs:

* ``envs``: list the registered environments.
* ``collect``: roll scripted experts out into a trajectory store.
* ``pretrain``: train WorldAgen on the store.
* ``eval``: roll the trained actor out and report success.
* ``ttt``: explore, adapt and evaluate per shifted scene.
* ``ttt-ablations``: the paper's TTT ablations (LoRA rank, TTT data, LoRA vs full) on the recipe's scenes.
* ``quickstart``: collect, pretrain and evaluate in one go (the README's command).
* ``model-info PRESET``: parameter counts, tokens and FLOPs per unit.
* ``convert SRC --format libero|lerobot|calvin DEST``: a dataset into our store.
* ``verify STORE``: check every file of a trajectory store against its checksums.
* ``bench [--quick]``: the benchmark suite.

A bad recipe stops before any work with a one-line message and exit code 2.

Examples:
    >>> main(["pretrain", "model.n=4", "model.m=2"])
    worldagen: <overrides>: model.n: expected n <= m (observation chunk no longer than the action chunk), got n=4, m=2
    2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from worldagen_rl.recipe import RecipeError, load_recipe

RECIPE_VERBS = ("collect", "pretrain", "eval", "ttt", "ttt-ablations", "quickstart")
#: errors whose message is complete in one line (the file, key or step it is about)
_ONE_LINE_ERRORS = ("StoreError", "CheckpointError", "AdapterError", "DataFormatError", "NonFiniteLossError")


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


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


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


def _run_recipe_verb(verb: str, cfg, path: str | None = None, overrides: Sequence[str] = ()) -> int:
    if verb == "collect":
        from worldagen_rl.train.jobs import run_collect

        run_collect(cfg)
    elif verb == "pretrain":
        from worldagen_rl.train.pretrain import pretrain

        pretrain(cfg)
    elif verb == "eval":
        from worldagen_rl.train.evaluate import run_eval

        run_eval(cfg)
    elif verb == "ttt":
        from worldagen_rl.ttt.loop import run_ttt

        run_ttt(cfg)
    elif verb == "ttt-ablations":
        from worldagen_rl.ttt.ablations import run_ablations

        run_ablations(cfg, list(overrides), recipe_path=path)
    elif verb == "quickstart":
        from worldagen_rl.train.jobs import quickstart

        quickstart(cfg)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbs = RECIPE_VERBS + ("envs", "model-info", "convert", "verify", "bench")
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in verbs:
        print(__doc__.split("Examples:")[0].strip())
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nworldagen: unknown verb {argv[0]!r}; expected one of {', '.join(verbs)}")
            return 2
        return 0
    verb, rest = argv[0], argv[1:]
    try:
        if verb == "envs":
            return _envs()
        if verb == "model-info":
            from worldagen_rl.models.info import print_model_info

            parser = argparse.ArgumentParser(prog="worldagen model-info")
            parser.add_argument("preset", nargs="?", default="tiny")
            print_model_info(parser.parse_args(rest).preset)
            return 0
        if verb == "convert":
            from worldagen_rl.data.convert import convert

            parser = argparse.ArgumentParser(prog="worldagen convert")
            parser.add_argument("src")
            parser.add_argument("dest")
            parser.add_argument("--format", required=True, choices=("libero", "lerobot", "calvin"))
            parser.add_argument("--image-size", type=_positive, default=None)
            parser.add_argument("--camera-map", default=None, help="SRC=image,SRC2=wrist_image")
            parser.add_argument("--state-map", default=None, help="columns: i, a:b, fingers(i,j); or 'libero'")
            parser.add_argument("--action-key", default=None)
            args = parser.parse_args(rest)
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
        if verb == "bench":
            # the benchmarks live beside the package in a checkout, not inside it
            sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
            from benchmarks.__main__ import main as bench_main

            return bench_main(rest)
        path, overrides = _split(rest)
        if verb == "quickstart" and path is None:
            from worldagen_rl.train.jobs import QUICKSTART_OVERRIDES

            overrides = [*QUICKSTART_OVERRIDES, *overrides]
        cfg = load_recipe(path, overrides)
        if verb != "pretrain":  # pretraining reads the store, not the env
            from worldagen_rl.recipe import check_env

            check_env(cfg, path or "<defaults>")
        return _run_recipe_verb(verb, cfg, path, overrides)
    except RecipeError as err:
        print(f"worldagen: {err}")
        return 2
    except FileNotFoundError as err:
        print(f"worldagen: {err}")
        return 2
    except Exception as err:
        # our own errors already name the file, key or step: one line, no traceback
        if type(err).__name__ in _ONE_LINE_ERRORS:
            print(f"worldagen: {type(err).__name__}: {err}")
            return 1
        raise


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
