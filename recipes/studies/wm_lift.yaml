# Where world modelling helps the policy (issue 22): the policy trained with and without the world-model
# head (model.world_model), the same stores and scenes for both arms, 3 training seeds, on Lift at the
# quickstart's settings. Regimes chosen from the pilot (recipes/studies/wm_pilot.yaml, validation scenes
# only): those where the arm without world modelling is between 20% and 80%, plus the quickstart itself
# as the ceiling case. Reported figures are the test scenes' (eval.split=test, seeds 500000+).
#   worldagen study recipes/studies/wm_lift.yaml --jobs 2 --commit     (runs, resumes, commits each cell)
#   worldagen study recipes/studies/wm_lift.yaml --report              (the tables and plot from the cell files)
study: wm_lift
recipe: ../lift/quickstart.yaml  # the quickstart's settings ...
overrides:
  # ... at the study's budget: a cell of ~25 min of one core (400 steps of 64 windows)
  - train.steps=400
  - train.checkpoint_every=100
  - data.workers=1
regimes:  # chosen from the pilot's figures: docs/results/recipe_notes.md
  lift_10: [data.episodes=10]  # 10 Lift demonstrations
  lift_25: [data.episodes=25]  # 25 Lift demonstrations
  # the quickstart as shipped when the study ran (100 demos, 1,000 steps; 600 since issue 25): the ceiling case
  quickstart: [data.episodes=100, train.steps=1000, train.checkpoint_every=250]
arms:
  wm: [model.world_model=true]
  nowm: [model.world_model=false]
seeds: [0, 1, 2]
validation_episodes: 30
test_episodes: 50
