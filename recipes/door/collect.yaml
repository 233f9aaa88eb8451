# Scripted-expert demonstrations for robosuite/Door.
# worldagen collect recipes/door/collect.yaml [key=value ...]
run_name: door
env:
  name: robosuite/Door
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
