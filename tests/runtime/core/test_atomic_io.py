"""Atomic outputs replace only what the program could have written, never an input, leave nothing of a dead
writer behind, and survive two writers finishing together."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from runtime.core import atomic_io
from runtime.core.atomic_io import (
    atomic_dir,
    atomic_path,
    check_output,
    check_path_text,
    remove_stale_temps,
    replacing_allowed,
    write_bytes_atomic,
)
from runtime.core.errors import InputError


def _write_output(folder: Path, writer: str, fmt: str = "startrack.test/1") -> None:
    (folder / "out.json").write_text(json.dumps({"format": fmt, "writer": writer}))


def _writer_of(folder: Path) -> str:
    return json.loads((folder / "out.json").read_text())["writer"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# ---- file outputs -------------------------------------------------------------------------------------------

def test_a_file_output_refuses_a_fifo_and_replaces_a_regular_file(tmp_path):
    fifo = tmp_path / "out.json"
    os.mkfifo(fifo)
    with pytest.raises(InputError) as e:
        write_bytes_atomic(fifo, b"{}")
    assert str(e.value) == f"{fifo}: output: is a FIFO; only a regular file is replaced"
    assert fifo.is_fifo() and os.listdir(tmp_path) == ["out.json"]
    (tmp_path / "old.json").write_text("old")
    write_bytes_atomic(tmp_path / "old.json", b"new")
    assert (tmp_path / "old.json").read_bytes() == b"new" and sorted(os.listdir(tmp_path)) == ["old.json", "out.json"]


def test_a_file_output_refuses_a_directory_and_a_link_to_a_fifo(tmp_path):
    (tmp_path / "dir").mkdir()
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "link").symlink_to(tmp_path / "fifo")
    with pytest.raises(InputError) as e:
        write_bytes_atomic(tmp_path / "dir", b"x")
    assert e.value.problem == "is a directory; expected a file name"
    with pytest.raises(InputError) as e:
        write_bytes_atomic(tmp_path / "link", b"x")
    assert e.value.problem == "is a symbolic link to a FIFO; only a regular file is replaced"
    assert sorted(os.listdir(tmp_path)) == ["dir", "fifo", "link"] and (tmp_path / "fifo").is_fifo()



def test_a_link_at_a_file_output_is_replaced_itself_and_never_written_through(tmp_path):
    (tmp_path / "theirs.json").write_text("theirs")
    (tmp_path / "out.json").symlink_to(tmp_path / "theirs.json")
    (tmp_path / "gone.json").symlink_to(tmp_path / "nothing.json")
    write_bytes_atomic(tmp_path / "out.json", b"new")
    write_bytes_atomic(tmp_path / "gone.json", b"new")
    for name in ("out.json", "gone.json"):
        assert not (tmp_path / name).is_symlink() and (tmp_path / name).read_bytes() == b"new"
    assert (tmp_path / "theirs.json").read_text() == "theirs" and not (tmp_path / "nothing.json").exists()


def test_a_folder_output_is_not_written_through_a_link(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    with pytest.raises(InputError) as e:
        check_output(tmp_path / "link", "--out", kind="folder")
    assert (e.value.field, e.value.problem) == (
        "--out", "is a symbolic link; expected a directory to write into (name that directory itself)")
    assert check_output(tmp_path / "real", "--out", kind="folder") == tmp_path / "real"

def test_a_fifo_that_appears_while_writing_is_not_replaced(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(InputError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"x")
            os.mkfifo(target)
    assert target.is_fifo() and os.listdir(tmp_path) == ["out.json"]


def test_a_name_of_250_bytes_still_gets_a_temp_file_beside_it(tmp_path):
    target = tmp_path / ("n" * 245 + ".json")
    write_bytes_atomic(target, b"{}")
    assert os.listdir(tmp_path) == [target.name] and target.read_bytes() == b"{}"


def test_temp_names_carry_the_writers_pid(tmp_path):
    with atomic_path(tmp_path / "out.json") as tmp:
        assert tmp.name.startswith(f".out.json.{os.getpid()}.") and tmp.name.endswith(".json")
    with atomic_dir(tmp_path / "art") as tmp:
        assert tmp.name.startswith(f".art.{os.getpid()}.")


# ---- paths as text ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("path, problem", [
    ("", "is empty; expected a path"),
    ("a\0b.json", "holds a NUL byte"),
    ("\udcff.json", "is not valid UTF-8 (it holds a lone surrogate)"),
    ("d/" + "x" * 256, "holds a name of 256 bytes; a name has at most 255"),
    ("/".join(["y" * 200] * 21), "is 4220 bytes long; a path has at most 4095"),
])
def test_paths_no_file_system_call_should_see_are_refused(path, problem):
    with pytest.raises(InputError) as e:
        check_path_text(path, "--out")
    assert e.value.field == "--out" and e.value.problem == problem and "\n" not in str(e.value)


def test_outputs_under_a_file_under_proc_or_at_dot_are_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    cases = {tmp_path / "notes.txt" / "out.json": f"lies under {tmp_path / 'notes.txt'}, which is a regular file, "
                                                  "not a directory",
             Path("/proc/out.json"): "lies under /proc, a kernel file system; choose a path on a disk",
             tmp_path / "..": "does not end in a name (it is '.', '..' or '/')"}
    for path, problem in cases.items():
        for write in (lambda p: write_bytes_atomic(p, b"x"), lambda p: check_output(p, "--out")):
            with pytest.raises(InputError) as e:
                write(path)
            assert e.value.problem == problem, path
    assert os.listdir(tmp_path) == ["notes.txt"]


# ---- directory outputs --------------------------------------------------------------------------------------

def test_a_directory_output_refuses_a_directory_of_user_files(tmp_path):
    target = tmp_path / "art"
    target.mkdir()
    (target / "notes.txt").write_text("keep me")
    with pytest.raises(InputError) as e:
        with atomic_dir(target) as tmp:
            _write_output(tmp, "new")
    assert e.value.problem.startswith("is a directory this program did not write")
    assert os.listdir(target) == ["notes.txt"] and os.listdir(tmp_path) == ["art"]


def test_a_directory_output_replaces_an_earlier_output_of_its_kind_only(tmp_path):
    target = tmp_path / "art"
    for writer in ("first", "second"):
        with atomic_dir(target) as tmp:
            _write_output(tmp, writer, fmt="startrack.scene/1")
    assert _writer_of(target) == "second" and os.listdir(tmp_path) == ["art"]
    with pytest.raises(InputError) as e:
        with atomic_dir(target) as tmp:
            _write_output(tmp, "artifacts", fmt="startrack.artifacts/1")
    assert e.value.problem.startswith("is a directory this program did not write")
    assert _writer_of(target) == "second" and os.listdir(tmp_path) == ["art"]


def test_replacing_allowed_replaces_any_directory_but_never_a_fifo(tmp_path):
    target = tmp_path / "art"
    target.mkdir()
    (target / "notes.txt").write_text("x")
    with replacing_allowed(target), atomic_dir(target) as tmp:
        _write_output(tmp, "forced")
    assert _writer_of(target) == "forced" and os.listdir(tmp_path) == ["art"]
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(InputError) as e:
        with replacing_allowed(tmp_path / "fifo"), atomic_dir(tmp_path / "fifo"):
            pass
    assert e.value.problem == "is a FIFO; only a directory is replaced"
    assert (tmp_path / "fifo").is_fifo()


# ---- stale temp files of dead writers -----------------------------------------------------------------------

def test_only_temp_dirs_of_dead_writers_are_removed(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        dead_dir = tmp_path / f".scene.{_dead_pid()}.abcd1234"
        live_dir = tmp_path / f".scene.{live.pid}.abcd1234"
        mine = tmp_path / f".scene.{os.getpid()}.abcd1234"
        unnamed = tmp_path / ".scene.abcd1234"  # an old-style name: whose it is cannot be told
        dead_file = tmp_path / f".scene.json.{_dead_pid()}.zz_99xyz.json"
        for d in (dead_dir, live_dir, mine, unnamed):
            d.mkdir()
            (d / "half.jpg").write_bytes(b"x")
        dead_file.write_bytes(b"x")
        with atomic_dir(tmp_path / "scene") as tmp:
            _write_output(tmp, "new")
        write_bytes_atomic(tmp_path / "scene.json", b"{}")
        assert sorted(os.listdir(tmp_path)) == sorted([live_dir.name, mine.name, unnamed.name, "scene", "scene.json"])
        assert remove_stale_temps(tmp_path / "scene") == []
    finally:
        live.kill()
        live.wait()


# ---- two writers finishing together -------------------------------------------------------------------------

class _Interleave:
    """Wraps os.replace: the named thread stops before its first rename, or right after it renamed the target
    away, until released; every other call passes straight through."""

    def __init__(self, monkeypatch, target: Path, thread: str, where: str):
        self.target, self.thread, self.where = str(target), thread, where
        self.reached, self.release = threading.Event(), threading.Event()
        self._real, self._done = os.replace, False
        monkeypatch.setattr(atomic_io.os, "replace", self)

    def __call__(self, src, dst):
        stop = not self._done and threading.current_thread().name == self.thread
        if stop and self.where == "before":
            self._stop()
        self._real(src, dst)
        if stop and self.where == "after_move_aside" and os.fspath(src) == self.target:
            self._stop()

    def _stop(self):
        self._done = True
        self.reached.set()
        assert self.release.wait(10)


def _writer(target: Path, name: str, errors: list) -> threading.Thread:
    def run():
        try:
            with atomic_dir(target) as tmp:
                _write_output(tmp, name)
        except BaseException as e:  # noqa: BLE001 - the test reports what a writer raised
            errors.append((name, e))

    return threading.Thread(target=run, name=name)


def _old_output(tmp_path: Path) -> Path:
    target = tmp_path / "art"
    with atomic_dir(target) as tmp:
        _write_output(tmp, "old")
    return target


def test_a_writer_finishing_while_another_moved_the_target_away_does_not_fail(tmp_path, monkeypatch):
    """B has renamed the old output away and not yet put its own in place when A finishes whole; then B
    finishes. Before: B failed with ENOTEMPTY. Now B, the last, wins."""
    target = _old_output(tmp_path)
    gate = _Interleave(monkeypatch, target, "B", "after_move_aside")
    errors = []
    b = _writer(target, "B", errors)
    b.start()
    assert gate.reached.wait(10)
    a = _writer(target, "A", errors)
    a.start()
    a.join(10)
    gate.release.set()
    b.join(10)
    assert errors == [] and _writer_of(target) == "B" and os.listdir(tmp_path) == ["art"]


def test_a_writer_whose_target_was_moved_away_under_it_does_not_fail(tmp_path, monkeypatch):
    """A has seen the old output and stops before renaming; B renames the old output away and stops; A
    finishes, then B. Before: A failed with FileNotFoundError. Now both succeed and B, the last, wins."""
    target = _old_output(tmp_path)
    gate_a = _Interleave(monkeypatch, target, "A", "before")
    errors = []
    a = _writer(target, "A", errors)
    a.start()
    assert gate_a.reached.wait(10)
    gate_b = _Interleave(monkeypatch, target, "B", "after_move_aside")
    gate_b._real = gate_a  # B's calls go through A's gate, which lets every call but A's first pass
    b = _writer(target, "B", errors)
    b.start()
    assert gate_b.reached.wait(10)
    gate_a.release.set()
    a.join(10)
    gate_b.release.set()
    b.join(10)
    assert errors == [] and _writer_of(target) == "B" and os.listdir(tmp_path) == ["art"]



@pytest.mark.parametrize("gap", [1, 2])
def test_a_writer_examining_the_target_while_another_moves_it_away_does_not_fail(tmp_path, monkeypatch, gap):
    """A has listed the old output's files and not yet opened its format file, when B moves it aside (and stops
    before putting its own in place): in A's first look at the target (gap 1, before writing) or in its second
    (gap 2, when its rename finds the target taken). Before: A read no format file and refused the target as "a
    directory this program did not write". Now A looks again and succeeds; then B finishes and wins."""
    target = _old_output(tmp_path)
    gate_b = _Interleave(monkeypatch, target, "B", "after_move_aside")
    errors = []
    b = _writer(target, "B", errors)
    real_read = atomic_io._read_format
    reads = []

    def read_format(path):
        if threading.current_thread().name == "A" and Path(path).parent == target:
            reads.append(path)
            if len(reads) == gap:  # the gap: A listed the target's files, B now moves the target away
                b.start()
                assert gate_b.reached.wait(10)
        return real_read(path)

    monkeypatch.setattr(atomic_io, "_read_format", read_format)
    a = _writer(target, "A", errors)
    a.start()
    a.join(10)
    assert len(reads) >= gap and errors == [] and _writer_of(target) == "A"
    gate_b.release.set()
    b.join(10)
    assert errors == [] and _writer_of(target) == "B" and os.listdir(tmp_path) == ["art"]

