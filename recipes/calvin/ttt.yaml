# The paper's CALVIN TTT: 34 training instructions x 60-frame explorations x 6 windows = 204
# samples in the first scene, LoRA rank 128, one optimiser step.
base: eval.yaml
ttt:
  explore: policy
  frames: 60
  windows: 6
  explorations: 34
  rank: 128
  alpha: 32
  lr: 0.0005
  steps: 1
