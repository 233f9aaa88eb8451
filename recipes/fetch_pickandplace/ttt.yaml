# Test-time training on shifted gym/FetchPickAndPlace scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/fetch_pickandplace/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
