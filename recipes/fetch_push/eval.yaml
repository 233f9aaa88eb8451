# Evaluate the pretrained model on gym/FetchPush, on seeds never used for demonstrations.
# worldagen eval recipes/fetch_push/eval.yaml [key=value ...]
base: [pretrain.yaml, ../_base/eval.yaml]
