# Test-time training on shifted robosuite/Door scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/door/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
