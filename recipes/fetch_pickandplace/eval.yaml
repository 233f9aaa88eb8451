# Evaluate the pretrained model on gym/FetchPickAndPlace, on seeds never used for demonstrations.
# worldagen eval recipes/fetch_pickandplace/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
