# Scripted-expert demonstrations for gym/FetchPickAndPlace.
# worldagen collect recipes/fetch_pickandplace/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: fetch_pickandplace
env:
  name: gym/FetchPickAndPlace
