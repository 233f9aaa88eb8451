# Pretrain the tiny WorldAgen on the robosuite/Stack demonstrations.
# worldagen pretrain recipes/stack/pretrain.yaml [key=value ...]
base: collect.yaml
model:
  preset: tiny
  n: 1
  m: 5
  units: 3
data:
  batch_size: 64
optim:
  lr: 0.001
  warmup_steps: 50
train:
  steps: 3000
  checkpoint_every: 250
