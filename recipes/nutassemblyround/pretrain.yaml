# Pretrain the tiny WorldAgen on the robosuite/NutAssemblyRound demonstrations.
# worldagen pretrain recipes/nutassemblyround/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
train:
  steps: 4000  # training steps on this task
