# The TTT figures of a quickstart policy, on test scenes: ttt.yaml's five shift families, 3 scene seeds
# each, 17 test episodes per scene seed (51 a family and side, paired by seed before and after).
# Variants: TTT never / always / auto (the shift detector decides), and explore then adapt against online
# adaptation while acting. Every variant reads the same figures before TTT (ttt_ablations/heldout/before);
# auto reads always's explored and adapted scenes where it fires (ttt_ablations/heldout/adapted).
#   worldagen ttt-ablations recipes/lift/ttt_quickstart.yaml eval.policy=POLICY_FOLDER out_dir=OUT
# The unshifted scenes, where auto must not cost success (never is the figure before):
#   worldagen ttt recipes/lift/ttt_quickstart.yaml eval.policy=POLICY_FOLDER 'ttt.scenes=[{}]' ttt.trigger=auto \
#     out_dir=OUT/ttt_ablations/unshifted ttt.heldout_dir=OUT/ttt_ablations/heldout
# Shift detection on the same test scenes:
#   worldagen detect recipes/lift/ttt.yaml eval.policy=POLICY_FOLDER out_dir=OUT eval.split=test eval.episodes=17
base: ttt.yaml
eval:
  split: test
  episodes: 17
  videos: 0
ttt:
  ablations: [trigger, online]
