# Evaluate the pretrained model on robosuite/Stack, on seeds never used for demonstrations.
# worldagen eval recipes/stack/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
