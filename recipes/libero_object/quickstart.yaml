# The LIBERO-Object quickstart: collect, pretrain and evaluate one policy for all 10 tasks.
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl quickstart recipes/libero_object/quickstart.yaml
# Reported figures come from eval.split=test on the official initial states (benchmarks/libero_quickstart.py
# runs it as resumable cells: docs/results/libero_quickstart).
base: eval.yaml
