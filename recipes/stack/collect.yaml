# Scripted-expert demonstrations for robosuite/Stack.
# worldagen collect recipes/stack/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: stack
env:
  name: robosuite/Stack
