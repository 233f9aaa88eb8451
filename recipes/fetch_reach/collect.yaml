# Scripted-expert demonstrations for gym/FetchReach.
# worldagen collect recipes/fetch_reach/collect.yaml [key=value ...]
run_name: fetch_reach
env:
  name: gym/FetchReach
  size: 64
data:
  episodes: 100
  workers: 2
  seed: 0
  action_noise: 0.1
  stop_after_success: 20  # Reach is solved in 1-6 steps: 20 more make every demo longer than a 20-step window
