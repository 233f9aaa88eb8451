# Pretrain the tiny WorldAgen on the robosuite/Stack demonstrations.
# worldagen pretrain recipes/stack/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
