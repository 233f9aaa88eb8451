# Scripted-expert demonstrations for gym/FetchReach.
# worldagen collect recipes/fetch_reach/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: fetch_reach
env:
  name: gym/FetchReach
data:
  episodes: 100  # demonstrations to collect
  stop_after_success: 20  # Reach is solved in 1-6 steps: 20 more make every demo longer than a 20-step window
