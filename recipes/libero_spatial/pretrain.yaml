# One language-conditioned policy for all 10 LIBERO-Spatial tasks: the instruction says which object goes where.
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl pretrain recipes/libero_spatial/pretrain.yaml
base: [../_base/pretrain.yaml, collect.yaml, ../_base/libero_pretrain.yaml]
