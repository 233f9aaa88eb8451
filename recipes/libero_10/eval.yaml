# LIBERO's usual protocol: 50 episodes per task from the suite's fixed initial states.
base: pretrain.yaml
eval:
  episodes: 50
