# Pretraining one language-conditioned policy for a LIBERO suite's 10 tasks: what libero_object's and
# libero_spatial's pretrain.yaml share. The paper's LIBERO units (n=1, m=3, 3 units); the tiny preset and
# 64 px cameras, so that it trains on a CPU. A suite's pretrain.yaml takes
# [../_base/pretrain.yaml, collect.yaml, this file] (collect.yaml after the shared pretrain: its batch wins).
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
