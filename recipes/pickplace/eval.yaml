# Evaluate the pretrained model on robosuite/PickPlace, on seeds never used for demonstrations.
# worldagen eval recipes/pickplace/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
