# The paper's TTT ablations on one shift family (dynamics: the cube 3x heavier), 3 seeds each:
# LoRA rank 16..256, TTT data 6..340 windows, LoRA vs full fine-tuning. World-model loss only
# (ttt.evaluate: false): the held-out loss_obs before and after, on the same held-out episodes for every variant.
# worldagen ttt-ablations recipes/lift/ttt_ablations.yaml eval.checkpoint=RUN [key=value ...]
# ttt.ablations=[rank,mode] runs some of the groups (rank, samples, mode, explore); 'ttt.scenes=[{light: 0.4}]' another family.
base: ttt.yaml
ttt:
  explore: random  # the paper's exploration
  steps: 1  # the paper's ablations are of its one step over every window
  val_fraction: 0.0
  windows: 6  # the paper's 36 windows a scene (6 explorations x 6), what the samples group varies
  evaluate: false
  scenes:
    - {mass: 3.0}
