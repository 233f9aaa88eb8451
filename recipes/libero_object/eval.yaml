# LIBERO-Object under the benchmark's protocol (recipes/_base/libero_eval.yaml):
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl eval recipes/libero_object/eval.yaml eval.split=test
base: [pretrain.yaml, ../_base/eval.yaml, ../_base/libero_eval.yaml]
