# Pretrain the tiny WorldAgen on the gym/FetchPush demonstrations.
# worldagen pretrain recipes/fetch_push/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
