# Test-time training on shifted gym/FetchReach scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/fetch_reach/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
