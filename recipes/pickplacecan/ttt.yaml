# Test-time training on shifted robosuite/PickPlaceCan scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/pickplacecan/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
