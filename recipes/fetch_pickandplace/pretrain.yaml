# Pretrain the tiny WorldAgen on the gym/FetchPickAndPlace demonstrations.
# worldagen pretrain recipes/fetch_pickandplace/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
