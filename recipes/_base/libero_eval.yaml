# The benchmark's protocol, for every LIBERO suite's eval.yaml: eval.split=test plays each task's official
# initial states (the first eval.episodes, or the subset eval.init_states names); the default validation
# split plays seeded placements, never those (worldagen_rl/acting/protocol.py).
eval:
  episodes: 50  # per task: all 50 official initial states on the test split
