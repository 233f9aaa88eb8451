# Pretrain the tiny WorldAgen on the robosuite/PickPlaceCan demonstrations.
# worldagen pretrain recipes/pickplacecan/pretrain.yaml [key=value ...]
base: [collect.yaml, ../_base/pretrain.yaml]
