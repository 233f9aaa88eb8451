# Test-time training on shifted robosuite/Lift scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/lift/ttt.yaml eval.policy=POLICY_FOLDER [key=value ...]
# Five shift families (two visual, one sensor, one layout, one dynamics), each a range: every scene seed
# draws its own value. Scene seeds 0-2 are the test scenes (figures); 5-6 are the validation scenes that
# TTT's settings are chosen on (ttt_adaptation.yaml). Their exploration, held-out and detection episodes
# never overlap (seeds 50000 / 70000 / 60000 + 1000 x scene seed).
base: eval.yaml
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
  seeds: [0, 1, 2]
  scenes:
    - {light: [0.3, 0.5]}  # visual: dimmer light
    - {table_color: [0.6, 0.9]}  # visual: the table's colour
    - {noise: [0.05, 0.1]}  # sensor: pixel and state noise
    - {layout: [1.5, 2.0]}  # layout: the cube placed over a wider range
    - {mass: [2.5, 4.0]}  # dynamics: a heavier cube
