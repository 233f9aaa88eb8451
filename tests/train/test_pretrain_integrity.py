"""Pretraining never overwrites a run, checks everything before it writes, and trusts no store blind.

Each test here failed before the change it guards (issue 32): a plain rerun
replaced a finished run, a refused resume rewrote ``recipe.json``, a store that
grew or rotted after a verified pass trained silently, the evaluation during
training left torch on other threads, MFU read above 100%, and a full disk,
a file-size limit or a symlink loop ended in a traceback.
"""

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from worldagen_rl.cli import main
from worldagen_rl.data.store import TrajectoryStore
from worldagen_rl.recipe import RecipeError, load_recipe
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.train.pretrain import DATA_JSON, pretrain

TINY = [
    "model.depth=1", "model.width=32", "model.heads=2", "model.kv_heads=2", "model.head_dim=16",
    "model.mlp_width=64", "env.size=32", "data.batch_size=4", "optim.warmup_steps=2", "train.log_every=1",
    "train.threads=1", "logger.backend=",
]
ROOT = Path(__file__).resolve().parents[2]


def _args(tmp_path, store, *extra):
    return [f"out_dir={tmp_path}/run", f"data.store={store}", *TINY, *extra]


def _cli(tmp_path, store, *extra):
    return main(["pretrain", *_args(tmp_path, store, *extra)])


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes (the lock file aside: it holds the last writer's pid)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def _one_line(capsys) -> str:
    out = capsys.readouterr().out.strip().splitlines()
    assert out, "nothing said"
    return out[-1]


# ---------------------------------------------------------------- 1. never overwrite a finished run


def test_a_plain_rerun_into_a_finished_run_is_refused_and_writes_nothing(tmp_path, synthetic_store, capsys):
    assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.checkpoint_every=1") == 0
    run = tmp_path / "run"
    before = _files(run)
    capsys.readouterr()
    assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.checkpoint_every=1") == 2
    line = _one_line(capsys)
    assert line == (f"worldagen: recipe: out_dir: {run} holds a run already (checkpoints up to step-000002), which a "
                    "new run would overwrite; set train.resume=true to go on with it, or give another out_dir")
    assert _files(run) == before, "the refused run changed the finished one"
    # going on with it is what train.resume=true is for
    assert _cli(tmp_path, synthetic_store, "train.steps=3", "train.checkpoint_every=1", "train.resume=true") == 0
    steps = [json.loads(line)["step"] for line in (run / "losses.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3] and latest_checkpoint(run).name == "step-000003"
    assert (run / "checkpoints" / "step-000001" / "model.safetensors").read_bytes() == \
        before["checkpoints/step-000001/model.safetensors"]


def test_a_run_killed_before_its_first_checkpoint_is_started_over(tmp_path, synthetic_store):
    cfg = load_recipe(None, _args(tmp_path, synthetic_store, "train.steps=3", "train.checkpoint_every=3"))
    pretrain(cfg, progress=False, stop_after=1)  # killed after step 1: no checkpoint, nothing finished
    assert latest_checkpoint(tmp_path / "run") is None
    pretrain(cfg, progress=False)
    steps = [json.loads(line)["step"] for line in (tmp_path / "run" / "losses.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


# ---------------------------------------------------------------- 2. every check before any write


@pytest.mark.parametrize("damage", ["width", "truncated"])
def test_a_refused_resume_leaves_the_run_folder_as_it_was(tmp_path, synthetic_store, capsys, damage):
    assert _cli(tmp_path, synthetic_store, "train.steps=1") == 0
    run = tmp_path / "run"
    extra = ["train.steps=2", "train.resume=true"]
    if damage == "width":
        extra += ["model.width=64", "model.head_dim=32"]
        expected = "model.safetensors: does not match the model"
    else:
        weights = latest_checkpoint(run) / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:1000])
        expected = "model.safetensors: unreadable safetensors file"
    before = _files(run)
    capsys.readouterr()
    assert _cli(tmp_path, synthetic_store, *extra) != 0
    assert expected in _one_line(capsys)
    assert _files(run) == before, "recipe.json (or another file) was rewritten by a resume that was refused"


# ---------------------------------------------------------------- 3. data changing under a run


def test_a_store_that_grew_since_the_run_started_is_refused_on_resume(tmp_path, store_factory, capsys):
    store = store_factory(tmp_path / "demos", episodes=2)
    assert _cli(tmp_path, store, "train.steps=1") == 0
    run = tmp_path / "run"
    assert json.loads((run / DATA_JSON).read_text())["stores"][0]["path"] == str(store)
    more = store_factory(tmp_path / "more", episodes=1, seed=5)
    with TrajectoryStore.open(store, writable=True) as writer:
        writer.add_episode(TrajectoryStore.open(more).episode(0).exclude("episode"), seed=7)
    before = _files(run)
    capsys.readouterr()
    assert _cli(tmp_path, store, "train.steps=2", "train.resume=true") == 2
    assert _one_line(capsys) == (
        f"worldagen: recipe: train.resume: {store}: 1 episode added since (2 then, 3 now), which moves the "
        f"normalisation statistics, since the run {run} started from it; put the store back as it was, or train a "
        "new run in another out_dir")
    assert _files(run) == before


def test_a_store_whose_statistics_were_edited_is_refused_on_resume(tmp_path, synthetic_store, capsys):
    assert _cli(tmp_path, synthetic_store, "train.steps=1") == 0
    meta = json.loads((synthetic_store / "meta.json").read_text())
    meta["stats"]["action"]["max"][0] += 1.0
    (synthetic_store / "meta.json").write_text(json.dumps(meta))
    assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.resume=true") == 2
    assert f"{synthetic_store}/meta.json: its statistics differ from those read then" in _one_line(capsys)


def _flip_keeping_mtime(file: Path, at: int = 8) -> None:
    """Bit rot: a byte changes, the modification time does not."""
    st = file.stat()
    raw = bytearray(file.read_bytes())
    raw[at] ^= 0x01
    file.write_bytes(bytes(raw))
    os.utime(file, ns=(st.st_atime_ns, st.st_mtime_ns))


def _state_file(store: Path, episode: int) -> Path:
    folder = store / "episodes" / f"ep_{episode:06d}"
    return folder / json.loads((folder / "episode.json").read_text())["files"]["observation/state"]["path"]


def test_bit_rot_after_a_verified_pass_is_caught_when_the_run_resumes(tmp_path, synthetic_store, capsys):
    assert _cli(tmp_path, synthetic_store, "train.steps=1") == 0  # the store passed its checksums, remembered
    file = _state_file(synthetic_store, 3)
    _flip_keeping_mtime(file)
    before = _files(tmp_path / "run")
    capsys.readouterr()
    assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.resume=true") == 2
    assert _one_line(capsys) == (f"worldagen: recipe: data.store: {file}: altered (crc32 mismatch; episode 3 of "
                                 f"{synthetic_store})")
    assert _files(tmp_path / "run") == before


def test_a_non_finite_value_written_into_the_store_during_training_is_refused(tmp_path, synthetic_store,
                                                                               monkeypatch):
    from worldagen_rl.train import factory

    real = factory.build_training

    def then_corrupted(cfg):  # after the run's checksums: NaN written into every stored state, in place
        parts = real(cfg)
        for episode in range(6):
            file = _state_file(synthetic_store, episode)
            states = torch.from_file(str(file), shared=True, size=file.stat().st_size // 4, dtype=torch.float32)
            states.fill_(float("nan"))
        return parts

    monkeypatch.setattr(factory, "build_training", then_corrupted)
    cfg = load_recipe(None, _args(tmp_path, synthetic_store, "train.steps=2"))
    with pytest.raises(RecipeError, match=rf"^recipe: data.store: {synthetic_store}/episodes/ep_\d+/observation/"
                                          rf"state.memmap: a non-finite observation/state at step \d+ \(episode \d+ "
                                          rf"of {synthetic_store}\); refused, not trained on$"):
        pretrain(cfg, progress=False)
    assert latest_checkpoint(tmp_path / "run") is None
    assert (tmp_path / "run" / "losses.jsonl").read_text() == ""


def test_a_run_from_before_data_json_resumes_with_a_notice(tmp_path, synthetic_store):
    assert _cli(tmp_path, synthetic_store, "train.steps=1") == 0
    (tmp_path / "run" / DATA_JSON).unlink()  # as a run folder written before runs kept it
    with pytest.warns(UserWarning, match=r"data.json: missing \(a run from before runs recorded their data\)"):
        assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.resume=true") == 0
    assert (tmp_path / "run" / DATA_JSON).is_file(), "recorded on this resume, for the next one"


# ---------------------------------------------------------------- 4. MFU


def test_mfu_is_never_above_100_percent(tmp_path, synthetic_store):
    # a peak far below what the run computes: the measured MFU would read many thousand percent
    cfg = load_recipe(None, _args(tmp_path, synthetic_store, "train.steps=2", "train.peak_flops=1000",
                                  "logger.backend=csv"))
    summary = pretrain(cfg, progress=False)
    assert 0 < summary["mfu"] <= 1.0
    logged = (tmp_path / "run" / "logs" / "pretrain" / "scalars" / "train" / "mfu.csv").read_text().splitlines()
    # the first reading raises the peak to the run's own rate; none reads above it
    assert max(float(line.split(",")[1]) for line in logged) == 1.0


def test_the_cpu_peak_is_measured_on_the_threads_training_runs_on(tmp_path, synthetic_store, monkeypatch):
    from worldagen_rl.train import throughput

    probed = []
    real = throughput._matmul_peak

    def spy(dtype, size, seconds, trials, threads):
        probed.append((dtype, threads, torch.get_num_threads()))
        return real(dtype, size, 0.01, trials, threads)

    monkeypatch.setattr(throughput, "_matmul_peak", spy)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        throughput.cpu_matmul_peak()  # an earlier probe in the process, on other threads
        pretrain(load_recipe(None, _args(tmp_path, synthetic_store, "train.steps=1")), progress=False)
    finally:
        torch.set_num_threads(threads)
    assert probed[-1] == (torch.float32, 1, 1), "the peak of train.threads=1 must be measured on one thread"


# ---------------------------------------------------------------- 5. evaluation leaves the training as it was


def test_evaluation_during_training_leaves_torch_on_the_training_threads(tmp_path, synthetic_store, monkeypatch):
    from worldagen_rl.objectives import WorldAgenLoss
    from worldagen_rl.train import evaluate

    def closes_an_env(cfg, parts, episodes):  # as TorchRL's BatchedEnvBase.close does: hands threads back
        torch.set_num_threads(torch.get_num_threads() + 1)
        return {"success": 0.0, "success_low": 0.0, "success_high": 1.0, "episodes": episodes,
                "episode_length": 1.0, "tasks": []}

    seen = []
    real_forward = WorldAgenLoss.forward

    def forward(self, td):
        seen.append(torch.get_num_threads())
        return real_forward(self, td)

    monkeypatch.setattr(evaluate, "evaluate_during_training", closes_an_env)
    monkeypatch.setattr(WorldAgenLoss, "forward", forward)
    threads = torch.get_num_threads()
    try:
        pretrain(load_recipe(None, _args(tmp_path, synthetic_store, "train.steps=4", "train.eval_every=1")),
                 progress=False)
    finally:
        torch.set_num_threads(threads)
    # the FLOP count's forward on the meta device, then the four steps
    assert len(seen) >= 4 and set(seen) == {1}, f"training steps ran on {seen} threads after evaluations"


# ---------------------------------------------------------------- 6. one line where a traceback was


def test_a_full_disk_while_writing_a_checkpoint_is_one_line_and_keeps_the_last(tmp_path, synthetic_store, capsys,
                                                                               monkeypatch):
    from worldagen_rl.train import checkpoint

    assert _cli(tmp_path, synthetic_store, "train.steps=2", "train.checkpoint_every=1") == 0
    run = tmp_path / "run"
    kept = _files(run / "checkpoints" / "step-000002")
    class Full:  # a file on a full disk: it opens, and its write fails
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def full_for_weights(path, *args, **kwargs):
        return Full() if Path(path).name == "model.safetensors" else open(path, *args, **kwargs)

    monkeypatch.setattr(checkpoint, "open", full_for_weights, raising=False)
    capsys.readouterr()
    assert _cli(tmp_path, synthetic_store, "train.steps=4", "train.checkpoint_every=1", "train.resume=true") == 2
    line = _one_line(capsys)
    assert line == (f"worldagen: {run}/checkpoints/.step-000003.tmp/model.safetensors: cannot be written (No space "
                    "left on device); the checkpoint of step 3 is not kept, the last is step-000002")
    assert latest_checkpoint(run).name == "step-000002"
    assert _files(run / "checkpoints" / "step-000002") == kept
    assert [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")] == []


def test_a_file_size_limit_while_writing_a_checkpoint_is_one_line(tmp_path, synthetic_store):
    # model.safetensors is ~1.5 MB, every other file of the run far below the limit
    script = textwrap.dedent(f"""
        import resource, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)  # as a host program may leave it: the write would kill us
        resource.setrlimit(resource.RLIMIT_FSIZE, (512 * 1024, resource.RLIM_INFINITY))
        from worldagen_rl.cli import main
        sys.exit(main(["pretrain", *{_args(tmp_path, synthetic_store, "train.steps=2")!r}]))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}, cwd=ROOT)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert done.stdout.strip().splitlines()[-1] == (
        f"worldagen: {tmp_path}/run/checkpoints/.step-000002.tmp/model.safetensors: cannot be written (File too "
        "large); the checkpoint of step 2 is not kept, the run has none")
    assert (tmp_path / "run" / "recipe.json").is_file() and latest_checkpoint(tmp_path / "run") is None


@pytest.mark.parametrize("verb, key", [("pretrain", "out_dir"), ("collect", "data.store")])
def test_a_symlink_loop_in_a_path_it_writes_is_one_line(tmp_path, synthetic_store, capsys, verb, key):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    args = {"out_dir": f"out_dir={tmp_path}/run", "data.store": f"data.store={synthetic_store}"}
    args[key] = f"{key}={loop}/inner"
    assert main([verb, *args.values(), *TINY, "train.steps=1"]) == 2
    assert _one_line(capsys) == f"worldagen: <overrides>: {key}: {loop}/inner: {loop} is a symbolic link loop, " \
                                "expected a folder"
