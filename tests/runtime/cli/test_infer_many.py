"""`startrack infer --scenes` with jobs and shards, and `startrack merge`: one submission for a whole split, the
same bytes however it is split up, on the shipped model (onnxruntime only)."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from damage import corrupt_jpeg

from runtime.cli.infer import parse_shard, shard_of
from runtime.core.errors import InputError
from runtime.evaluation.submission import DEFAULT_META, write_submission
from runtime.scenes.synth import write_scene

SHIPPED = Path(__file__).resolve().parents[3] / "artifacts" / "tiny"
LOW = ["--birth", "0.1", "--keep", "0.1"]  # boxes in every frame, so the bytes say something


def startrack(*args):
    return subprocess.run([sys.executable, "-m", "runtime", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("split")
    for i in range(3):
        write_scene(root, 5, i, 2, 352, 192)
    return root


def digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_jobs_and_merged_shards_give_the_bytes_of_one_run(split, tmp_path):
    one = ["infer", "--onnx", SHIPPED, "--scenes", split, "--threads", "1", *LOW]
    assert startrack(*one, "--out", tmp_path / "all.json").returncode == 0
    r = startrack(*one, "--out", tmp_path / "jobs.json", "--jobs", "2", "--oversubscribe")
    assert r.returncode == 0, r.stderr
    for i in range(2):
        r = startrack(*one, "--out", tmp_path / f"shard{i}.json", "--shard", f"{i}/2")
        assert r.returncode == 0, r.stderr
    r = startrack("merge", tmp_path / "shard1.json", tmp_path / "shard0.json", "--out", tmp_path / "merged.json")
    assert r.returncode == 0, r.stderr
    whole = json.loads((tmp_path / "all.json").read_text())["results"]
    assert len(whole) == 6 and all(whole.values())  # 3 scenes x 2 frames, boxes in each
    assert len(json.loads((tmp_path / "shard0.json").read_text())["results"]) == 4  # scenes 0 and 2
    assert digest(tmp_path / "all.json") == digest(tmp_path / "jobs.json") == digest(tmp_path / "merged.json")
    assert "scenes: 3/3 (100%)" in startrack(*one, "--out", tmp_path / "again.json").stderr  # progress per scene


def test_merge_refuses_a_frame_in_two_files_in_one_line(split, tmp_path):
    base = ["infer", "--onnx", SHIPPED, "--scenes", split, "--threads", "1", *LOW, "--shard", "0/2"]
    assert startrack(*base, "--out", tmp_path / "a.json").returncode == 0
    r = startrack("merge", tmp_path / "a.json", tmp_path / "a.json", "--out", tmp_path / "m.json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "frame also in" in r.stderr, r.stderr
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("args,option", [
    (["--shard", "2/2"], "--shard"), (["--shard", "a/b"], "--shard"),
    (["--jobs", "2", "--threads", str((os.cpu_count() or 1) + 1)], "--threads"),
])
def test_bad_split_options_are_one_line(split, tmp_path, args, option):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", split, "--out", tmp_path / "x.json", *args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and option in r.stderr, r.stderr
    assert not (tmp_path / "x.json").exists()


def test_jobs_need_scenes_and_scene_excludes_scenes(split, tmp_path):
    scene = next(split.iterdir())
    for args in (["--scene", scene, "--jobs", "2"], ["--scene", scene, "--scenes", split], []):
        r = startrack("infer", "--onnx", SHIPPED, "--out", tmp_path / "x.json", *args)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, (args, r.stderr)


def test_shards_are_disjoint_and_cover_the_split():
    scenes = [Path(f"s/{c}") for c in "edcbag"]
    parts = [shard_of(scenes, (i, 4)) for i in range(4)]
    assert sorted(p for part in parts for p in part) == sorted(scenes)
    assert parts[0] == [Path("s/a"), Path("s/e")] and parts[3] == [Path("s/d")]
    assert parse_shard(None) == (0, 1) and parse_shard("3/4") == (3, 4)
    with pytest.raises(InputError):
        parse_shard("4/4")


def test_a_broken_scene_in_a_pool_of_jobs_is_the_line_of_one_job(split, tmp_path):
    broken = tmp_path / "split"
    shutil.copytree(split, broken)
    scene = sorted(broken.iterdir())[1]
    image = sorted(scene.rglob("*.jpg"))[0]
    corrupt_jpeg(image)
    lines = {}
    for jobs in ("1", "2"):
        r = startrack("infer", "--onnx", SHIPPED, "--scenes", broken, "--threads", "1", "--oversubscribe",
                      "--jobs", jobs, "--out", tmp_path / f"x{jobs}.json")
        told = [line for line in r.stderr.splitlines() if not line.startswith("scenes: ")]  # less the progress
        assert r.returncode == 2 and len(told) == 1, r.stderr
        lines[jobs] = told[0]
        assert not (tmp_path / f"x{jobs}.json").exists()
    assert lines["2"] == lines["1"] and lines["1"].startswith(f"error: {image}: frames[0].images.")


def test_a_shard_without_a_scene_is_refused(split, tmp_path):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", split, "--shard", "5/10", "--out", tmp_path / "x.json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "--shard: shard 5/10 holds no scene: there are 3" in r.stderr
    assert not (tmp_path / "x.json").exists()


def test_merge_refuses_parts_whose_meta_differ(tmp_path):
    write_submission(tmp_path / "a.json", {"t1": []})
    write_submission(tmp_path / "b.json", {"t2": []}, meta={**DEFAULT_META, "use_lidar": True})
    r = startrack("merge", tmp_path / "a.json", tmp_path / "b.json", "--out", tmp_path / "m.json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"{tmp_path / 'b.json'}: meta.use_lidar: True here but False in {tmp_path / 'a.json'}" in r.stderr
    assert not (tmp_path / "m.json").exists()
    write_submission(tmp_path / "c.json", {"t3": []})
    assert startrack("merge", tmp_path / "a.json", tmp_path / "c.json", "--out", tmp_path / "m.json").returncode == 0


# --decode: reduced by default, exact on request, the same in one process or a pool

@pytest.fixture(scope="module")
def large_split(tmp_path_factory):
    """Scenes at exactly twice the model input (704x384), where the reduced and the exact decode differ."""
    root = tmp_path_factory.mktemp("large_split")
    for i in range(2):
        write_scene(root, 5, i, 2, 704, 384)
    return root


def infer_digest(split, out, *extra):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", split, "--out", out, *LOW, *extra)
    assert r.returncode == 0, r.stderr
    return digest(out)


def test_reduced_decode_is_the_default_exact_differs_and_a_pool_decodes_as_one_process(large_split, tmp_path):
    default = infer_digest(large_split, tmp_path / "default.json")
    assert infer_digest(large_split, tmp_path / "reduced.json", "--decode", "reduced") == default
    exact = infer_digest(large_split, tmp_path / "exact.json", "--decode", "exact")
    assert exact != default
    pool = infer_digest(large_split, tmp_path / "exact2.json", "--decode", "exact", "--jobs", "2", "--threads", "1")
    assert pool == exact
    boxes = json.loads((tmp_path / "exact.json").read_text())["results"]
    assert len(boxes) == 4 and all(boxes.values())


def test_an_unknown_decode_is_refused_with_exit_2(large_split, tmp_path):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", large_split, "--out", tmp_path / "x.json", "--decode", "fast")
    assert r.returncode == 2 and "'fast' is not one of 'reduced', 'exact'" in r.stderr
    assert not (tmp_path / "x.json").exists()
