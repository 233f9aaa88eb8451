# Pretrain the tiny WorldAgen on the robosuite/PickPlace demonstrations.
# worldagen pretrain recipes/pickplace/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
train:
  steps: 6000  # training steps on this task
