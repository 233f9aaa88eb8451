# What a LIBERO suite's quickstart.yaml sets over its eval.yaml: fewer evaluation episodes, so that the whole
# quickstart (collect, pretrain, evaluate) stays a few hours on a 2-core CPU machine.
eval:
  episodes: 10  # per task: 100 validation placements
