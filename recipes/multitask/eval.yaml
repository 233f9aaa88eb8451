# Evaluate the multi-task model on each of its tasks (50 episodes each).
base: pretrain.yaml
eval:
  episodes: 50
  workers: 2
