# Test-time training on shifted robosuite/Lift scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/lift/ttt.yaml eval.policy=POLICY_FOLDER [key=value ...]
# Five shift families (two visual, one sensor, one layout, one dynamics), each a range: every scene seed
# draws its own value. Scene seeds 0-2 are the test scenes (figures); 5-6 are the validation scenes that
# TTT's settings are chosen on (ttt_adaptation.yaml). Their exploration, held-out and detection episodes
# never overlap (seeds 50000 / 70000 / 60000 + 1000 x scene seed).
base: [eval.yaml, ../_base/ttt_shipped.yaml]  # the shipped TTT default
ttt:
  seeds: [0, 1, 2]
  scenes:
    - {light: [0.3, 0.5]}  # visual: dimmer light
    - {table_color: [0.6, 0.9]}  # visual: the table's colour
    - {noise: [0.05, 0.1]}  # sensor: pixel and state noise
    - {layout: [1.5, 2.0]}  # layout: the cube placed over a wider range
    - {mass: [2.5, 4.0]}  # dynamics: a heavier cube
