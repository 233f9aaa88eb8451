# The TTT default this sweep ran around (up to 10 early-stopped AdamW steps at lr 5e-4, LoRA r64, random
# exploration) against its alternatives, on validation scenes (scene seeds 5 and 6; the test scenes are 0-2):
# SGD instead of AdamW, exploring with the noisy policy or the policy itself instead of random actions,
# full fine-tuning instead of LoRA, and the paper's one step (ttt_adaptation.yaml's sweep, on more scenes).
# World-model loss only (ttt.evaluate: false), every variant on the same held-out shifted expert episodes
# and policy rollouts. Measured: docs/results/ttt_lift/validation_600 (what it chose: docs/results/recipe_notes.md).
# worldagen ttt-ablations recipes/lift/ttt_validation.yaml eval.policy=POLICY_FOLDER out_dir=OUT
base: ttt.yaml
ttt:
  explore: random  # the default the sweep ran around; its explore group holds the policy's run
  evaluate: false
  seeds: [5, 6]
  ablations: [optimizer, explore, mode, adaptation]
