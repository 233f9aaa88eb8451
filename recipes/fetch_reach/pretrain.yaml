# Pretrain the tiny WorldAgen on the gym/FetchReach demonstrations.
# worldagen pretrain recipes/fetch_reach/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
train:
  steps: 1000  # training steps on this task
