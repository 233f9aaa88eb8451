# Evaluate the pretrained model on robosuite/Stack, on seeds never used for demonstrations.
# worldagen eval recipes/stack/eval.yaml [key=value ...]
base: pretrain.yaml
eval:
  episodes: 50
  workers: 2
  videos: 2
