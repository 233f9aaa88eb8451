# The LIBERO-Object quickstart as committed cells (issue 34): benchmarks/libero_quickstart.py runs it.
# Written and committed before any cell ran; what is reported and how is fixed here.
study: libero_quickstart  # stores and checkpoints under runs/libero_quickstart/ (out of git)
recipe: recipes/libero_object/quickstart.yaml  # 20 demos per task, 3000 steps, minilm, n=1 m=3, 64 px
overrides:
  - data.workers=1  # one core per cell
  - eval.workers=1
  - logger.backend=
  # success only: the world step (the world-model error of each unit) doubled the policy's cost per unit in the
  # first end-to-end evaluation (the backbone ran 98 times for 2 episodes of 60 steps); decided before any
  # evaluation cell ran
  - eval.world_step=false
# Amended 2026-12-22, before any cell had finished (the first collection cell was stopped at 3 of 20
# demonstrations and its store deleted): the recipe now draws LIBERO's visual meshes clustered
# (env.mesh_cells: 32 in recipes/libero_object/collect.yaml, so in every cell's env group): on the second host
# a 64 px agentview frame took 121 -> 27 ms, mean pixel change 1.8 / 255, states and object poses bit-identical
# (tests/envs/test_libero_render.py). Collection had run at 2.0 steps/s, 80 s per demonstration, which put the
# 10 collection cells alone at 4.4 h. Nothing else changed; the decision rule below stands as committed.
seeds: [0, 1, 2]  # training seeds
validation_episodes: 5  # per task: seeded placements (eval.validation_seed + 1000 i + k), never an official state
# the named subset of every task's official initial states that the test cells play (all 50 cost ~5 h per seed
# at the measured rate: docs/libero.md)
test_init_states: [0, 10, 20, 30, 40]
# Decision rule (issue 34's bar, fixed before the runs): the quickstart passes where pooled validation success
# over the 3 seeds (150 episodes) is at least 30%; the reported figure is pooled test success (150 episodes on
# the named official states) with its Wilson 95% interval, beside the field's ~98% on LIBERO-Object. Below 30%,
# the cells' per-task figures and the training losses say where it stands; no setting is changed on test figures.
pretrain_chunk: 1000  # training steps per pretrain cell (each resumes the run from its last checkpoint)
curve_seeds: [0]  # seeds whose earlier checkpoints (1000, 2000) are evaluated on validation: the learning curve
