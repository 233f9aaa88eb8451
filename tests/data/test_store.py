"""TrajectoryStore: round trip, atomicity, corruption, window sampling."""

from __future__ import annotations

import json
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.transforms import ActionScaling

from worldagen_rl.data.store import (
    INSTRUCTION_ID_KEY,
    StoreError,
    TrajectoryStore,
    flatten_rollout,
)
from worldagen_rl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, WRIST_IMAGE_KEY


def make_episode(T: int, *, seed: int, size: int = 8, instruction: str = "lift the cube") -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict(
        {
            IMAGE_KEY: torch.randint(0, 256, (T, 3, size, size), dtype=torch.uint8, generator=g),
            WRIST_IMAGE_KEY: torch.randint(0, 256, (T, 3, size, size), dtype=torch.uint8, generator=g),
            STATE_KEY: torch.randn(T, 7, generator=g),
            "action": torch.rand(T, 7, generator=g) * 2 - 1,
            "reward": torch.randn(T, 1, generator=g),
            "success": done.clone(),
            "done": done.clone(),
            "terminated": done.clone(),
            "truncated": torch.zeros(T, 1, dtype=torch.bool),
        },
        batch_size=[T],
    )
    td.set_non_tensor(INSTRUCTION_KEY, instruction)
    return td


def new_store(path, **kwargs) -> TrajectoryStore:
    kwargs.setdefault("cameras", ["image", "wrist_image"])
    kwargs.setdefault("image_size", 8)
    return TrajectoryStore.create(path, env="test/Toy", instruction="lift the cube", **kwargs)


@pytest.fixture
def filled(tmp_path):
    store = new_store(tmp_path / "s")
    episodes = [make_episode(T, seed=i, instruction=f"task {i % 2}") for i, T in enumerate((5, 9, 3))]
    for i, ep in enumerate(episodes):
        store.add_episode(ep, seed=100 + i)
    store.close()
    return tmp_path / "s", episodes


def first_file(path, key_name: str):
    record = json.loads((path / "episodes" / "ep_000000" / "episode.json").read_text())
    return path / "episodes" / "ep_000000" / record["files"][key_name]["path"]


# -- round trip ---------------------------------------------------------------


def test_round_trip_bit_identical(filled):
    path, episodes = filled
    store = TrajectoryStore.open(path, verify="checksum")
    assert store.num_episodes == 3
    assert store.episode_lengths == [5, 9, 3]
    assert store.num_steps == 17
    assert store.seeds == [100, 101, 102]
    assert store.successes == [True, True, True]
    for i, original in enumerate(episodes):
        ep = store.episode(i)
        assert ep.batch_size == original.batch_size
        for key in original.exclude(INSTRUCTION_KEY).keys(True, True):
            got, want = ep.get(key), original.get(key)
            assert got.dtype == want.dtype, key
            assert torch.equal(got, want), key
        T = original.shape[0]
        assert ep["episode"].tolist() == [i] * T
        assert ep["step_count"].squeeze(-1).tolist() == list(range(T))
        assert ep["done"].squeeze(-1).tolist() == [False] * (T - 1) + [True]
        assert ep["language_instruction"] == [f"task {i % 2}"] * T
        assert INSTRUCTION_ID_KEY not in ep.keys()
    assert store.instructions == ["lift the cube", "task 0", "task 1"]


