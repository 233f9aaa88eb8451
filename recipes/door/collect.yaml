# Scripted-expert demonstrations for robosuite/Door.
# worldagen collect recipes/door/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: door
env:
  name: robosuite/Door
