# Evaluate the pretrained model on gym/FetchReach, on seeds never used for demonstrations.
# worldagen eval recipes/fetch_reach/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