def test_stats_and_robot_metadata(filled):
    path, episodes = filled
    store = TrajectoryStore.open(path)
    actions = torch.cat([ep["action"] for ep in episodes])
    states = torch.cat([ep[STATE_KEY] for ep in episodes])
    stats = store.stats
    torch.testing.assert_close(stats["action"]["min"], actions.min(0).values)
    torch.testing.assert_close(stats["action"]["max"], actions.max(0).values)
    torch.testing.assert_close(stats["observation/state"]["mean"], states.mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(stats["observation/state"]["std"], states.std(0, unbiased=False), atol=1e-5, rtol=1e-5)
    assert stats["action"]["count"] == 17

    meta = store.metadata
    assert meta.dataset_id == "test/Toy"
    assert meta.action_dim == 7
    assert meta.camera_keys == (IMAGE_KEY, WRIST_IMAGE_KEY)
    assert meta.action_mean is None  # so ActionScaling uses min/max (DESIGN.md)
    scaling = ActionScaling.from_metadata(meta, in_keys_inv=[])
    scaled = scaling(TensorDict({"action": actions}, [17]))["action"]
    assert scaled.min() >= -1 - 1e-5 and scaled.max() <= 1 + 1e-5
    torch.testing.assert_close(scaled.min(0).values, -torch.ones(7))
    both = store.robot_metadata("both")
    torch.testing.assert_close(both.action_std, stats["action"]["std"])
    info = store.info
    assert info["env"] == "test/Toy" and info["task"] == "Toy" and info["image_size"] == [8, 8]


def test_flatten_rollout_takes_outcomes_from_next():
    T = 4
    rollout = TensorDict(
        {
            STATE_KEY: torch.arange(T).float().unsqueeze(-1),
            "action": torch.zeros(T, 2),
            "done": torch.zeros(T, 1, dtype=torch.bool),
            "next": {
                STATE_KEY: torch.arange(1, T + 1).float().unsqueeze(-1),
                "done": torch.tensor([[False], [False], [False], [True]]),
                "success": torch.tensor([[False], [False], [True], [True]]),
                "reward": torch.arange(T).float().unsqueeze(-1),
            },
        },
        [T],
    )
    flat = flatten_rollout(rollout)
    assert "next" not in flat.keys()
    assert flat[STATE_KEY].squeeze(-1).tolist() == [0, 1, 2, 3]  # o_t, not o_{t+1}
    assert flat["done"].squeeze(-1).tolist() == [False, False, False, True]
    assert flat["success"].squeeze(-1).tolist() == [False, False, True, True]
    assert flat["reward"].squeeze(-1).tolist() == [0, 1, 2, 3]


# -- bad input ----------------------------------------------------------------


def test_non_finite_episode_is_refused_and_leaves_nothing(tmp_path):
    store = new_store(tmp_path / "s")
    store.add_episode(make_episode(4, seed=0))
    bad = make_episode(4, seed=1)
    bad[STATE_KEY][2, 3] = float("nan")
    with pytest.raises(ValueError, match=r"observation.*state.*step 2"):
        store.add_episode(bad)
    assert store.num_episodes == 1
    assert sorted(p.name for p in (tmp_path / "s" / "episodes").iterdir()) == ["ep_000000"]
    assert TrajectoryStore.open(tmp_path / "s").num_episodes == 1


def test_schema_mismatch_names_the_key(tmp_path):
    store = new_store(tmp_path / "s")
    store.add_episode(make_episode(4, seed=0))
    wrong = make_episode(4, seed=1)
    wrong.set("action", torch.zeros(4, 6))
    with pytest.raises(ValueError, match=r"'action'.*\[7\].*\[6\]"):
        store.add_episode(wrong)
    missing = make_episode(4, seed=1).exclude("reward")
    with pytest.raises(ValueError, match="missing.*reward"):
        store.add_episode(missing)
    with pytest.raises(ValueError, match="wrist_image"):
        store.add_episode(make_episode(4, seed=1).exclude(WRIST_IMAGE_KEY))
    with pytest.raises(ValueError, match="size"):
        store.add_episode(make_episode(4, seed=1, size=16))


def test_read_only_and_single_writer(filled):
    path, _ = filled
    reader = TrajectoryStore.open(path)
    with pytest.raises(StoreError, match="read-only"):
        reader.add_episode(make_episode(3, seed=9))
    writer = TrajectoryStore.open(path, writable=True)
    with pytest.raises(StoreError, match=r"\.lock.*another process"):
        TrajectoryStore.open(path, writable=True)
    writer.add_episode(make_episode(3, seed=9), seed=9)
    writer.close()
    assert TrajectoryStore.open(path).num_episodes == 4
    with pytest.raises(StoreError, match="not an empty folder"):
        new_store(path)


# -- faults on disk -------------------------------------------------------------


def test_missing_store(tmp_path):
    with pytest.raises(StoreError, match=r"meta\.json: missing"):
        TrajectoryStore.open(tmp_path / "nothing")


def test_truncated_file_names_the_file(filled):
    path, _ = filled
    file = first_file(path, "observation/image")
    size = file.stat().st_size
    with open(file, "r+b") as f:
        f.truncate(size - 10)
    with pytest.raises(StoreError) as err:
        TrajectoryStore.open(path)
    message = str(err.value)
    assert str(file) in message and "truncated" in message and "\n" not in message


def test_deleted_file_names_the_file(filled):
    path, _ = filled
    file = first_file(path, "action")
    file.unlink()
    with pytest.raises(StoreError, match=rf"{file}: missing"):
        TrajectoryStore.open(path)


def test_altered_bytes_caught_by_checksum(filled):
    path, _ = filled
    file = first_file(path, "observation/state")
    with open(file, "r+b") as f:
        f.seek(5)
        byte = f.read(1)
        f.seek(5)
        f.write(bytes([byte[0] ^ 0xFF]))
    TrajectoryStore.open(path)  # sizes are intact: the cheap check passes
    with pytest.raises(StoreError, match=rf"{file}: altered"):
        TrajectoryStore.open(path, verify="checksum")
    with pytest.raises(StoreError, match=rf"{file}: altered"):
        TrajectoryStore.open(path).verify()


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda raw: raw[: len(raw) // 2], "not valid JSON"),
        (lambda raw: b"", "not valid JSON"),
        (lambda raw: json.dumps({"format": "other"}).encode(), "not a trajectory store"),
        (lambda raw: raw.replace(b'"episodes": [', b'"episodes": [7, '), r"episodes\[0\] is malformed"),
        (lambda raw: raw.replace(b'"dtype": "uint8"', b'"dtype": "uint9"', 1), "unknown dtype 'uint9'"),
        (lambda raw: raw.replace(b'"shape": [', b'"shape": [-1, ', 1), "schema entry .* is malformed"),
    ],
)
def test_damaged_meta_names_meta(filled, damage, match):
    path, _ = filled
    meta = path / "meta.json"
    meta.write_bytes(damage(meta.read_bytes()))
    with pytest.raises(StoreError, match=rf"{meta}: {match}"):
        TrajectoryStore.open(path)


