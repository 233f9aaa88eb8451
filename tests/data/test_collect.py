"""collect_demos on a tiny env: round trip, labels, faults, resume after SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from _toy_env import INSTRUCTION, ToyReachEnv, make_toy_env
from worldagen_rl.data.collect import collect_demos
from worldagen_rl.data.store import StoreError, TrajectoryStore
from worldagen_rl.keys import IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY

HERE = Path(__file__).parent
ROOT = HERE.parent.parent
NOISE = 0.1
AFTER = 3  # stop_after_success used throughout


def collect(path, n, **kwargs):
    env_kwargs = {"terminate_on_success": False, **kwargs.pop("env_kwargs", {})}
    kwargs.setdefault("stop_after_success", AFTER)
    kwargs.setdefault("action_noise", NOISE)
    return collect_demos(
        "toy/Reach", path, n, env_factory=make_toy_env, size=8, max_steps=40,
        env_kwargs=env_kwargs, progress=False, **kwargs,
    )


def replay(seed: int, **env_kwargs):
    """The episode of ``seed`` rolled out by hand: what the store must hold."""
    env = ToyReachEnv(size=8, terminate_on_success=False, **env_kwargs)
    env.set_seed(seed)
    td = env.reset()
    noise = torch.Generator().manual_seed(seed)
    rows, success_at = [], None
    for t in range(40):
        clean = td["expert", "action"].clone()
        td["action"] = (clean + NOISE * torch.randn(7, generator=noise)).clamp(-1, 1)
        td = env.step(td)
        rows.append({IMAGE_KEY: td[IMAGE_KEY], WRIST_IMAGE_KEY: td[WRIST_IMAGE_KEY], STATE_KEY: td[STATE_KEY],
                     "action": clean, "executed_action": td["action"].clone(),
                     "success": td["next", "success"], "reward": td["next", "reward"]})
        if td["next", "success"].item() and success_at is None:
            success_at = t
        if success_at is not None and t - success_at >= AFTER:
            break
        td = td["next"].clone()
    return {k: torch.stack([r[k] for r in rows]) for k in rows[0]}, success_at


def assert_same_episodes(a: TrajectoryStore, b: TrajectoryStore):
    assert sorted(a.seeds) == sorted(b.seeds)
    for i, seed in enumerate(a.seeds):
        ea, eb = a.episode(i), b.episode(b.seeds.index(seed))
        for key in ea.exclude("episode", "language_instruction").keys(True, True):
            assert torch.equal(ea.get(key), eb.get(key)), (seed, key)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "store"
    collect(path, 6)
    return TrajectoryStore.open(path)


def test_round_trip_matches_a_hand_replay(tmp_path):
    report = collect(tmp_path / "s", 2)
    assert report.episodes_in_store == 2 and report.kept == 2 and report.finished
    store = TrajectoryStore.open(tmp_path / "s", verify="checksum")
    assert store.seeds == [0, 1]
    assert store.num_steps == sum(store.episode_lengths) == report.steps
    for i, seed in enumerate(store.seeds):
        want, success_at = replay(seed)
        ep = store.episode(i)
        T = ep.shape[0]
        assert T == success_at + AFTER + 1  # stops AFTER steps after the first success
        for key, value in want.items():
            assert torch.equal(ep.get(key), value), key  # bit-identical, action = clean label, executed = noisy
        assert not torch.equal(ep["executed_action"], ep["action"])
        assert ep["step_count"].squeeze(-1).tolist() == list(range(T))
        assert ep["episode"].tolist() == [i] * T
        assert ep["done"].squeeze(-1).tolist() == [False] * (T - 1) + [True]
        assert ep["truncated"][-1].item() and not ep["terminated"].any()
        assert ep["language_instruction"] == [INSTRUCTION] * T
    assert store.successes == [True, True]
    assert store.info["cameras"] == ["image", "wrist_image"] and store.info["image_size"] == [8, 8]
    assert store.info["extra"]["collect"]["action_noise"] == NOISE
    # the labels are clean: the executed (noisy) actions differ from them.
    assert store.metadata.action_low.min() >= -1


def test_failed_and_unstable_episodes(tmp_path):
    env_kwargs = {"nan_seeds": [1], "nan_step": 3, "fail_seeds": [2]}
    report = collect(tmp_path / "s", 3, env_kwargs=env_kwargs)
    store = TrajectoryStore.open(tmp_path / "s")
    assert store.seeds == [0, 3, 4]
    assert report.attempts == 5 and report.successes == 3
    assert report.failed_seeds == [1, 2]
    assert report.unstable == [{"seed": 1, "step": 2, "key": str(STATE_KEY)}]
    reasons = {a["seed"]: a["reason"] for a in store.attempts}
    assert reasons[1].startswith("unstable") and reasons[2] == "failed" and reasons[0] is None
    for ep in store.episodes():
        for key, value in ep.items(True, True):
            if value.is_floating_point():
                assert torch.isfinite(value).all(), key

    kept = collect(tmp_path / "k", 3, env_kwargs=env_kwargs, keep_failed=True)
    store = TrajectoryStore.open(tmp_path / "k")
    assert store.seeds == [0, 2, 3] and store.successes == [True, False, True]
    assert store.episode_lengths[1] == 40  # ran to max_steps
    assert kept.unstable[0]["seed"] == 1  # an unstable episode is never kept


def test_mujoco_bad_state_warning_ends_the_episode(tmp_path):
    # MuJoCo resets an unstable simulation by itself: the state stays finite, only the warning tells.
    report = collect(tmp_path / "s", 2, env_kwargs={"warn_seeds": [0], "nan_step": 2})
    assert report.unstable == [{"seed": 0, "step": 1, "key": "state (MuJoCo warned of a bad qpos/qvel/qacc)"}]
    assert TrajectoryStore.open(tmp_path / "s").seeds == [1, 2]


def test_resume_continues_exactly(tmp_path, reference):
    first = collect(tmp_path / "s", 2)
    assert first.episodes_before == 0
    second = collect(tmp_path / "s", 6)
    assert second.episodes_before == 2 and second.kept == 4 and second.episodes_in_store == 6
    store = TrajectoryStore.open(tmp_path / "s", verify="checksum")
    assert store.seeds == reference.seeds
    assert_same_episodes(store, reference)
    again = collect(tmp_path / "s", 6)
    assert again.attempts == 0 and again.steps == 0


def test_a_store_from_before_executed_actions_goes_on_without_them(tmp_path, reference):
    old = TrajectoryStore.create(tmp_path / "old", env="toy/Reach", cameras=reference.info["cameras"],
                                 image_size=reference.info["image_size"], extra=reference.info["extra"])
    for i in range(2):
        old.add_episode(reference.episode(i).exclude("executed_action", "episode").clone(), seed=reference.seeds[i],
                        success=True)
    old.close()
    with pytest.warns(UserWarning, match="lack 'executed_action' .* resuming without it"):
        report = collect(tmp_path / "old", 4)
    assert report.kept == 2
    store = TrajectoryStore.open(tmp_path / "old", verify="checksum")
    assert "executed_action" not in store.schema and store.seeds == reference.seeds[:4]
    for i in range(4):
        ep, ref = store.episode(i), reference.episode(i)
        assert "executed_action" not in ep.keys() and torch.equal(ep["action"], ref["action"])


def test_leaves_torch_threads_as_they_were(tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        collect(tmp_path / "s", 1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_refuses_a_store_of_another_env_or_settings(tmp_path):
    collect(tmp_path / "s", 1)
    with pytest.raises(StoreError, match="not of 'toy/Other'"):
        collect_demos("toy/Other", tmp_path / "s", 2, env_factory=make_toy_env, progress=False)
    with pytest.raises(StoreError, match=r"meta\.json: collected with action_noise=0\.1, this run asks action_noise=0\.3"):
        collect(tmp_path / "s", 2, action_noise=0.3)


def test_gives_up_after_max_attempts(tmp_path):
    report = collect(tmp_path / "s", 2, max_attempts=3, env_kwargs={"fail_seeds": list(range(100))})
    assert not report.finished and report.attempts == 3 and report.episodes_in_store == 0
    assert [a["seed"] for a in TrajectoryStore.open(tmp_path / "s").attempts] == [0, 1, 2]


def test_bad_arguments_are_named(tmp_path):
    for kwargs, name in [({"workers": 0}, "workers"), ({"action_noise": -1.0}, "action_noise"),
                         ({"stop_after_success": -1}, "stop_after_success"),
                         ({"missed_grasps": 1.5}, "missed_grasps must be in"),
                         ({"missed_grasps": 0.5}, "toy/Reach expert cannot show a missed grasp")]:
        with pytest.raises(ValueError, match=name):
            collect_demos("toy/Reach", tmp_path / "s", 1, env_factory=make_toy_env, progress=False, **kwargs)


# -- SIGKILL ------------------------------------------------------------------

SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {here!r})
    import torch
    torch.set_num_threads(1)
    from _toy_env import make_toy_env
    from worldagen_rl.data.collect import collect_demos
    collect_demos("toy/Reach", {path!r}, 6, env_factory=make_toy_env, size=8, max_steps=40,
                  action_noise={noise}, stop_after_success={after}, progress=False,
                  env_kwargs={{"terminate_on_success": False, "step_delay": 0.02}})
    """
)


