# Scripted-expert demonstrations for robosuite/Lift.
# worldagen collect recipes/lift/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: lift
env:
  name: robosuite/Lift
data:
  episodes: 100  # demonstrations to collect
