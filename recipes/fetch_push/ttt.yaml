# Test-time training on shifted gym/FetchPush scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/fetch_push/ttt.yaml [key=value ...]
base: eval.yaml
ttt:
  preset: paper  # the paper's one AdamW step: the early-stopped default was chosen on Lift scenes only
  explore: random
  frames: 60
  windows: 6
  explorations: 6
  mode: lora
  rank: 64
  alpha: 32
  lr: 0.0005
  weight_decay: 0.01
  clip_grad: 0.1
  steps: 1
  seeds: [0, 1, 2]
  scenes:
    - {mass: 3.0}
    - {light: 0.4}
    - {noise: 0.1}
    - {layout: 1.5}
