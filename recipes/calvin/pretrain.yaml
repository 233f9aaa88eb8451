# The paper's CALVIN ABC->D setting (n=1, m=5, 3 units: window 16, paper preset). Needs a GPU and
# the CALVIN data: worldagen convert /path/to/task_ABC_D/training data/calvin_abc --format calvin --image-size 128
# (CALVIN's simulator is not wrapped here: pretraining reads the store; no eval or ttt recipe ships;
# evaluate in CALVIN's own harness, see docs/calvin.md)
run_name: calvin
env:
  name: calvin/D
  size: 128
data:
  store: data/calvin_abc
  batch_size: 32
model:
  preset: paper
  n: 1
  m: 5
  units: 3
  text_encoder: clip
optim:
  lr: 0.0001
  warmup_steps: 1000
train:
  steps: 300000
  device: cuda
  bf16: true
  checkpoint_every: 10000
