# Scripted-expert demonstrations for robosuite/NutAssemblyRound.
# worldagen collect recipes/nutassemblyround/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: nutassemblyround
env:
  name: robosuite/NutAssemblyRound
