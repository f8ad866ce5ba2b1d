"""Identical runs write identical bytes. The cause of the old differences, pinned deterministically: numpy's float64
arctan2 has a SIMD loop and the C library's, which differ in the last bit, and it takes the second whenever its
output buffer lies within the address span of a strided input (box[:, 6]); where the output lands depended on the
heap. Here numpy's own allocation cache puts the output where each loop runs; every placement must give the same
bits."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from artifact_builders import ROOT, TINY, make_scene, shared_tiny  # noqa: E402

from runtime.core import geometry as g  # noqa: E402
from runtime.tracking.world_boxes import decoded_to_world  # noqa: E402

POSE = g.make_transform(g.yaw_to_matrix(0.3), [100.0, -40.0, 2.0])


def hard_yaws(n: int) -> np.ndarray:
    """n headings on which numpy's two float64 arctan2 loops disagree, on machines that have both (AVX512 builds;
    elsewhere any n). Each loop is chosen by where the output lies: apart from the input (SIMD), or interleaved
    with it, inside its span (the C library's)."""
    yaw = np.random.default_rng(0).uniform(-np.pi, np.pi, 4000)
    s, c = np.sin(yaw), np.cos(yaw)
    simd = np.arctan2(s, c)
    span = np.zeros(2 * len(yaw))
    span[0::2] = s
    libm = np.arctan2(span[0::2], c, out=span[1::2])  # the output interleaved with the input: the C loop
    differ = yaw[simd != libm]
    return (differ if len(differ) >= n else yaw)[:n]


def boxes(yaw: np.ndarray) -> np.ndarray:
    out = np.zeros((len(yaw), 10))  # [N, 10] box codes
    out[:, 0], out[:, 1], out[:, 2] = np.arange(len(yaw)), -2.0 * np.arange(len(yaw)), 0.5
    out[:, 3:6] = np.log([1.9, 4.5, 1.6])
    out[:, 6], out[:, 7] = np.sin(yaw), np.cos(yaw)
    out[:, 8:10] = [3.0, -1.0]
    return out


def with_next_output(values: np.ndarray, adjacent: bool, keep: list) -> np.ndarray:
    """A copy of values [N, 10] such that numpy's next allocation of N float64 (the yaw's) lies right after it
    (adjacent) or away from it. numpy reuses the block it freed last of a size; glibc puts blocks allocated one
    after the other side by side. Best effort: elsewhere the placement may not happen, and the test still holds."""
    n = len(values)
    for _ in range(1000):
        box, block = np.empty((n, 10)), np.empty(n)
        gap = block.ctypes.data - (box.ctypes.data + box.nbytes)  # the span of box[:, 6] ends 48 bytes past box
        if (0 <= gap <= 48) if adjacent else not (0 <= gap <= 64):
            break
        keep.append((box, block))  # alive, so that the next try gets other blocks
    box[:] = values
    keep.extend(np.empty(n) for _ in range(8))  # numpy's cache of this size is empty now...
    del block  # ...but for this one, which the next allocation of n float64 takes
    return box


def world(box: np.ndarray) -> list[bytes]:
    center, size, yaw, velocity = decoded_to_world(box, POSE)
    return [a.tobytes() for a in (center, size, yaw, velocity, g.yaw_to_quat(yaw))]


# n = 1 is left out: numpy gives a one-element operand stride 0, so its span is empty and the C loop never runs
@pytest.mark.parametrize("n", range(2, 18))
def test_world_boxes_do_not_depend_on_where_numpy_puts_the_output(n):
    values = boxes(hard_yaws(n))
    keep = []
    compact = world(with_next_output(values, adjacent=False, keep=keep))
    assert world(with_next_output(values, adjacent=True, keep=keep)) == compact
    big = np.zeros((n + 1, 11))
    big[1:, 1:] = values  # a view at an offset of one row and one column, rows 88 bytes apart
    assert world(big[1:, 1:]) == compact
    for i in range(n):  # each box alone gives the same bits as in the batch
        single = world(values[i:i + 1].copy())
        batch = [np.frombuffer(b, np.float64).reshape(n, -1)[i].tobytes() for b in compact]
        assert single == batch


def test_yaw_is_the_c_librarys_atan2_value_by_value():
    y, x = np.random.default_rng(1).normal(size=(2, 37))
    expected = [math.atan2(a, b) for a, b in zip(y, x)]
    assert g.atan2(y, x).tolist() == expected
    assert g.atan2(y[::3], x[::3]).tolist() == expected[::3]
    assert g.atan2(np.array([[0.0, -0.0], [1.0, np.inf]]), 1.0).tolist() == [[0.0, -0.0], [math.pi / 4, math.pi / 2]]


@pytest.fixture(scope="module")
def artifacts_and_scene(tmp_path_factory):
    _, artifacts, _ = shared_tiny(tmp_path_factory)
    scene = make_scene(tmp_path_factory.mktemp("det") / "scene", TINY, frames=4)
    return artifacts, scene.root


def test_five_infer_runs_write_identical_bytes_with_boxes_present(artifacts_and_scene, tmp_path):
    # Separate processes, as a user runs it: the old differences came with the heap of a fresh process.
    artifacts, scene = artifacts_and_scene
    outs = [tmp_path / f"run{i}.json" for i in range(5)]
    runs = [subprocess.Popen([sys.executable, "-m", "runtime", "infer", "--onnx", str(artifacts), "--scene", str(scene),
                              "--out", str(out), "--birth", "0", "--keep", "0", "--threads", "1"],  # all kept
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for out in outs]
    for run in runs:
        _, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
    results = json.loads(outs[0].read_text())["results"]
    assert [len(b) for b in results.values()] == [20, 40, 60, 80]  # every query is born, none removed
    assert len({out.read_bytes() for out in outs}) == 1