def test_altered_episode_record_names_it(filled):
    path, _ = filled
    record = path / "episodes" / "ep_000001" / "episode.json"
    record.write_text(record.read_text().replace('"length": 9', '"length": 90'))
    with pytest.raises(StoreError, match=rf"{record}: altered"):
        TrajectoryStore.open(path)


def test_leftovers_of_a_killed_writer_are_not_part_of_the_store(filled):
    path, _ = filled
    episodes = path / "episodes"
    # what a kill leaves: a half-written temporary folder, and a renamed folder
    # whose meta.json commit never happened.
    (episodes / ".tmp-ep_000003-999").mkdir()
    (episodes / ".tmp-ep_000003-999" / "action.memmap").write_bytes(b"\0" * 12)
    os.rename(episodes / "ep_000002", episodes / "ep_000003")
    os.rename(episodes / "ep_000001", episodes / "ep_000002")  # now listed dir 1 is missing
    with pytest.raises(StoreError, match="ep_000001"):
        TrajectoryStore.open(path)
    with pytest.raises(StoreError, match="ep_000001"):
        TrajectoryStore.open(path, writable=True)  # a damaged store: nothing is deleted
    assert (episodes / "ep_000003").is_dir() and (episodes / ".tmp-ep_000003-999").is_dir()
    os.rename(episodes / "ep_000002", episodes / "ep_000001")
    os.rename(episodes / "ep_000003", episodes / "ep_000002")
    (episodes / "ep_000003").mkdir()
    reader = TrajectoryStore.open(path)
    assert reader.num_episodes == 3
    writer = TrajectoryStore.open(path, writable=True)
    assert sorted(p.name for p in episodes.iterdir()) == ["ep_000000", "ep_000001", "ep_000002"]
    assert writer.add_episode(make_episode(4, seed=7)) == 3
    writer.close()
    assert TrajectoryStore.open(path, verify="checksum").episode_lengths == [5, 9, 3, 4]


