# Evaluate the pretrained model on robosuite/Door, on seeds never used for demonstrations.
# worldagen eval recipes/door/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
