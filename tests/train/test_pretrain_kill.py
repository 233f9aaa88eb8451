"""SIGKILL of ``worldagen pretrain`` at several points, then the same command with ``train.resume=true``.

Each kill happens inside a real CLI process (``_pretrain_kill.py`` patches the
toolkit so that the process kills itself at the chosen point). After the kill,
every complete checkpoint must load and hold exactly the uninterrupted run's
weights of that step; the resumed run must end with the uninterrupted run's
losses and weights, bit for bit, and leave nothing temporary behind.
"""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from worldagen_rl.cli import main
from worldagen_rl.recipe import load_recipe
from worldagen_rl.io import load_model_state
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.train.checkpoint import load_checkpoint
from worldagen_rl.train.pretrain import pretrain, read_records

HERE = Path(__file__).parent
ROOT = HERE.parents[1]

STEPS, EVERY = 6, 3
ARGS = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "optim.warmup_steps=2", "train.log_every=1",
    "train.threads=1", "logger.backend=", f"train.steps={STEPS}", f"train.checkpoint_every={EVERY}",
]

#: kill point -> (step it names, checkpoints complete after the kill, what a resume starts from)
KILL_POINTS = {
    "after_optim_step-2": ("after_optim_step", 2, [], 0),  # before the first checkpoint
    "after_optim_step-4": ("after_optim_step", 4, [3], 3),  # between checkpoints
    "after_checkpoint-3": ("after_checkpoint", 3, [3], 3),
    "mid_checkpoint-6": ("mid_checkpoint", 6, [3], 3),  # the final checkpoint half written
    "before_pointer-6": ("before_pointer", 6, [3, 6], 3),  # step 6 in place, ``last`` still at 3
}


@pytest.fixture(scope="module")
def store(tmp_path_factory, store_factory):
    return store_factory(tmp_path_factory.mktemp("kill") / "demos")


@pytest.fixture(scope="module")
def reference(store, tmp_path_factory):
    """The uninterrupted run: its losses and the weights of each checkpoint."""
    run = tmp_path_factory.mktemp("reference") / "run"
    assert main(["pretrain", f"out_dir={run}", f"data.store={store}", *ARGS]) == 0
    weights = {int(p.name.split("-")[1]): load_model_state(p) for p in (run / "checkpoints").glob("step-*")}
    assert sorted(weights) == [3, 6]
    return read_records(run / "losses.jsonl"), weights


def _kill(point, step, run, store):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(HERE / "_pretrain_kill.py"), point, str(step), f"out_dir={run}", f"data.store={store}",
         *ARGS],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]


def _assert_same_weights(got, want, what):
    # bit-identical in practice; the tolerance only allows for CPU kernels that pick their
    # vector paths by memory alignment, which can differ between two processes
    assert list(got) == list(want), what
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-9, msg=f"{what}: {key}")


@pytest.mark.parametrize("name", list(KILL_POINTS))
@pytest.mark.timeout(600)
def test_sigkill_then_resume_matches_the_uninterrupted_run(name, store, reference, tmp_path):
    point, step, complete, resume_from = KILL_POINTS[name]
    want_records, want_weights = reference
    run = tmp_path / "run"
    _kill(point, step, run, store)

    # what the kill left: every complete checkpoint loads and is the uninterrupted run's
    found = sorted(int(p.name.split("-")[1]) for p in (run / "checkpoints").glob("step-*")) if complete else []
    assert found == complete
    for s in complete:
        ckpt = run / "checkpoints" / f"step-{s:06d}"
        assert load_checkpoint(ckpt)["step"] == s
        _assert_same_weights(load_model_state(ckpt), want_weights[s], f"step {s} after the kill")
    last = latest_checkpoint(run)
    assert (last.name if last else None) == (f"step-{resume_from:06d}" if resume_from else None)
    if point == "mid_checkpoint":
        assert (run / "checkpoints" / f".step-{step:06d}.tmp" / "model.safetensors").is_file()

    # the same command again, resuming
    assert main(["pretrain", f"out_dir={run}", f"data.store={store}", *ARGS, "train.resume=true"]) == 0
    got = read_records(run / "losses.jsonl")
    assert [r["step"] for r in got] == list(range(1, STEPS + 1))
    for a, b in zip(want_records, got):
        for key in ("loss_arm", "loss_gripper", "loss_obs", "lr"):
            assert b[key] == pytest.approx(a[key], rel=1e-6, abs=1e-9), (name, a["step"], key)
    assert latest_checkpoint(run).name == f"step-{STEPS:06d}"
    for s in (3, 6):
        _assert_same_weights(load_model_state(run / "checkpoints" / f"step-{s:06d}"), want_weights[s],
                             f"step {s} after the resume")
    leftovers = [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
    assert leftovers == []
    assert (run / "losses.png").is_file()


def test_a_log_line_torn_by_a_kill_is_logged_again(store, reference, tmp_path):
    want_records, _ = reference
    run = tmp_path / "run"
    pretrain(load_recipe(None, [f"out_dir={run}", f"data.store={store}", *ARGS]), stop_after=4, progress=False)
    # as if the process had died while appending step 5's record
    history = run / "losses.jsonl"
    history.write_text(history.read_text() + '{"step": 5, "loss_ar')
    assert main(["pretrain", f"out_dir={run}", f"data.store={store}", *ARGS, "train.resume=true"]) == 0
    got = read_records(history)
    assert [r["step"] for r in got] == list(range(1, STEPS + 1))
    assert [r["loss_arm"] for r in got] == [r["loss_arm"] for r in want_records]
    assert history.read_text().endswith("}\n")


def test_a_damaged_log_line_before_the_last_is_a_one_line_error(store, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["pretrain", f"out_dir={run}", f"data.store={store}", *ARGS, "train.steps=3"]) == 0
    history = run / "losses.jsonl"
    lines = history.read_text().splitlines()
    lines[1] = lines[1][:10]
    history.write_text("\n".join(lines) + "\n")
    before = history.read_bytes()
    assert main(["pretrain", f"out_dir={run}", f"data.store={store}", *ARGS, "train.resume=true"]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("worldagen: CheckpointError: ") and "losses.jsonl: line 2 is not a JSON record" in out[-1]
    assert history.read_bytes() == before, "nothing is overwritten"
