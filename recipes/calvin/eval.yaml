# CALVIN's protocol: 1000 chains of five instructions, average chain length.
base: pretrain.yaml
eval:
  episodes: 1000
