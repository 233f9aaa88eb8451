# The benchmark's protocol: eval.split=test plays each task's official initial states (the first eval.episodes,
# or the subset eval.init_states names); the default validation split plays seeded placements, never those.
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl eval recipes/libero_object/eval.yaml eval.split=test
base: [pretrain.yaml, ../_base/eval.yaml]
eval:
  episodes: 50  # per task: all 50 official initial states on the test split
