# The quickstart (`worldagen quickstart` with no recipe runs this file): collect 100 scripted-expert
# demonstrations of robosuite/Lift, pretrain the tiny WorldAgen for 600 steps of 64 windows and
# evaluate it on 50 scenes never used for demonstrations. Lift, the tiny preset, the two 64 px cameras
# and the batch come from pretrain.yaml (and its base, collect.yaml); this file holds what the
# quickstart sets over them.
#   worldagen quickstart [recipes/lift/quickstart.yaml] [key=value ...]
#
# How the settings were chosen (Lift, 100 demos, 1,000 steps, 50 unseen seeds, episode k on seed
# 100000 + k): 16 resampler tokens per camera instead of the tiny preset's 4 took success from 46% to
# 66-76%; 32 tokens and 2,000 steps were worse (46% each). The conv stem's 3x3 kernels (stride 2,
# overlapping neighbours) instead of disjoint 2x2 patches took training seed 0 from 76% to 94% (4x4 also
# 94%), seeds 1 and 2 gave 50% and 62% (seed 1 with 2x2: 66%); the fresh quickstart (seed 0, its own
# demos) gave 100%. Re-planning every step with temporal ensembling was no better than open loop, so
# acting stays open loop (cached). Every failure was a missed grasp never retried (the expert never
# missed): half the demonstrations showing a miss and its recovery took seeds 0/1/2 from 94/50/62% to
# 74/86/94% (pooled 68.7% [60.9, 75.5] -> 84.7% [78.0, 89.6]; docs/results/wm_ablation_lift); the fresh
# quickstart with it (seed 0, its own demos) gave 70%: chosen for the spread over seeds, not for seed 0.
# 150 such demos (96/70/90%) and re-planning every step (80/86/94%) left the pooled figure where it was.
# The context's past actions from the executed actions instead of the labels (data.context_actions,
# "executed" by default since) took seeds 0/1/2 on one 150-demo store from 100/94/82% to 100/100/96%.
# The quickstart as shipped then gave 88/98/98% over training seeds 0/1/2, 94/94/100% without world
# modelling. Those are the scenes the settings were chosen on; on 50 test scenes never used to choose
# anything (seeds 500000+, docs/results/wm_lift) it gave 98/96/100% = 147/150 (146/150 without).
# 600 steps instead of 1,000 (issue 25: the whole quickstart in at most 25 minutes on an idle 2-core machine):
# 600 fit it on both hosts measured (1.2 and 1.4 s a step), 800 would not on the slower one. Training seeds
# 0/1/2 at 600 steps gave 45/50, 50/50 and 50/50 on the validation scenes (145/150; the rule, fixed before
# seeds 1 and 2 ran: keep 600 if the pooled figure is at least 90%). Test figures: docs/results/quickstart_steps.
base: pretrain.yaml
data:
  random_start: true  # each window's unit grid starts at a random step below m: any demo step can start a unit
  missed_grasps: 0.5  # half the demos miss the grasp once and recover, so the policy learns to retry
model:
  resampler_tokens: 16  # tokens per camera (the tiny preset has 4): enough to place the cube and gripper
  encoder_kernel: 3  # 3x3 conv-stem kernels at stride 2 (overlapping), not disjoint 2x2 patches
train:
  steps: 600  # 19.5 minutes end to end on the idle machine; with pretrain.yaml's 1,000, 32 on the slower host
logger:
  backend: csv  # the schema's default, named so the quickstart's logs stay plain files if it changes