def _episodes_on_disk(path: Path) -> int:
    try:
        return len(json.loads((path / "meta.json").read_text())["episodes"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return -1


def _writing(path: Path) -> bool:
    folder = path / "episodes"
    return folder.is_dir() and any(p.name.startswith(".tmp-") for p in folder.iterdir())


KILL_POINTS = {
    "store_created": lambda path: _episodes_on_disk(path) == 0,
    "while_writing": lambda path: _writing(path) or _episodes_on_disk(path) >= 2,
    "after_one": lambda path: _episodes_on_disk(path) >= 1,
    "after_three": lambda path: _episodes_on_disk(path) >= 3,
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_sigkill_then_rerun_loses_nothing(tmp_path, reference, point):
    path = tmp_path / "store"
    script = SCRIPT.format(here=str(HERE), path=str(path), noise=NOISE, after=AFTER)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while not KILL_POINTS[point](path):
            if proc.poll() is not None:
                pytest.fail(f"collect exited ({proc.returncode}) before {point}: {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"kill point {point} never reached")
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    # what survived the kill is a valid store whose episodes are exactly the reference's.
    killed_at = _episodes_on_disk(path)
    assert killed_at < 6
    survived = TrajectoryStore.open(path, verify="checksum")
    for i, seed in enumerate(survived.seeds):
        ref = reference.episode(reference.seeds.index(seed))
        assert all(torch.equal(survived.episode(i).get(k), ref.get(k))
                   for k in ref.exclude("episode", "language_instruction").keys(True, True))

    report = collect(path, 6)
    assert report.episodes_before == killed_at
    store = TrajectoryStore.open(path, verify="checksum")
    assert store.seeds == reference.seeds
    assert_same_episodes(store, reference)
    leftovers = [p.name for p in (path / "episodes").iterdir() if not p.name.startswith("ep_")]
    assert leftovers == []


# -- parallel workers -----------------------------------------------------------


@pytest.mark.slow
def test_parallel_workers_give_the_same_episodes_and_survive_a_nan(tmp_path):
    env_kwargs = {"nan_seeds": [1]}
    serial = collect(tmp_path / "one", 4, env_kwargs=env_kwargs)
    parallel = collect(tmp_path / "two", 4, workers=2, env_kwargs=env_kwargs)
    assert parallel.unstable and parallel.unstable[0]["seed"] == 1
    assert serial.unstable[0]["seed"] == 1
    one, two = TrajectoryStore.open(tmp_path / "one"), TrajectoryStore.open(tmp_path / "two")
    assert two.num_episodes == 4 and 1 not in two.seeds
    common = set(one.seeds) & set(two.seeds)
    assert len(common) >= 2
    for seed in common:
        a, b = one.episode(one.seeds.index(seed)), two.episode(two.seeds.index(seed))
        for key in a.exclude("episode", "language_instruction").keys(True, True):
            assert torch.equal(a.get(key), b.get(key)), (seed, key)


@pytest.mark.slow
def test_a_dead_worker_fails_clearly_and_the_rerun_resumes(tmp_path, reference):
    with pytest.raises(RuntimeError, match=r"worker process died.*run the same command again"):
        collect(tmp_path / "s", 6, workers=2, env_kwargs={"crash_seeds": [3]})
    survived = TrajectoryStore.open(tmp_path / "s", verify="checksum")
    assert 3 not in survived.seeds
    report = collect(tmp_path / "s", 6)
    assert report.episodes_before == survived.num_episodes
    store = TrajectoryStore.open(tmp_path / "s")
    assert store.num_episodes == 6
    for i, seed in enumerate(store.seeds):
        if seed in reference.seeds:
            ref = reference.episode(reference.seeds.index(seed))
            assert torch.equal(store.episode(i)["action"], ref["action"])


@pytest.mark.slow
def test_robosuite_lift_end_to_end(tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    report = collect_demos("robosuite/Lift", tmp_path / "lift", 1, size=32, progress=False)
    assert report.episodes_in_store == 1 and report.successes == 1
    store = TrajectoryStore.open(tmp_path / "lift", verify="checksum")
    ep = store.episode(0)
    T = ep.shape[0]
    assert ep[IMAGE_KEY].shape == (T, 3, 32, 32) and ep[IMAGE_KEY].dtype == torch.uint8
    assert ep[WRIST_IMAGE_KEY].shape == (T, 3, 32, 32)
    assert ep["action"].abs().max() <= 1 and ep["action"].shape == (T, 7)
    first = int(ep["success"].squeeze(-1).float().argmax())
    assert ep["success"][first:].all() and T == first + 8 + 1  # stop_after_success=8 by default
    assert ep["language_instruction"][0] == store.instructions[0]
    meta = store.metadata
    assert meta.action_dim == 7 and meta.control_frequency_hz == 20.0 and meta.embodiment_id == "panda"
    assert store.info["extra"]["collect"]["size"] == 32
    # the same seeds give the same store, from fresh env instances (robosuite's scene included)
    collect_demos("robosuite/Lift", tmp_path / "again", 1, size=32, progress=False)
    assert_same_episodes(store, TrajectoryStore.open(tmp_path / "again"))


@pytest.mark.slow
def test_robosuite_lift_missed_grasps_are_recorded_with_their_recovery(tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    plain = collect_demos("robosuite/Lift", tmp_path / "plain", 1, size=32, cameras=["agentview"], progress=False)
    shown = collect_demos("robosuite/Lift", tmp_path / "missed", 1, size=32, cameras=["agentview"],
                          missed_grasps=1.0, progress=False)
    assert plain.successes == shown.successes == 1
    a, b = TrajectoryStore.open(tmp_path / "plain"), TrajectoryStore.open(tmp_path / "missed")
    assert b.info["extra"]["collect"]["missed_grasps"] == 1.0 and a.info["extra"]["collect"]["missed_grasps"] == 0.0
    ea, eb = a.episode(0), b.episode(0)
    assert eb.shape[0] > ea.shape[0] + 20  # the miss and the way back
    # the stored labels are the expert's own: open (-1) while the steered hand closes on nothing, then the grasp (+1)
    first_close = [int((ep["action"][:, -1] == 1).nonzero()[0]) for ep in (ea, eb)]
    assert first_close[1] > first_close[0] + 20, first_close
    # what was executed is kept beside them: the hand closed on nothing while the labels said open
    steered = (eb["executed_action"][:, -1] > 0.5) & (eb["action"][:, -1] == -1)
    assert steered.sum() >= 5, int(steered.sum())
    with pytest.raises(StoreError, match="collected with missed_grasps=1.0, this run asks missed_grasps=0.0"):
        collect_demos("robosuite/Lift", tmp_path / "missed", 2, size=32, cameras=["agentview"], progress=False)


# -- a disk that refuses a write (issue 32) ------------------------------------


def test_a_full_disk_during_collect_is_one_line_and_keeps_the_episodes(tmp_path, monkeypatch):
    import errno

    from tensordict import TensorDict

    from worldagen_rl.errors import WriteError

    path = tmp_path / "s"
    collect(path, 2)
    before = {p: p.read_bytes() for p in path.rglob("*") if p.is_file() and p.name != ".lock"}

    def full(self, prefix, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), f"{prefix}/observation/image.memmap")

    monkeypatch.setattr(TensorDict, "memmap", full)
    with pytest.raises(WriteError) as caught:
        collect(path, 4)
    message = str(caught.value)
    assert caught.value.exit_code == 2 and "\n" not in message
    assert message.startswith(f"{path}/episodes/.tmp-ep_000002-") and message.endswith(
        f"/observation/image.memmap: cannot be written (No space left on device); episode 2 was not added, {path} "
        "keeps its 2 episodes")
    monkeypatch.undo()
    after = {p: p.read_bytes() for p in path.rglob("*") if p.is_file() and p.name != ".lock"}
    assert {p: after[p] for p in before if p.name != "meta.json"} == {p: v for p, v in before.items()
                                                                        if p.name != "meta.json"}
    assert TrajectoryStore.open(path, verify="checksum").num_episodes == 2
    assert collect(path, 4).episodes_in_store == 4, "with room again, the same command goes on"


LIMITED = textwrap.dedent(
    """
    import resource, sys
    sys.path.insert(0, {here!r})
    import torch
    torch.set_num_threads(1)
    from _toy_env import make_toy_env
    from worldagen_rl.data.collect import collect_demos
    from worldagen_rl.errors import WorldAgenError
    import signal
    signal.signal(signal.SIGXFSZ, signal.SIG_DFL)  # as a host program may leave it: the write would kill us
    resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, resource.RLIM_INFINITY))
    try:
        collect_demos("toy/Reach", {path!r}, 4, env_factory=make_toy_env, size=8, max_steps=40,
                      action_noise={noise}, stop_after_success={after}, progress=False,
                      env_kwargs={{"terminate_on_success": False}})
    except WorldAgenError as err:  # as the worldagen command reports it
        print(f"worldagen: {{err}}")
        sys.exit(err.exit_code)
    """
)


def test_a_file_size_limit_during_collect_is_one_line(tmp_path):
    path = tmp_path / "s"
    collect(path, 2)
    largest = max(p.stat().st_size for p in path.rglob("*") if p.is_file())
    script = LIMITED.format(here=str(HERE), path=str(path), noise=NOISE, after=AFTER, limit=largest + 16)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    line = done.stdout.strip().splitlines()[-1]
    assert line.startswith(f"worldagen: {path}/") and "cannot be written (File too large)" in line, line
    assert TrajectoryStore.open(path, verify="checksum").num_episodes >= 2
