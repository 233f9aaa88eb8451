# Scripted-expert demonstrations for robosuite/PickPlaceCan.
# worldagen collect recipes/pickplacecan/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: pickplacecan
env:
  name: robosuite/PickPlaceCan
