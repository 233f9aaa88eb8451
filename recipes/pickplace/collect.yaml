# Scripted-expert demonstrations for robosuite/PickPlace.
# worldagen collect recipes/pickplace/collect.yaml [key=value ...]
run_name: pickplace
env:
  name: robosuite/PickPlace
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
