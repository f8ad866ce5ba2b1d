"""The command line's outputs: `--out` never replaces a FIFO, a directory it did not write or an input; bad
paths and options are one line with exit code 2; SIGTERM leaves no temp folder; progress shows in a log."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest
from click.testing import CliRunner

import runtime.core.progress
from runtime.cli.main import main

ROOT = Path(__file__).resolve().parents[3]
SMALL = ["--width", "64", "--height", "36"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="startrack")


def one_line_error(r, expected: str):
    assert r.exit_code == 2, r.output
    assert r.stderr == f"error: {expected}\n"
    assert r.stdout == ""


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    r = run("synth", "--out", root, "--frames", "1", *SMALL)
    assert r.exit_code == 0, r.output
    return root


@pytest.fixture
def scene(scenes, tmp_path):
    """A private copy of the one-frame synthetic scene (tests may try to overwrite its files)."""
    return Path(shutil.copytree(scenes / "synth-s0-000", tmp_path / "synth-s0-000"))


# ---- what --out may replace ---------------------------------------------------------------------------------

def test_a_file_output_never_replaces_a_fifo(scene, tmp_path):
    fifo = tmp_path / "gt.json"
    os.mkfifo(fifo)
    one_line_error(run("gt-tracks", "--scenes", scene, "--out", fifo),
                   f"{fifo}: --out: is a FIFO; only a regular file is replaced")
    assert fifo.is_fifo()


@pytest.mark.parametrize("bad, problem", [
    ("", "is empty; expected a path"),
    ("a\0b.json", "holds a NUL byte"),
    ("\udcff.json", "is not valid UTF-8 (it holds a lone surrogate)"),
    ("x" * 300 + ".json", "holds a name of 305 bytes; a name has at most 255"),
])
def test_paths_that_are_not_paths_are_refused_as_the_option_is_parsed(scene, bad, problem):
    one_line_error(run("gt-tracks", "--scenes", scene, "--out", bad),
                   f"startrack gt-tracks: Invalid value for '--out': {problem}")


def test_outputs_at_a_directory_under_a_file_or_under_proc_are_refused(scene, tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    cases = {tmp_path: "is a directory; expected a file name",
             tmp_path / "notes.txt" / "gt.json": f"lies under {tmp_path / 'notes.txt'}, which is a regular file, "
                                                 "not a directory",
             "/proc/gt.json": "lies under /proc, a kernel file system; choose a path on a disk"}
    for out, problem in cases.items():
        one_line_error(run("gt-tracks", "--scenes", scene, "--out", out), f"{out}: --out: {problem}")
    assert sorted(os.listdir(tmp_path)) == ["notes.txt", "synth-s0-000"]


# ---- --out naming an input ----------------------------------------------------------------------------------

def test_an_output_may_not_overwrite_the_scene_it_reads(scene):
    before = (scene / "scene.json").read_bytes()
    one_line_error(run("gt-tracks", "--scenes", scene, "--out", scene / "scene.json"),
                   f"{scene / 'scene.json'}: --out: lies inside the input --scenes {scene}; "
                   "refusing to overwrite an input")
    assert (scene / "scene.json").read_bytes() == before


def test_eval_out_may_not_be_its_results(tmp_path):
    results = tmp_path / "tracks.json"
    results.write_text('{"meta": {}, "results": {}}')
    one_line_error(run("eval", "--results", results, "--scenes", tmp_path / "s", "--out", results),
                   f"{results}: --out: is the input --results {results}; refusing to overwrite an input")
    assert results.read_text() == '{"meta": {}, "results": {}}'


def test_infer_and_track_may_not_overwrite_their_model(tmp_path):
    (tmp_path / "art").mkdir()
    (tmp_path / "art" / "manifest.json").write_text("{}")
    (tmp_path / "x.pt").write_bytes(b"weights")
    manifest = tmp_path / "art" / "manifest.json"
    art, ckpt = tmp_path / "art", tmp_path / "x.pt"
    one_line_error(run("infer", "--onnx", art, "--scene", tmp_path / "s", "--out", manifest),
                   f"{manifest}: --out: lies inside the input --onnx {art}; refusing to overwrite an input")
    one_line_error(run("track", "--ckpt", ckpt, "--scene", tmp_path / "s", "--out", ckpt),
                   f"{ckpt}: --out: is the input --ckpt {ckpt}; refusing to overwrite an input")
    assert manifest.read_text() == "{}" and (tmp_path / "x.pt").read_bytes() == b"weights"


def test_a_directory_output_may_not_hold_an_input(tmp_path):
    (tmp_path / "x.pt").write_bytes(b"weights")
    one_line_error(run("export", "--ckpt", tmp_path / "x.pt", "--out", tmp_path, "--force"),
                   f"{tmp_path}: --out: holds the input --ckpt {tmp_path / 'x.pt'}; "
                   "replacing it would destroy that input")
    assert os.listdir(tmp_path) == ["x.pt"]


# ---- directory outputs and --force --------------------------------------------------------------------------

def test_synth_never_replaces_an_existing_scene_without_force(tmp_path):
    r = run("synth", "--out", tmp_path, "--frames", "1", *SMALL)
    assert r.exit_code == 0, r.output
    (tmp_path / "synth-s0-000" / "notes.txt").write_text("mine")
    one_line_error(run("synth", "--out", tmp_path, "--frames", "1", *SMALL),
                   f"{tmp_path / 'synth-s0-000'}: --out: already exists; pass --force to replace it")
    assert (tmp_path / "synth-s0-000" / "notes.txt").read_text() == "mine"
    r = run("synth", "--out", tmp_path, "--frames", "1", *SMALL, "--force")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "synth-s0-000").iterdir()) == [
        "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT",
        "annotations.json", "scene.json"]
    assert os.listdir(tmp_path) == ["synth-s0-000"]


def test_synth_force_replaces_only_a_scene_it_wrote(tmp_path):
    (tmp_path / "synth-s0-000").mkdir()
    (tmp_path / "synth-s0-000" / "notes.txt").write_text("mine")
    one_line_error(run("synth", "--out", tmp_path, "--frames", "1", *SMALL, "--force"),
                   f"{tmp_path / 'synth-s0-000'}: --out: exists and is not a directory this command wrote "
                   "(no scene.json of format startrack.scene); refusing to replace it, even with --force")
    assert os.listdir(tmp_path / "synth-s0-000") == ["notes.txt"]


def test_import_nuscenes_needs_force_for_a_directory_it_did_not_write(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    args = ["import-nuscenes", "--dataroot", tmp_path / "nuscenes", "--version", "v1.0-mini", "--scene", "scene-1",
            "--out", tmp_path / "out"]
    one_line_error(run(*args), f"{tmp_path / 'out'}: --out: exists and is not a directory this command wrote "
                               "(no scene.json of format startrack.scene); pass --force to replace it")
    # with --force the output check passes, and the missing tables are what is refused next
    one_line_error(run(*args, "--force"), f"{tmp_path / 'nuscenes' / 'v1.0-mini'}: version: no nuScenes tables here "
                                          f"(expected {tmp_path / 'nuscenes' / 'v1.0-mini' / 'scene.json'})")
    assert os.listdir(tmp_path / "out") == ["notes.txt"]


# ---- SIGTERM ------------------------------------------------------------------------------------------------

def test_sigterm_removes_the_temp_folder_of_the_scene_being_written(tmp_path):
    out = tmp_path / "scenes"
    p = subprocess.Popen([sys.executable, "-m", "runtime", "synth", "--out", str(out), "--frames", "300", *SMALL],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out.is_dir() and any(n.startswith(f".synth-s0-000.{p.pid}.") for n in os.listdir(out))):
            assert p.poll() is None and time.monotonic() < deadline, "synth never started writing"
            time.sleep(0.02)
        p.send_signal(signal.SIGTERM)
        _, stderr = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 128 + signal.SIGTERM
    assert stderr.splitlines()[-1] == "terminated" and "Traceback" not in stderr
    assert os.listdir(out) == []


def test_synth_removes_a_dead_writers_temp_folder_but_not_a_live_ones(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        for pid in (live.pid, dead.pid):
            (tmp_path / f".synth-s0-000.{pid}.abcd_123").mkdir()
            (tmp_path / f".synth-s0-000.{pid}.abcd_123" / "CAM_FRONT.jpg").write_bytes(b"half")
        r = run("synth", "--out", tmp_path, "--frames", "1", *SMALL)
        assert r.exit_code == 0, r.output
        assert sorted(os.listdir(tmp_path)) == [f".synth-s0-000.{live.pid}.abcd_123", "synth-s0-000"]
    finally:
        live.kill()
        live.wait()


# ---- command-line polish ------------------------------------------------------------------------------------

def test_threshold_errors_name_the_option(tmp_path):
    one_line_error(run("infer", "--onnx", tmp_path / "art", "--scene", tmp_path / "s", "--out", tmp_path / "t.json",
                       "--birth", "1.5"), "<command line>: --birth: expected a score in [0, 1], got 1.5")
    one_line_error(run("track", "--ckpt", tmp_path / "x.pt", "--scene", tmp_path / "s", "--out", tmp_path / "t.json",
                       "--keep", "nan"), "<command line>: --keep: expected a score in [0, 1], got nan")
    one_line_error(run("infer", "--onnx", tmp_path / "art", "--scene", tmp_path / "s", "--out", tmp_path / "t.json",
                       "--max-misses", "0"), "<command line>: --max-misses: expected an integer >= 1, got 0")
    one_line_error(run("track", "--ckpt", tmp_path / "x.pt", "--scene", tmp_path / "s", "--out", tmp_path / "t.json",
                       "--nms-radius", "-1"), "<command line>: --nms-radius: expected metres from 0 to 100, got -1")
    one_line_error(run("export", "--ckpt", tmp_path / "x.pt", "--out", tmp_path / "art", "--nms-radius", "nan"),
                   "<command line>: --nms-radius: expected metres from 0 to 100, got nan")
    for command in (["infer", "--onnx", tmp_path / "art", "--scene", tmp_path / "s", "--out", tmp_path / "t.json"],
                    ["track", "--ckpt", tmp_path / "x.pt", "--scene", tmp_path / "s", "--out", tmp_path / "t.json"],
                    ["export", "--ckpt", tmp_path / "x.pt", "--out", tmp_path / "art"]):
        for bad in ("-1", "nan", "inf"):
            one_line_error(run(*command, "--score-range-scale", bad),
                           f"<command line>: --score-range-scale: expected metres from 0 to 10000, got {bad}")


def test_a_path_with_a_newline_or_an_escape_sequence_still_gives_one_printable_line(tmp_path):
    """The error names the user's path as given; its control characters are escaped, so a terminal shows one
    line and a log parser reads one record."""
    bad = tmp_path / "no\nsuch\x1b[2Jscene"
    r = run("eval", "--results", tmp_path / "r.json", "--scenes", bad)
    assert r.exit_code == 2 and r.stdout == ""
    line = r.stderr[:-1]
    assert r.stderr.endswith("\n") and line.isprintable() and "no\\nsuch\\x1b[2Jscene" in line, r.stderr


def test_progress_in_a_log_prints_lines_and_one_scene_is_singular(tmp_path, monkeypatch):
    monkeypatch.setattr(runtime.core.progress, "LOG_SECONDS", float("inf"))  # lines by percentage only
    r = run("synth", "--out", tmp_path, "--frames", "4", *SMALL)
    assert r.exit_code == 0, r.output
    assert r.stderr == "synth: 1/4 (25%)\nsynth: 2/4 (50%)\nsynth: 3/4 (75%)\nsynth: 4/4 (100%)\n"
    assert r.stdout == f"wrote 1 scene to {tmp_path}: synth-s0-000\n"


def test_progress_lines_come_every_ten_percent(monkeypatch, capsys):
    monkeypatch.setattr(runtime.core.progress, "LOG_SECONDS", float("inf"))
    with runtime.core.progress.progressbar(length=40, label="eager loop") as bar:
        for _ in range(40):
            bar.update(1)
    err = capsys.readouterr().err.splitlines()
    assert err == [f"eager loop: {4 * k}/40 ({10 * k}%)" for k in range(1, 11)]


def test_version():
    r = run("--version")
    assert r.exit_code == 0 and r.output == f"startrack, version {version('startrack')}\n"