# ---- the shared output check --------------------------------------------------------------------------------

def test_an_output_may_not_be_lie_in_or_hold_an_input(tmp_path):
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "scene.json").write_text("{}")
    (tmp_path / "x.pt").write_bytes(b"ckpt")
    (tmp_path / "link.json").symlink_to(scene / "scene.json")
    inputs = [("--scene", str(scene)), ("--ckpt", str(tmp_path / "x.pt"))]
    cases = {scene / "scene.json": f"lies inside the input --scene {scene}; refusing to overwrite an input",
             tmp_path / "x.pt": f"is the input --ckpt {tmp_path / 'x.pt'}; refusing to overwrite an input",
             tmp_path / "link.json": f"lies inside the input --scene {scene}; refusing to overwrite an input"}
    for out, problem in cases.items():
        with pytest.raises(InputError) as e:
            check_output(out, "--out", inputs=inputs)
        assert e.value.problem == problem
    with pytest.raises(InputError) as e:
        check_output(tmp_path, "--out", kind="dir", inputs=inputs, force=True)
    assert e.value.problem == f"holds the input --scene {scene}; replacing it would destroy that input"
    assert check_output(tmp_path / "tracks.json", "--out", inputs=inputs) == tmp_path / "tracks.json"


def test_the_dir_output_check_recognises_its_own_outputs(tmp_path):
    own = ("out.json", "startrack.test/1")
    (tmp_path / "mine").mkdir()
    _write_output(tmp_path / "mine", "earlier", fmt="startrack.test/2")
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "notes.txt").write_text("x")
    (tmp_path / "empty").mkdir()
    assert check_output(tmp_path / "mine", "--out", kind="dir", own=own) == tmp_path / "mine"
    assert check_output(tmp_path / "empty", "--out", kind="dir", own=own) == tmp_path / "empty"
    with pytest.raises(InputError) as e:
        check_output(tmp_path / "user", "--out", kind="dir", own=own)
    assert e.value.problem == ("exists and is not a directory this command wrote (no out.json of format "
                               "startrack.test); pass --force to replace it")
    assert check_output(tmp_path / "user", "--out", kind="dir", own=own, force=True) == tmp_path / "user"
    with pytest.raises(InputError) as e:
        check_output(tmp_path / "mine", "--out", kind="dir", own=own, strict=True)
    assert e.value.problem == "already exists; pass --force to replace it"
    with pytest.raises(InputError) as e:
        check_output(tmp_path / "user", "--out", kind="dir", own=own, strict=True, force=True)
    assert e.value.problem.endswith("refusing to replace it, even with --force")
