# Evaluate the pretrained model on robosuite/PickPlaceCan, on seeds never used for demonstrations.
# worldagen eval recipes/pickplacecan/eval.yaml [key=value ...]
base: pretrain.yaml
eval:
  episodes: 50
  workers: 2
  videos: 2
