# Evaluating a pretrained policy on seeds never used for demonstrations: what every task's eval.yaml shares.
# A task's eval.yaml takes [pretrain.yaml, ../_base/eval.yaml].
eval:
  episodes: 50  # evaluation episodes (scenes)
  workers: 2  # evaluating processes
  videos: 2  # episodes saved as videos
