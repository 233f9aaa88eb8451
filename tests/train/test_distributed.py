"""The same recipe under torchrun: 2 CPU processes over gloo, with DDP and with FSDP."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from worldagen_rl.recipe import load_recipe
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.train.checkpoint import load_checkpoint
from worldagen_rl.train.pretrain import pretrain

from test_pretrain import TINY


def _torchrun(run, store, *extra, program=("-m", "worldagen_rl", "pretrain"), timeout=800):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *program,
           f"out_dir={run}", f"data.store={store}", *TINY, "train.steps=3", "logger.backend=", *extra]
    # its own session: a run that hangs is killed with its workers, not left behind
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"torchrun did not finish in {timeout} s (a rank waiting for the other?)")
    assert proc.returncode == 0, stderr[-3000:]
    return [json.loads(line) for line in (run / "losses.jsonl").read_text().splitlines()]


def _weights(run, step):
    return load_file(str(run / "checkpoints" / f"step-{step:06d}" / "model.safetensors"))


def _back_to_step_2(run, to):
    """A copy of ``run`` as if it had been killed after its step-2 checkpoint."""
    shutil.copytree(run, to)
    shutil.rmtree(to / "checkpoints" / "step-000003")
    (to / "checkpoints" / "last").write_text("step-000002")
    return to


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_torchrun_two_cpu_processes(tmp_path, synthetic_store):
    losses = _torchrun(tmp_path / "run", synthetic_store, "train.checkpoint_every=3")
    ckpt = latest_checkpoint(tmp_path / "run")
    assert ckpt.name == "step-000003"
    assert [r["step"] for r in losses] == [1, 2, 3], "only rank 0 logs"
    assert load_file(str(ckpt / "model.safetensors"))


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_fsdp_trains_like_ddp_and_its_checkpoints_resume(tmp_path, synthetic_store):
    ddp = _torchrun(tmp_path / "ddp", synthetic_store, "train.checkpoint_every=1")
    fsdp = _torchrun(tmp_path / "fsdp", synthetic_store, "train.checkpoint_every=1", "train.distributed=fsdp")
    # the same batches on each rank and the same averaged gradients: the same run, to float rounding
    for a, b in zip(ddp, fsdp, strict=True):
        assert a["step"] == b["step"] and a["loss_arm"] == pytest.approx(b["loss_arm"], rel=1e-4)
    ddp_w, fsdp_w = _weights(tmp_path / "ddp", 3), _weights(tmp_path / "fsdp", 3)
    assert list(ddp_w) == list(fsdp_w), "an FSDP checkpoint holds the same (whole, unprefixed) state dict"
    assert all(torch.allclose(ddp_w[k], fsdp_w[k], atol=1e-5) for k in ddp_w)

    # killed after step 2 and resumed under FSDP: rank 0 meets step 3 with the same weights and batch
    resumed = _torchrun(_back_to_step_2(tmp_path / "fsdp", tmp_path / "fsdp_resumed"), synthetic_store,
                        "train.checkpoint_every=1", "train.distributed=fsdp", "train.resume=true")
    assert [r["step"] for r in resumed] == [1, 2, 3]
    assert resumed[2]["loss_arm"] == pytest.approx(fsdp[2]["loss_arm"], rel=1e-6)
    moments = load_checkpoint(tmp_path / "fsdp_resumed" / "checkpoints" / "step-000003")["optimizer"]["state"]
    assert {float(s["step"]) for s in moments.values()} == {3.0}, "the AdamW moments came back from step 2"

    # and the FSDP checkpoint resumes in one process (the optimiser state keyed back by index)
    single = _back_to_step_2(tmp_path / "fsdp", tmp_path / "single")
    cfg = load_recipe(None, [f"out_dir={single}", f"data.store={synthetic_store}", *TINY, "train.steps=3",
                             "logger.backend=", "train.resume=true"])
    pretrain(cfg, progress=False)
    records = [json.loads(line) for line in (single / "losses.jsonl").read_text().splitlines()]
    assert records[2]["loss_arm"] == pytest.approx(fsdp[2]["loss_arm"], rel=1e-6)
    moments = load_checkpoint(single / "checkpoints" / "step-000003")["optimizer"]["state"]
    assert {float(s["step"]) for s in moments.values()} == {3.0}


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_nan_on_one_rank_is_skipped_by_both(tmp_path, synthetic_store):
    # rank 1's second loss is NaN: before the ranks agreed, rank 0 stepped (and waited in the
    # all-reduce) while rank 1 skipped alone
    helper = Path(__file__).with_name("_ddp_nan.py")
    _torchrun(tmp_path / "run", synthetic_store, "train.checkpoint_every=3", program=(str(helper), "1", "2"),
              timeout=240)
    ranks = [json.loads((tmp_path / "run" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["said"] == ["step 1: non-finite a loss on another rank; step skipped (1/5)"]
    assert ranks[1]["said"] == ["step 1: non-finite loss_arm; step skipped (1/5)"]
    assert ranks[0]["steps"] == ranks[1]["steps"] == [3]
    assert ranks[0]["weights"] == ranks[1]["weights"], "the replicas drifted apart"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_resumed_two_process_run_matches_the_uninterrupted_one(tmp_path, synthetic_store):
    full = _torchrun(tmp_path / "full", synthetic_store, "train.steps=4", "train.checkpoint_every=2")
    back = tmp_path / "resumed"
    shutil.copytree(tmp_path / "full", back)
    for name in ("step-000003", "step-000004"):
        shutil.rmtree(back / "checkpoints" / name, ignore_errors=True)
    (back / "checkpoints" / "last").write_text("step-000002")
    resumed = _torchrun(back, synthetic_store, "train.steps=4", "train.checkpoint_every=2", "train.resume=true")
    assert [r["step"] for r in resumed] == [1, 2, 3, 4]
    # step 4's loss on rank 0 reads weights that rank 1's step-3 batch moved: rank 1 must draw the same batch
    for a, b in zip(full[2:], resumed[2:], strict=True):
        assert a["loss_arm"] == pytest.approx(b["loss_arm"], rel=1e-6), a["step"]
        assert a["loss_obs"] == pytest.approx(b["loss_obs"], rel=1e-6), a["step"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_under_ddp_rank_0_evaluates_while_the_other_waits(tmp_path, synthetic_store):
    from worldagen_rl.acting.run_folder import best_checkpoint

    run = tmp_path / "run"
    _torchrun(run, synthetic_store, "train.checkpoint_every=3", "train.eval_every=2", "train.eval_episodes=1",
              "env.horizon=21", "logger.backend=csv")
    assert best_checkpoint(run).name == "step-000002"
    assert json.loads((run / "checkpoints" / "step-000002" / "eval.json").read_text())["episodes"] == 1
    rows = (run / "logs" / "pretrain" / "scalars" / "eval" / "success.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["2"], "rank 0 alone evaluates and logs"
