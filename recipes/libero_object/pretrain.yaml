# One language-conditioned policy for all 10 LIBERO-Object tasks: the instruction says which object goes where.
# The paper's LIBERO units (n=1, m=3, 3 units); the tiny preset and 64 px cameras, so that it trains on a CPU.
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl pretrain recipes/libero_object/pretrain.yaml
base: [../_base/pretrain.yaml, collect.yaml]  # collect.yaml last: its batch (a multiple of the 10 tasks) wins
data:
  random_start: true  # every demo step can start a unit (the Lift quickstart's setting)
model:
  m: 3  # the paper's LIBERO action chunk
  resampler_tokens: 16  # tokens per camera: the Lift quickstart's
  encoder_kernel: 3
  # frozen all-MiniLM-L6-v2: an unseen instruction (LIBERO-PRO's language perturbation) gets its own embedding;
  # the learned encoder would map every unseen one to the same token
  text_encoder: minilm
train:
  steps: 3000
