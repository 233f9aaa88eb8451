# Evaluate the pretrained model on robosuite/Lift, on seeds never used for demonstrations.
# worldagen eval recipes/lift/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
