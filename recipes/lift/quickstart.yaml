# The quickstart (`worldagen quickstart` with no recipe runs this file): collect 100 scripted-expert
# demonstrations of robosuite/Lift, pretrain the tiny WorldAgen for 600 steps of 64 windows and
# evaluate it on 50 scenes never used for demonstrations. Lift, the tiny preset, the two 64 px cameras
# and the batch come from pretrain.yaml (and its bases); this file holds what the quickstart sets over them.
#   worldagen quickstart [recipes/lift/quickstart.yaml] [key=value ...]
# How each value was chosen, with the figures: docs/results/recipe_notes.md; the quickstart's figures:
# docs/results/quickstart.md.
base: pretrain.yaml
data:
  random_start: true  # each window's unit grid starts at a random step below m: any demo step can start a unit
  missed_grasps: 0.5  # half the demos miss the grasp once and recover, so the policy learns to retry
model:
  resampler_tokens: 16  # tokens per camera (the tiny preset has 4): enough to place the cube and gripper
  encoder_kernel: 3  # 3x3 conv-stem kernels at stride 2 (overlapping), not disjoint 2x2 patches
train:
  steps: 600  # training steps: the whole quickstart within 25 minutes on an idle 2-core machine (issue 25)
logger:
  backend: csv  # the schema's default, named so the quickstart's logs stay plain files if it changes
