# Evaluate the pretrained model on robosuite/PickPlaceCan, on seeds never used for demonstrations.
# worldagen eval recipes/pickplacecan/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
