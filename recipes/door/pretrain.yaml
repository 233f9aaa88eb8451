# Pretrain the tiny WorldAgen on the robosuite/Door demonstrations.
# worldagen pretrain recipes/door/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
