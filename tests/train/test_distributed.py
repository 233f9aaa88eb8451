"""The same recipe under torchrun: 2 CPU processes with DDP over gloo."""

import json
import os
import subprocess
import sys

import pytest
from safetensors.torch import load_file

from worldagen_rl.train.checkpoint import latest_checkpoint

from test_pretrain import TINY


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_torchrun_two_cpu_processes(tmp_path, synthetic_store):
    store = synthetic_store
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "worldagen_rl",
           "pretrain", f"out_dir={tmp_path}/run", f"data.store={store}", *TINY, "train.steps=3",
           "train.checkpoint_every=3", "logger.backend="]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = latest_checkpoint(tmp_path / "run")
    assert ckpt.name == "step-000003"
    losses = [json.loads(line) for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in losses] == [1, 2, 3], "only rank 0 logs"
    assert load_file(str(ckpt / "model.safetensors"))
