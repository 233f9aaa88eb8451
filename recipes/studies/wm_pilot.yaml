# Pilot of the world-model study (recipes/studies/wm_lift.yaml): which regimes leave the policy
# trained WITHOUT world modelling between 20% and 80% success on validation scenes, so that a
# difference between the arms can show at all. Validation scenes only (test_episodes: 0): nothing
# here is a reported figure. One training seed, at the study's own budget (a cell ~25 min of one core).
#   worldagen study recipes/studies/wm_pilot.yaml --jobs 2 --commit
study: wm_pilot
recipe: ../lift/quickstart.yaml  # the quickstart's settings ...
overrides:
  # ... at the study's budget: 400 steps of 64 windows (the quickstart then trained 1,000; 600 since issue 25)
  - train.steps=400
  - train.checkpoint_every=100
  - data.workers=1
regimes:
  lift_10: [data.episodes=10]
  lift_25: [data.episodes=25]
  lift_50: [data.episodes=50]
  stack_50: [env.name=robosuite/Stack, data.episodes=50, data.missed_grasps=0]
  can_50: [env.name=robosuite/PickPlaceCan, data.episodes=50, data.missed_grasps=0]
  lift_100: [data.episodes=100]
arms:
  nowm: [model.world_model=false]
seeds: [0]
validation_episodes: 30
test_episodes: 0
# not run (docs/results/wm_pilot/README.md): the pilot had chosen its regimes without them
dropped:
  can_50-nowm-s0: stopped at step 185 of 400 to give the cores to the merged test suite
  lift_100-nowm-s0: left out to leave the machine to the study (the quickstart regime covers 100 demonstrations)
