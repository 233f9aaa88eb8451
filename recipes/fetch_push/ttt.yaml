# Test-time training on shifted gym/FetchPush scenes: explore, adapt LoRA on loss_obs, evaluate.
# worldagen ttt recipes/fetch_push/ttt.yaml [key=value ...]
base: [eval.yaml, ../_base/ttt.yaml]
