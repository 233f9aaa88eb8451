# Test-time training on shifted robosuite/Stack scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/stack/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
