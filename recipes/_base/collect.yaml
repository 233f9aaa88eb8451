# Scripted-expert demonstrations: what every robosuite and gym task's collect.yaml shares.
# A task's collect.yaml takes it as its base and adds its run_name and env.name (and what else differs).
env:
  size: 64  # image height and width, in pixels
data:
  episodes: 200  # demonstrations to collect
  workers: 2  # collecting processes
  seed: 0  # the first demonstration's env seed (evaluation seeds never overlap them)
  action_noise: 0.1  # std of the noise added to the expert's actions
  stop_after_success: 8  # steps kept after the task is solved
