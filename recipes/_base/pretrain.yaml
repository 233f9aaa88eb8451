# Pretraining the tiny WorldAgen: what every robosuite and gym task's pretrain.yaml shares.
# A task's pretrain.yaml takes [collect.yaml, ../_base/pretrain.yaml] and adds what differs (e.g. train.steps).
model:
  preset: tiny  # the small model that trains on a CPU
  n: 1  # observations per unit
  m: 5  # actions per unit (the action chunk)
  units: 3  # units in a context window
data:
  batch_size: 64  # windows per training step
optim:
  lr: 0.001  # peak learning rate
  warmup_steps: 50  # linear warm-up steps
train:
  steps: 3000  # training steps
  checkpoint_every: 250  # steps between checkpoints
