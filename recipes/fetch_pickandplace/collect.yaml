# Scripted-expert demonstrations for gym/FetchPickAndPlace.
# worldagen collect recipes/fetch_pickandplace/collect.yaml [key=value ...]
run_name: fetch_pickandplace
env:
  name: gym/FetchPickAndPlace
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
