"""LIBERO frames with clustered visual meshes: triangles, frame time and pixel change per grid (``env.mesh_cells``).

Run from the LIBERO venv::

    MUJOCO_GL=egl .venv-libero/bin/python -m benchmarks.libero_meshes      # writes benchmarks/results/libero_meshes.json

One scene (``libero_object`` task 0 after a reset), each camera at 64 px drawn
by a fresh ``mujoco.Renderer`` with the fast render's settings (no
multisampling, shadows, reflections or skybox; the visual geom group only);
for each grid the model's faces are restored and
:func:`~worldagen_rl.envs.render.cluster_visual_meshes` applied, and each
figure is the median of ``--frames`` frames. The pixel change is against the
unclustered frame of the same state.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402,F401 - before LIBERO (robosuite first crashes when triton loads)

from worldagen_rl.envs.libero_env import make_libero_env  # noqa: E402
from worldagen_rl.envs.render import cluster_visual_meshes, fast_render_model, fast_render_scene  # noqa: E402

import mujoco  # noqa: E402  - after the toolkit: mujoco first, then tensordict, crashes
import numpy as np  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "libero_meshes.json"
CAMERAS = ("agentview", "robot0_eye_in_hand")


def _frames(model, data, camera: str, size: int, count: int) -> tuple[np.ndarray, float]:
    renderer = mujoco.Renderer(model, size, size)
    fast_render_scene(renderer.scene)
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[1] = 1  # robosuite's and LIBERO's visual geoms
    renderer.update_scene(data, camera=camera, scene_option=option)
    image = renderer.render().copy()
    times = []
    for _ in range(count):
        start = time.perf_counter()
        renderer.update_scene(data, camera=camera, scene_option=option)
        renderer.render()
        times.append(time.perf_counter() - start)
    return image, 1000 * statistics.median(times)


def run(grids=(None, 48, 32, 24, 16), size: int = 64, frames: int = 25) -> dict:
    env = make_libero_env("libero_object", 0, cameras=(), seed=0)
    env.reset()
    sim = env.base_env.sim_env.env.sim
    model, data = sim.model._model, sim.data._data
    fast_render_model(model)
    faces = (model.mesh_face.copy(), model.mesh_facenormal.copy(), model.mesh_facetexcoord.copy(),
             model.mesh_facenum.copy())
    rows, plain = [], {}
    for cells in grids:
        model.mesh_face[:], model.mesh_facenormal[:], model.mesh_facetexcoord[:], model.mesh_facenum[:] = faces
        before, after = cluster_visual_meshes(model, cells) if cells else (None, None)
        row = {"mesh_cells": cells, "visual_triangles_before": before, "visual_triangles_after": after,
               "triangles": int(model.mesh_facenum.sum()), "load_average": os.getloadavg()}
        for camera in CAMERAS:
            image, ms = _frames(model, data, camera, size, frames)
            plain.setdefault(camera, image)
            change = np.abs(image.astype(int) - plain[camera].astype(int))
            row[camera] = {"frame_ms": round(ms, 1), "mean_change": round(float(change.mean()), 2),
                           "p99_change": float(np.percentile(change, 99))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"scene": "libero_object task 0", "size": size, "frames": frames, "rows": rows}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2))
    print(f"wrote {RESULTS}")
    os._exit(0)  # mujoco.Renderer's EGL contexts crash at interpreter exit in mujoco 2.3.7


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=25)
    run(frames=parser.parse_args().frames)
