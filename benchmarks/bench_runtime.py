"""Per-frame tracker time, eager torch vs onnxruntime, on the same preprocessed frames (not a test).

For each preset: a seeded untrained model (final class bias raised so tracks exist and the LMM and track
embedding run), exported to a temp dir, one synthetic scene (`startrack synth`) at the model's input size;
each backend's Tracker.step runs over one warm-up frame and then --frames timed frames. Prints the
medians and the ratio eager / onnxruntime. One run; the paper preset at a reduced input size by default.

    python benchmarks/bench_runtime.py [--presets tiny paper] [--paper-size 450x800] [--frames 10] [--threads N]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.artifacts import export_model  # noqa: E402
from runtime.model_config import preset  # noqa: E402
from runtime.ort_graphs import OrtGraphs  # noqa: E402
from runtime.preprocess import preprocess_frame  # noqa: E402
from runtime.scene import read_scene  # noqa: E402
from runtime.tracker import Tracker  # noqa: E402
from startrack_model.builder import build_model  # noqa: E402
from startrack_model.eager_graphs import EagerGraphs  # noqa: E402

CLASS_BIAS = -1.5  # scores of the untrained model near birth/keep, so the track count T is not always 0


def time_backend(graphs, frames) -> tuple[list[float], list[int]]:
    """Seconds of Tracker.step per frame (warm-up frame excluded) and the track count entering each frame."""
    tracker = Tracker(graphs)
    seconds, tracks = [], []
    for i, (frame, images, ego_to_img) in enumerate(frames):
        tracks.append(len(tracker.tracks))
        start = time.perf_counter()
        tracker.step(images, ego_to_img, frame.ego_to_world, frame.timestamp_us, frame.token)
        seconds.append(time.perf_counter() - start)
    return seconds[1:], tracks[1:]


def bench(name: str, size: tuple[int, int] | None, n_frames: int, threads: int | None, work: Path) -> dict:
    cfg = preset(name)
    if size is not None:
        cfg = dataclasses.replace(cfg, image_height=size[0], image_width=size[1])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():
        model.decoder.heads[-1].cls_branch[-1].bias.fill_(CLASS_BIAS)
    artifacts = work / f"{name}-artifacts"
    start = time.perf_counter()
    export_model(model, cfg, "0" * 64, artifacts)
    export_s = time.perf_counter() - start
    subprocess.run([sys.executable, "-m", "runtime", "synth", "--out", str(work / f"{name}-scenes"), "--frames",
                    str(n_frames + 1), "--width", str(cfg.image_width), "--height", str(cfg.image_height)],
                   cwd=ROOT, check=True, capture_output=True)
    scene = read_scene(next((work / f"{name}-scenes").iterdir()))
    frames = [(f, *preprocess_frame(scene, f, cfg.to_dict())) for f in scene.frames]
    if threads is not None:
        torch.set_num_threads(threads)
    eager_s, eager_t = time_backend(EagerGraphs(model), frames)
    onnx_s, onnx_t = time_backend(OrtGraphs(artifacts, threads=threads), frames)
    return {"preset": name, "input": f"{cfg.image_height}x{cfg.image_width}", "export_s": export_s,
            "eager_median_s": statistics.median(eager_s), "onnx_median_s": statistics.median(onnx_s),
            "ratio": statistics.median(eager_s) / statistics.median(onnx_s),
            "tracks": (min(eager_t), max(eager_t)), "same_tracks": eager_t == onnx_t}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    p.add_argument("--paper-size", default="450x800", help="HxW for the paper preset ('full' for 900x1600)")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--threads", type=int, default=None, help="torch and onnxruntime intra-op threads")
    args = p.parse_args()
    warnings.simplefilter("ignore")  # the exporter's deprecation chatter
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    paper_size = None if args.paper_size == "full" else tuple(int(x) for x in args.paper_size.split("x"))
    print(f"torch {torch.__version__} threads {args.threads or torch.get_num_threads()}, {args.frames} frames, "
          "median of Tracker.step (backbone + decoder + lmm + track embedding + lifecycle)")
    with tempfile.TemporaryDirectory(prefix="startrack-bench-") as tmp:
        for name in args.presets:
            r = bench(name, paper_size if name == "paper" else None, args.frames, args.threads, Path(tmp))
            print(f"{r['preset']:<6} {r['input']:>9}  eager {r['eager_median_s'] * 1e3:8.1f} ms  onnxruntime "
                  f"{r['onnx_median_s'] * 1e3:8.1f} ms  eager/onnx {r['ratio']:.2f}x  T {r['tracks'][0]}-"
                  f"{r['tracks'][1]} (same in both: {r['same_tracks']})  export {r['export_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
