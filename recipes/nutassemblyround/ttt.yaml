# Test-time training on shifted robosuite/NutAssemblyRound scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/nutassemblyround/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
