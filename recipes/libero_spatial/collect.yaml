# Scripted-expert demonstrations of LIBERO-Spatial's 10 tasks, one store per task: each from a seeded draw
# of the task's BDDL placement sampler, never one of its 50 official initial states (those are the test split).
# The experts' figures on the official states: docs/results/libero_experts. In the LIBERO venv (docs/libero.md):
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl collect recipes/libero_spatial/collect.yaml
base: ../_base/collect.yaml
run_name: libero_spatial
env:
  # the visual meshes drawn with fewer triangles (LIBERO-Object task 0: 72% fewer, a 64 px frame 3-4x faster on
  # llvmpipe, a mean pixel change of 1.8 / 255), the physics untouched (docs/libero.md, rendering)
  mesh_cells: 32
  tasks: [libero/libero_spatial/0, libero/libero_spatial/1, libero/libero_spatial/2, libero/libero_spatial/3, libero/libero_spatial/4, libero/libero_spatial/5, libero/libero_spatial/6, libero/libero_spatial/7, libero/libero_spatial/8, libero/libero_spatial/9]
data:
  store: data/libero_spatial
  episodes: 20  # demonstrations per task
  action_noise: 0.05  # half the robosuite experts' 0.1: LIBERO's objects are smaller than Lift's cube (not tuned)
  missed_grasps: 0.25  # a quarter of the demos miss the first grasp and retry (not tuned)
  batch_size: 60  # windows per training step: a multiple of the 10 tasks (each gives an equal share)
