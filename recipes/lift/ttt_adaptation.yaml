# How TTT steps the adapter, chosen on validation scenes: the paper's one AdamW step of lr 5e-4 against
# several steps chosen by early stopping on a quarter of the exploration's own windows (AdamW at
# lr 5e-4 and 1e-4). World-model loss only (ttt.evaluate: false), on the same held-out shifted
# expert episodes for every variant; ttt.yaml's five families at scene seed 5 (a validation scene).
# Measured: docs/results/ttt_lift (how it ran: docs/results/recipe_notes.md).
# worldagen ttt-ablations recipes/lift/ttt_adaptation.yaml eval.policy=POLICY_FOLDER [key=value ...]
base: ttt.yaml
ttt:
  explore: random  # random actions explore (the default when this sweep ran)
  steps: 1  # the sweep's own settings are the paper's: every variant of the group sets what it changes
  val_fraction: 0.0
  evaluate: false
  seeds: [5]
  ablations: [adaptation]
