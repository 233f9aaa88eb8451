# Test-time training on shifted scenes (explore, adapt LoRA on loss_obs, evaluate) with the paper's one step:
# what every robosuite and gym task's ttt.yaml shares but Lift's (recipes/lift/ttt.yaml holds the shipped default).
# A task's ttt.yaml takes [eval.yaml, ../_base/ttt.yaml].
ttt:
  preset: paper  # the paper's one AdamW step: the early-stopped default was chosen on Lift scenes only
  explore: random  # uniform random actions explore the scene
  frames: 60  # steps per exploration
  windows: 6  # windows cut from each exploration
  explorations: 6  # explorations per scene
  mode: lora  # adapt LoRA adapters, not every weight
  rank: 64  # LoRA rank
  alpha: 32  # LoRA alpha
  lr: 0.0005  # the adaptation's learning rate
  weight_decay: 0.01  # the adaptation's weight decay
  clip_grad: 0.1  # the adaptation's gradient-norm clip
  steps: 1  # one optimiser step over every window
  seeds: [0, 1, 2]  # scene seeds (the test scenes)
  scenes:  # one shift per scene
    - {mass: 3.0}  # dynamics: the object 3x heavier
    - {light: 0.4}  # visual: dimmer light
    - {noise: 0.1}  # sensor: pixel and state noise
    - {layout: 1.5}  # layout: objects placed over a wider range
