"""Dataset conversion figures: LIBERO / CALVIN / LeRobot v3.0 into the store, and the store out to LeRobot.

Run as ``python benchmarks/convert.py [--quick]``. Prints a table and writes
``benchmarks/results/convert.json``.

The sources are synthetic files in the published layouts (LIBERO's HDF5 at
128 px with two cameras, CALVIN's per-step npz at 200 / 84 px, LeRobot v3.0
written by :func:`~worldagen_rl.data.lerobot.write_lerobot`), so the figures
are the readers' and the store's cost, not a disk's: steps per second over
the wall time of one :func:`~worldagen_rl.data.convert.convert` call (median
of ``repeats`` calls into fresh stores), with one torch thread. Cases:
``libero_128px`` (kept at 128 px), ``libero_to_64px``, ``calvin_200px`` (the
84 px wrist camera brought to 200), ``calvin_to_128px``,
``export_lerobot_<codec>`` (store at 64 px to LeRobot, lossless
``libx264rgb`` or LeRobot's own ``libsvtav1``) and
``lerobot_<codec>_to_store``. What a whole LIBERO suite or CALVIN split
takes follows by division.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from worldagen_rl.data.convert import convert, export_lerobot

RESULTS = Path(__file__).resolve().parent / "results" / "convert.json"


def _libero_files(root: Path, files: int, demos: int, length: int) -> int:
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    for i in range(files):
        with h5py.File(root / f"task_{i}_demo.hdf5", "w") as f:
            f.create_group("data").attrs["problem_info"] = json.dumps({"language_instruction": f"task {i}"})
            for k in range(demos):
                g = f.create_group(f"data/demo_{k}")
                g["actions"] = rng.uniform(-1, 1, (length, 7))
                g["obs/agentview_rgb"] = rng.integers(0, 256, (length, 128, 128, 3), dtype=np.uint8)
                g["obs/eye_in_hand_rgb"] = rng.integers(0, 256, (length, 128, 128, 3), dtype=np.uint8)
                g["obs/ee_states"] = rng.normal(size=(length, 6))
                g["obs/gripper_states"] = rng.uniform(-0.04, 0.04, (length, 2))
                g["obs/joint_states"] = rng.normal(size=(length, 7))
    return files * demos * length


def _calvin_split(root: Path, windows: int, length: int) -> int:
    rng = np.random.default_rng(1)
    root.mkdir(parents=True)
    frames = windows * length
    for i in range(frames):
        np.savez(root / f"episode_{i:07d}.npz",
                 rgb_static=rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
                 rgb_gripper=rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
                 robot_obs=rng.normal(size=15).astype(np.float32),
                 rel_actions=rng.uniform(-1, 1, 7).astype(np.float32),
                 actions=rng.normal(size=7).astype(np.float32),
                 scene_obs=rng.normal(size=24).astype(np.float32))
    np.save(root / "ep_start_end_ids.npy", np.array([[0, frames - 1]]))
    (root / "lang_annotations").mkdir()
    indx = [(w * length, (w + 1) * length - 1) for w in range(windows)]
    np.save(root / "lang_annotations" / "auto_lang_ann.npy",
            {"info": {"indx": indx}, "language": {"ann": ["push the button"] * windows, "task": ["press"] * windows}},
            allow_pickle=True)
    return frames


def _timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(quick: bool = False) -> dict:
    """Measure and return the figures (see the module docstring)."""
    torch.set_num_threads(1)
    repeats = 1 if quick else 3
    files, demos, length = (2, 2, 50) if quick else (2, 5, 120)
    windows, window = (4, 32) if quick else (10, 64)
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    cases: dict[str, dict] = {}

    def record(case: str, steps: int, seconds: float) -> None:
        cases[case] = {"steps": steps, "seconds": round(seconds, 3), "steps_per_s": round(steps / seconds, 1)}

    counter = iter(range(10**6))
    try:
        steps = _libero_files(tmp / "libero", files, demos, length)
        for case, kwargs in (("libero_128px", {}), ("libero_to_64px", {"image_size": 64})):
            record(case, steps, _timed(lambda: convert(tmp / "libero", "libero", tmp / f"s{next(counter)}",
                                                       progress=False, **kwargs), repeats))
        frames = _calvin_split(tmp / "calvin", windows, window)
        for case, kwargs in (("calvin_200px", {}), ("calvin_to_128px", {"image_size": 128})):
            record(case, frames, _timed(lambda: convert(tmp / "calvin", "calvin", tmp / f"s{next(counter)}",
                                                        progress=False, **kwargs), repeats))
        try:
            import pyarrow  # noqa: F401
        except ImportError as err:
            skipped = f"skipped: pyarrow does not import ({err})"
        else:
            skipped = None
            store = convert(tmp / "libero", "libero", tmp / "store64", progress=False, image_size=64)
            for codec in ("libx264rgb", "libsvtav1"):
                record(f"export_lerobot_{codec}", store.num_steps, _timed(
                    lambda: export_lerobot(store, tmp / f"lerobot_{codec}", codec=codec, overwrite=True), repeats))
                record(f"lerobot_{codec}_to_store", store.num_steps, _timed(
                    lambda: convert(tmp / f"lerobot_{codec}", "lerobot", tmp / f"s{next(counter)}", progress=False),
                    repeats))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"quick": quick, "repeats": repeats, "threads": 1, "cases": cases}
    if skipped:
        out["lerobot"] = skipped
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sources, one repeat")
    args = parser.parse_args(argv)
    result = run(quick=args.quick)
    print(f"{'case':28s} {'steps':>7s} {'seconds':>9s} {'steps/s':>9s}")
    for case, row in result["cases"].items():
        print(f"{case:28s} {row['steps']:7d} {row['seconds']:9.3f} {row['steps_per_s']:9.1f}")
    if "lerobot" in result:
        print(f"lerobot cases {result['lerobot']}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2))
    print(f"wrote {RESULTS}")
    return result


if __name__ == "__main__":
    main()
