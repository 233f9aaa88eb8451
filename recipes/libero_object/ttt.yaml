# TTT on LIBERO-PRO's perturbations (each plays its perturbed suite's own initial states) and a visual shift.
# The shipped default (policy exploration, early-stopped AdamW into LoRA) as on Lift; not yet chosen on
# LIBERO validation placements (issue 35).
base: [eval.yaml, ../_base/ttt_shipped.yaml]
ttt:
  seeds: [0]
  scenes:
    - {pro_env: 1}  # LIBERO-PRO: another scene (environment) around the same objects
    - {pro_object: 1}  # LIBERO-PRO: other objects' looks
    - {pro_lan: 1}  # LIBERO-PRO: a reworded instruction (not in the frames: a negative control)
    - {light: [0.3, 0.5]}  # the toolkit's visual shift: dimmer light
