# The TTT figures of a quickstart policy, on test scenes: ttt.yaml's five shift families and the
# unshifted scene, 3 scene seeds each, 17 test episodes per scene seed (51 a family and side, paired by
# seed before and after). Variants: TTT never / always / auto (the shift detector decides), and explore
# then adapt against online adaptation while acting. Every variant reads the same figures before TTT.
#   worldagen ttt-ablations recipes/lift/ttt_quickstart.yaml eval.policy=POLICY_FOLDER out_dir=OUT
#   worldagen detect recipes/lift/ttt.yaml eval.policy=POLICY_FOLDER out_dir=OUT eval.split=test eval.episodes=17
base: ttt.yaml
eval:
  split: test
  episodes: 17
  videos: 0
ttt:
  ablations: [trigger, online]
  scenes:
    - {light: [0.3, 0.5]}
    - {table_color: [0.6, 0.9]}
    - {noise: [0.05, 0.1]}
    - {layout: [1.5, 2.0]}
    - {mass: [2.5, 4.0]}
    - {}  # unshifted: auto must not cost success here