# -- windows ------------------------------------------------------------------


def test_windows_stay_inside_one_episode(filled):
    path, episodes = filled
    store = TrajectoryStore.open(path)
    L, B = 4, 64
    rb = store.window_buffer(L, B, generator=torch.Generator().manual_seed(0))
    seen = set()
    for _ in range(5):
        w = rb.sample()
        assert w.batch_size == torch.Size([B, L])
        assert w["step_count"].shape == (B, L, 1)
        assert w.get("language_instruction").batch_size == (B, L)
        ep = w["episode"]
        assert (ep == ep[:, :1]).all()
        steps = w["step_count"].squeeze(-1)
        assert (steps[:, 1:] - steps[:, :-1] == 1).all()
        for b in range(B):
            i, t0 = int(ep[b, 0]), int(steps[b, 0])
            seen.add(i)
            original = episodes[i]
            assert t0 + L <= original.shape[0]
            assert torch.equal(w[IMAGE_KEY][b], original[IMAGE_KEY][t0 : t0 + L])
            assert torch.equal(w["action"][b], original["action"][t0 : t0 + L])
            assert w["language_instruction"][b] == [f"task {i % 2}"] * L
    assert seen == {0, 1}  # episode 2 (3 steps) is shorter than a window: never sampled


def test_window_buffer_keys_transform_and_errors(filled):
    path, _ = filled
    store = TrajectoryStore.open(path)
    rb = store.window_buffer(2, 3, keys=[STATE_KEY, "action"])
    w = rb.sample()
    assert set(w.keys(True, True)) == {("observation", "state"), "action", "episode", "step_count", "index"}
    assert w.get("language_instruction").batch_size == (3, 2)
    rb = store.window_buffer(2, 3, transform=ActionScaling.from_metadata(store.metadata, in_keys_inv=[]))
    assert rb.sample()["action"].abs().max() <= 1 + 1e-5
    with pytest.raises(ValueError, match="longest episode"):
        store.window_buffer(10, 2)
    with pytest.raises(KeyError, match="not in the store"):
        store.window_buffer(2, 2, keys=["nope"])
    with pytest.raises(RuntimeError, match="doesn't allow writing"):
        rb.extend(TensorDict({"action": torch.zeros(1, 7)}, [1]))
    with pytest.raises(RuntimeError, match="read-only"):
        rb.storage.set(0, TensorDict({"action": torch.zeros(7)}, []))


def test_windows_carry_per_step_instructions_of_a_chain(tmp_path):
    from tensordict import NonTensorStack

    store = new_store(tmp_path / "s")
    ep = make_episode(8, seed=0).exclude(INSTRUCTION_KEY)
    steps = ["pick the can"] * 3 + ["pick the milk"] * 5  # a chained task changes sub-task at step 3
    ep.set(INSTRUCTION_KEY, NonTensorStack.from_list(steps))
    store.add_episode(ep)
    assert store.episode(0)["language_instruction"] == steps
    w = store.window_buffer(4, 16, generator=torch.Generator().manual_seed(1)).sample()
    starts = w["step_count"][:, 0, 0].tolist()
    assert len(set(starts)) > 2
    for b, t0 in enumerate(starts):
        assert w["language_instruction"][b] == steps[t0 : t0 + 4]
        assert w[b, 2]["language_instruction"] == steps[t0 + 2]


