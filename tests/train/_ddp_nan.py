"""``worldagen pretrain ARGS...`` under torchrun, with the loss of one rank's call ``CALL`` made NaN.

Not a test module: ``tests/train/test_distributed.py`` starts it as
``python -m torch.distributed.run --nproc_per_node=2 _ddp_nan.py RANK CALL ARGS...``.
Each rank writes ``<out_dir>/rank<r>.json``: what it printed (the steps it
skipped), its optimiser steps, and its final weights (one sum per parameter).
"""

import json
import os
import sys
from pathlib import Path

import torch


def main() -> None:
    nan_rank, nan_call, args = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]
    rank = int(os.environ.get("RANK", "0"))
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.train import pretrain as pretrain_module

    real_forward = WorldAgenLoss.forward
    calls = [0]

    def poisoned(self, td):
        out = real_forward(self, td)
        if out["loss_arm"].device.type == "meta":  # pretraining's FLOP count (train/throughput.py), not a step
            return out
        calls[0] += 1
        if rank == nan_rank and calls[0] == nan_call:
            out["loss_arm"] = out["loss_arm"] * float("nan")
        return out

    WorldAgenLoss.forward = poisoned
    said = []
    real_write = pretrain_module.tqdm.write
    pretrain_module.tqdm.write = lambda text, *a, **k: (said.append(text), real_write(text, *a, **k))
    optimizers = []
    real_step = torch.optim.AdamW.step

    def step(self, *a, **k):
        if self not in optimizers:
            optimizers.append(self)
        return real_step(self, *a, **k)

    torch.optim.AdamW.step = step
    cfg = load_recipe(None, args)
    pretrain_module.pretrain(cfg, progress=False)
    (opt,) = optimizers
    params = [p for group in opt.param_groups for p in group["params"]]
    steps = sorted({int(opt.state[p]["step"]) for p in params if p in opt.state})
    weights = [float(p.detach().double().sum()) for p in params]
    (Path(cfg.out_dir) / f"rank{rank}.json").write_text(json.dumps({"said": said, "steps": steps, "weights": weights}))


if __name__ == "__main__":
    main()
