# Scripted-expert demonstrations for robosuite/PickPlaceCan.
# worldagen collect recipes/pickplacecan/collect.yaml [key=value ...]
run_name: pickplacecan
env:
  name: robosuite/PickPlaceCan
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
