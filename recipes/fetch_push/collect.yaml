# Scripted-expert demonstrations for gym/FetchPush.
# worldagen collect recipes/fetch_push/collect.yaml [key=value ...]
run_name: fetch_push
env:
  name: gym/FetchPush
  size: 64
data:
  episodes: 200
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 8
