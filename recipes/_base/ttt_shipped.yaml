# The shipped TTT default, chosen on Lift validation scenes (docs/results/recipe_notes.md): the policy explores
# the scene, then up to 10 early-stopped AdamW steps into LoRA. A task's ttt.yaml takes [eval.yaml, this file]
# and adds its scenes (recipes/_base/ttt.yaml holds the paper's one step, with random exploration).
ttt:
  explore: policy  # the pretrained policy explores the scene (chosen on validation scenes: docs/results/recipe_notes.md)
  frames: 60
  windows: 10
  explorations: 6
  mode: lora
  rank: 64
  alpha: 32
  lr: 0.0005
  weight_decay: 0.01
  clip_grad: 0.1
  # up to 10 AdamW steps, stopped early on a quarter of the exploration's own windows, the best step kept
  # (chosen on validation scenes: docs/results/recipe_notes.md; ttt.preset=paper: one step)
  steps: 10
  val_fraction: 0.25
  patience: 2
