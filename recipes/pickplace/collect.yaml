# Scripted-expert demonstrations for robosuite/PickPlace.
# worldagen collect recipes/pickplace/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: pickplace
env:
  name: robosuite/PickPlace
