# Scripted-expert demonstrations for robosuite/Stack.
# worldagen collect recipes/stack/collect.yaml [key=value ...]
run_name: stack
env:
  name: robosuite/Stack
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