def test_only_recent_episodes_stay_memory_mapped(filled, monkeypatch):
    import worldagen_rl.data.store as store_module

    monkeypatch.setattr(store_module, "MAX_OPEN_EPISODES", 2)
    path, episodes = filled
    store = TrajectoryStore.open(path)
    for i in (0, 1, 2, 0):
        assert torch.equal(store.episode(i)["action"], episodes[i]["action"])
    assert list(store._cache) == [2, 0]
    rb = store.window_buffer(3, 50)
    for _ in range(3):
        w = rb.sample()
        assert len(rb.storage._view_cache) <= 2
        for b in range(0, 50, 7):
            i, t0 = int(w["episode"][b, 0]), int(w["step_count"][b, 0])
            assert torch.equal(w["action"][b], episodes[i]["action"][t0 : t0 + 3])


# -- verified once ---------------------------------------------------------------


def _flip(file, at=5):
    with open(file, "r+b") as f:
        f.seek(at)
        byte = f.read(1)
        f.seek(at)
        f.write(bytes([byte[0] ^ 0xFF]))


def test_verify_once_hashes_a_good_store_once(filled, monkeypatch):
    import worldagen_rl.data.store as store_module

    path, _ = filled
    calls = []
    real = store_module._crc32_file
    monkeypatch.setattr(store_module, "_crc32_file", lambda f, *a: calls.append(f) or real(f, *a))
    TrajectoryStore.open(path, verify="once")
    first = len(calls)
    assert first == sum(len(r["files"]) for r in TrajectoryStore.open(path)._episode_meta) > 0
    TrajectoryStore.open(path, verify="once")
    assert len(calls) == first, "an unchanged store was hashed again"
    # a new episode invalidates the pass
    with TrajectoryStore.open(path, writable=True) as writer:
        writer.add_episode(make_episode(4, seed=9), seed=9)
    TrajectoryStore.open(path, verify="once")
    assert len(calls) > 2 * first


def test_verify_once_catches_flipped_bytes_after_a_pass(filled):
    path, _ = filled
    TrajectoryStore.open(path, verify="once")
    file = path / "episodes" / "ep_000001" / json.loads(
        (path / "episodes" / "ep_000001" / "episode.json").read_text())["files"]["observation/state"]["path"]
    import time

    time.sleep(0.01)  # the file's mtime must move past the pass's
    _flip(file)
    with pytest.raises(StoreError, match=rf"{file}: altered \(crc32 mismatch; episode 1 of "):
        TrajectoryStore.open(path, verify="once")


def test_an_episode_read_from_a_store_can_be_added_to_another(filled, tmp_path):
    path, _ = filled
    source = TrajectoryStore.open(path)
    target = new_store(tmp_path / "copy")
    target.add_episode(source.episode(1).exclude("episode"), seed=101)
    target.close()
    copy = TrajectoryStore.open(tmp_path / "copy", verify="checksum")
    assert torch.equal(copy.episode(0)[STATE_KEY], source.episode(1)[STATE_KEY])


# -- what a run read, and reads (issue 32) -------------------------------------------------


def test_changes_since_names_what_moved(filled, tmp_path):
    path, _ = filled
    record = TrajectoryStore.open(path).content_record()
    assert TrajectoryStore.open(path).changes_since(record) is None
    with TrajectoryStore.open(path, writable=True) as writer:
        writer.add_episode(make_episode(4, seed=9), seed=9)
    assert TrajectoryStore.open(path).changes_since(record) == (
        f"{path}: 1 episode added since (3 then, 4 now), which moves the normalisation statistics")
    grown = TrajectoryStore.open(path).content_record()
    assert TrajectoryStore.open(path).changes_since({**grown, "episodes": grown["episodes"] + [["ep_000009", 2, 1]]}) \
        == f"{path}: 1 episode removed since (5 then, 4 now)"
    other = [list(e) for e in grown["episodes"]]
    other[1][2] += 1  # another episode.json under the same folder name
    assert TrajectoryStore.open(path).changes_since({**grown, "episodes": other}) == (
        f"{path}: episode 1 (ep_000001) is another than the one read then (its record differs)")


