# Test-time training on shifted robosuite/PickPlace scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/pickplace/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
