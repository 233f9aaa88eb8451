"""io.write_atomic: whole files, one temporary file per writer, the mode a plain open() gives."""

import multiprocessing
import os
import stat

import pytest

from worldagen_rl.io import write_atomic

SIZE = 1 << 18  # large enough that a write is not one page


def _writer(path: str, byte: int, times: int, start) -> None:
    start.wait()
    for _ in range(times):
        write_atomic(path, bytes([byte]) * SIZE)


def test_two_processes_writing_one_path_never_tear_it(tmp_path):
    path = tmp_path / "figures.json"
    write_atomic(path, b"a" * SIZE)
    ctx = multiprocessing.get_context("fork")
    start = ctx.Event()
    writers = [ctx.Process(target=_writer, args=(str(path), byte, 150, start)) for byte in b"bc"]
    for w in writers:
        w.start()
    start.set()
    seen = set()
    while any(w.is_alive() for w in writers):
        data = path.read_bytes()  # the path always exists: it is replaced, never removed
        assert len(data) == SIZE and len(set(data)) == 1, "a torn file"
        seen.add(data[:1])
    for w in writers:
        w.join()
    assert [w.exitcode for w in writers] == [0, 0]  # neither writer lost its temporary file to the other
    assert path.read_bytes() in (b"b" * SIZE, b"c" * SIZE)
    assert [p.name for p in tmp_path.iterdir()] == ["figures.json"]  # no temporary file left
    assert seen <= {b"a", b"b", b"c"}


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_the_mode_is_what_open_gives(tmp_path, umask):
    old = os.umask(umask)
    try:
        with open(tmp_path / "plain", "w") as f:
            f.write("x")
        write_atomic(tmp_path / "atomic", "x")
        write_atomic(tmp_path / "atomic", "y")  # replaced: the new file's mode, not the old one's
    finally:
        os.umask(old)
    mode = lambda name: stat.S_IMODE((tmp_path / name).stat().st_mode)  # noqa: E731
    assert mode("atomic") == mode("plain") == 0o666 & ~umask
    assert (tmp_path / "atomic").read_text() == "y"


def test_a_failed_write_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    write_atomic(path, "old")

    def full(fd):  # where a full disk shows itself: the buffered bytes reach it at flush/fsync
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as caught:
        write_atomic(path, "new")
    monkeypatch.undo()
    assert caught.value.errno == 28 and caught.value.filename == str(path)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_a_temporary_file_left_by_a_killed_writer_is_removed_by_the_next_write(tmp_path):
    import socket
    import subprocess
    import sys

    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(ended.stdout)
    host = socket.gethostname()
    path = tmp_path / "ttt.json"
    left = [f".ttt.json.tmp-{host}-{dead}-0badc0de", f".ttt.json.tmp-{host}-{os.getpid()}-0badc0de",
            ".ttt.json.tmp-another-host-1-0badc0de", f".other.json.tmp-{host}-{dead}-0badc0de"]
    for name in left:
        (tmp_path / name).write_text("half")
    write_atomic(path, "{}")
    # the dead writer's is gone; a live writer's (this process, another thread), another machine's, another file's stay
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ttt.json", *left[1:]])
