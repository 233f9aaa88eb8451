# Pretrain the tiny WorldAgen on the robosuite/Lift demonstrations.
# worldagen pretrain recipes/lift/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
train:
  steps: 1000  # training steps (the quickstart sets its own over them)
