# Scripted-expert demonstrations for gym/FetchPush.
# worldagen collect recipes/fetch_push/collect.yaml [key=value ...]
base: ../_base/collect.yaml
run_name: fetch_push
env:
  name: gym/FetchPush
