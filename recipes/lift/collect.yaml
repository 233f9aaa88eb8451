# Scripted-expert demonstrations for robosuite/Lift.
# worldagen collect recipes/lift/collect.yaml [key=value ...]
run_name: lift
env:
  name: robosuite/Lift
  size: 64
data:
  episodes: 100
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