def test_a_non_finite_value_on_disk_is_refused_when_sampled(filled):
    path, _ = filled
    file = first_file(path, "observation/state")  # episode 0's states
    torch.from_file(str(file), shared=True, size=5 * 7, dtype=torch.float32)[2 * 7 + 3] = float("inf")
    store = TrajectoryStore.open(path)  # sizes only: the pass that would see the crc32 is not asked for
    rb = store.window_buffer(slice_len=3, batch_size=64)
    with pytest.raises(StoreError, match=rf"^{file}: a non-finite observation/state at step 2 \(episode 0 of "
                                         rf"{path}\); refused, not trained on$"):
        for _ in range(20):  # episode 0's step 2 lies in most windows of episode 0
            rb.sample()


def test_a_full_disk_while_adding_an_episode_keeps_the_store_as_it_was(filled, monkeypatch):
    import errno

    from worldagen_rl.errors import WriteError

    path, _ = filled
    before = {p: p.read_bytes() for p in path.rglob("*") if p.is_file() and p.name != ".lock"}

    def full(self, prefix, **kwargs):
        raise RuntimeError(f"unable to resize file <{prefix}/observation/image.memmap> to the right size: "
                           f"No space left on device ({errno.ENOSPC})")

    monkeypatch.setattr(TensorDict, "memmap", full)
    with TrajectoryStore.open(path, writable=True) as writer:
        with pytest.raises(WriteError, match=rf"^{path}/episodes/\.tmp-ep_000003-\d+: cannot be written \(No space "
                                             rf"left on device\); episode 3 was not added, {path} keeps its 3 "
                                             r"episodes$"):
            writer.add_episode(make_episode(4, seed=9), seed=9)
        assert writer.num_episodes == 3
    after = {p: p.read_bytes() for p in path.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before
    assert TrajectoryStore.open(path, verify="checksum").num_episodes == 3


def test_a_full_disk_while_listing_an_episode_leaves_it_out(filled, monkeypatch):
    import errno

    import worldagen_rl.data.store as store_module
    from worldagen_rl.errors import WriteError

    path, _ = filled
    meta = (path / "meta.json").read_bytes()
    real_fsync = os.fsync

    def full(fd):  # the disk fills as meta.json's new bytes reach it (io.write_atomic's temporary file)
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(path / ".meta.json.tmp-")):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    writer = TrajectoryStore.open(path, writable=True)
    monkeypatch.setattr(store_module.os, "fsync", full)
    with pytest.raises(WriteError, match=rf"^{path}/meta.json: cannot be written \(No space left on device\); it is "
                                         "left as it was$"):
        writer.add_episode(make_episode(4, seed=9), seed=9)
    monkeypatch.undo()
    assert (path / "meta.json").read_bytes() == meta
    assert writer.num_episodes == 3 and not (path / "episodes" / "ep_000003").exists()
    assert [p.name for p in path.iterdir() if ".tmp" in p.name] == []
    writer.add_episode(make_episode(4, seed=9), seed=9)  # room again: the same episode goes in
    writer.close()
    assert TrajectoryStore.open(path, verify="checksum").num_episodes == 4


def test_a_store_under_a_symlink_loop_is_one_line(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    with pytest.raises(StoreError, match=rf"^{loop}/s: cannot create the store \(Too many levels of symbolic links\)$"):
        new_store(loop / "s")
