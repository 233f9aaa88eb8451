# The paper's LIBERO TTT: per scene, 6 seeds x 6 windows of 60-frame explorations, LoRA rank 64.
base: eval.yaml
ttt:
  preset: paper  # the paper's one AdamW step: the early-stopped default was chosen on Lift scenes only
  explore: policy
  frames: 60
  windows: 6
  explorations: 6
  rank: 64
  alpha: 32
  lr: 0.0005
  steps: 1
