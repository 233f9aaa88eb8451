# TTT on LIBERO-PRO's perturbations (each plays its perturbed suite's own initial states) and a visual shift,
# for every LIBERO suite's ttt.yaml, with the shipped default of recipes/_base/ttt_shipped.yaml: not yet chosen
# on LIBERO validation placements (issue 35).
ttt:
  seeds: [0]
  scenes:
    - {pro_env: 1}  # LIBERO-PRO: another scene (environment) around the same objects
    - {pro_object: 1}  # LIBERO-PRO: other objects' looks
    - {pro_lan: 1}  # LIBERO-PRO: a reworded instruction (not in the frames: a negative control)
    - {light: [0.3, 0.5]}  # the toolkit's visual shift: dimmer light
