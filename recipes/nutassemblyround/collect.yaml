# Scripted-expert demonstrations for robosuite/NutAssemblyRound.
# worldagen collect recipes/nutassemblyround/collect.yaml [key=value ...]
run_name: nutassemblyround
env:
  name: robosuite/NutAssemblyRound
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
