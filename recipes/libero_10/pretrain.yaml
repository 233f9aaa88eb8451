# The paper's LIBERO-10 setting (n=1, m=3, 3 units, paper preset). Needs a GPU and the LIBERO data:
#   worldagen convert /path/to/libero_10 data/libero_10 --format libero --image-size 128
# and, for evaluation, the separate LIBERO environment (docs/libero.md).
run_name: libero_10
env:
  name: libero/libero_10
  size: 128
data:
  store: data/libero_10
  batch_size: 32
model:
  preset: paper
  n: 1
  m: 3
  units: 3
  text_encoder: clip
optim:
  lr: 0.0001
  warmup_steps: 1000
train:
  steps: 100000
  device: cuda
  bf16: true
  checkpoint_every: 5000
