# Evaluate the pretrained model on robosuite/NutAssemblyRound, on seeds never used for demonstrations.
# worldagen eval recipes/nutassemblyround/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
