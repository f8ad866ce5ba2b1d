"""Parallel decoding and prefetch on a real synthetic scene: the same bytes and the same tracks as the serial
path, and a bad image still stops the loop at its own frame with its one-line error (shipped model, onnxruntime)."""

from pathlib import Path

import numpy as np
import pytest
from damage import corrupt_jpeg

from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from runtime.tracking.preprocess import preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene

SHIPPED = Path(__file__).resolve().parents[3] / "artifacts" / "tiny"
LOW = TrackerThresholds(birth=0.1, keep=0.1)  # boxes in every frame, so equal results say something


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """Three frames at nuScenes' aspect, 800x450 JPEGs: decoding and an INTER_AREA resize to the model size."""
    return write_scene(tmp_path_factory.mktemp("synth"), 0, 0, 3, 800, 450)


@pytest.fixture(scope="module")
def graphs():
    return OrtGraphs(SHIPPED, threads=1)


@pytest.mark.parametrize("size", [(352, 192), (800, 450)])
def test_parallel_decoding_gives_the_serial_bytes(scene_dir, size):
    scene = read_scene(scene_dir)
    config = {"num_cams": 6, "image_width": size[0], "image_height": size[1]}
    for frame in scene.frames:
        serial, proj = preprocess_frame(scene, frame, config, threads=1)
        for threads in (2, 6):
            images, proj2 = preprocess_frame(scene, frame, config, threads=threads)
            assert images.dtype == serial.dtype and np.array_equal(images, serial)
            assert np.array_equal(proj2, proj)
    assert serial.shape == (6, size[1], size[0], 3) and serial.std() > 10  # real pictures, not a constant


def test_prefetch_gives_the_same_tracks(scene_dir, graphs):
    scene = read_scene(scene_dir)
    on = track_scene(graphs, scene, LOW, progress=False, prefetch=True)
    off = track_scene(graphs, scene, LOW, progress=False, prefetch=False)
    assert list(on) == [f.token for f in scene.frames] and all(on.values())
    assert on == off


@pytest.mark.parametrize("prefetch", [True, False])
def test_a_corrupt_image_in_frame_2_stops_at_frame_2_with_its_error(tmp_path, graphs, capfd, prefetch):
    root = write_scene(tmp_path, 1, 0, 4, 352, 192)
    scene = read_scene(root)
    bad = scene.image_path(scene.frames[2], "CAM_BACK")
    corrupt_jpeg(bad)
    scene = read_scene(root)
    backbone_calls = []
    with pytest.raises(InputError) as e:
        track_scene(graphs, scene, LOW, progress=False, prefetch=prefetch,
                    recorder=lambda graph, inputs, outputs: backbone_calls.append(graph == "backbone"))
    assert e.value.file == str(bad) and e.value.field == "frames[2].images.CAM_BACK"
    assert e.value.problem.startswith("image data is corrupt (Corrupt JPEG data:")
    assert sum(backbone_calls) == 2  # frames 0 and 1 were tracked, frame 3 never was
    assert capfd.readouterr().err == ""  # libjpeg's own line stays in the error


def test_a_line_written_to_stderr_while_a_frame_decodes_is_kept(scene_dir, capfd, monkeypatch):
    """The V images of a frame decode under one capture of fd 2; a line someone else writes there meanwhile (the
    tracker's warning from the main thread while the next frame is prefetched) reaches stderr all the same, and
    the images are still the serial bytes. The real decoder runs; the wrapper only writes the line once."""
    import os
    import threading

    import cv2

    scene = read_scene(scene_dir)
    config = {"num_cams": 6, "image_width": 352, "image_height": 192}
    serial = preprocess_frame(scene, scene.frames[0], config, threads=1)[0]
    real, said, lock = cv2.imdecode, [], threading.Lock()

    def imdecode(buf, flags):
        with lock:  # two decode threads may arrive at once: exactly one of them writes the line
            first = not said
            said.append(True)
        if first:
            os.write(2, b"warning: from another thread\n")
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", imdecode)
    images, _ = preprocess_frame(scene, scene.frames[0], config, threads=2)
    assert np.array_equal(images, serial)
    assert capfd.readouterr().err == "warning: from another thread\n"
