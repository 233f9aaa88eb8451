# The LIBERO-Object quickstart: collect, pretrain and evaluate one policy for all 10 tasks.
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl quickstart recipes/libero_object/quickstart.yaml
# Reported figures come from eval.split=test on the official initial states (recipes/_base/libero_eval.yaml).
base: [eval.yaml, ../_base/libero_quickstart.yaml]
