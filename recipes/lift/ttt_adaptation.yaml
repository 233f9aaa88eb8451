# How TTT steps the adapter, chosen on validation scenes: the paper's one AdamW step of lr 5e-4 against
# several steps chosen by early stopping on a quarter of the exploration's own windows (AdamW at
# lr 5e-4 and 1e-4). World-model loss only (ttt.evaluate: false), on the same held-out shifted
# expert episodes for every variant; scene seeds 5 and 6 (validation scenes) of ttt.yaml's five families.
# worldagen ttt-ablations recipes/lift/ttt_adaptation.yaml eval.policy=POLICY_FOLDER [key=value ...]
base: ttt.yaml
ttt:
  evaluate: false
  seeds: [5, 6]
  ablations: [adaptation]
