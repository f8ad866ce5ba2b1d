"""The published DETR3D architecture's speed (not a test): Tracker.step of the detr3d_r101 preset in eager torch
and in onnxruntime, at 1600x900 and 800x450, and the share of it that its 26 deformable convolutions take.

The model is untrained (seeded, DCN offsets of a few pixels, class bias raised so that tracks exist): its speed
does not depend on its weights. One synthetic scene at the model's input size; medians over the frames after the
first. The DCN share: eager, forward hooks around every ModulatedDeformConv2d during the timed steps; onnxruntime,
the backbone session's own profile (DeformConv nodes' time over all nodes' time) on one frame, times the
backbone's share of Tracker.step.

    python benchmarks/bench_published.py [--sizes 900x1600 450x800] [--frames 3] [--threads N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_runtime import PUBLISHED, TimedGraphs, export, untrained  # noqa: E402

from runtime.scenes.reader import read_scene  # noqa: E402
from runtime.tracking.preprocess import model_to_world, preprocess_frame  # noqa: E402
from runtime.tracking.tracker import Tracker  # noqa: E402


class DcnClock:
    """Wall seconds spent inside every ModulatedDeformConv2d of a model while `running` is set."""

    def __init__(self, model):
        from startrack_model.dcn import ModulatedDeformConv2d

        self.seconds, self.running, self._start = 0.0, False, {}
        self.layers = [m for m in model.modules() if isinstance(m, ModulatedDeformConv2d)]
        for m in self.layers:
            m.register_forward_pre_hook(self._enter)
            m.register_forward_hook(self._leave)

    def _enter(self, module, args):
        self._start[id(module)] = time.perf_counter()

    def _leave(self, module, args, out):
        if self.running:
            self.seconds += time.perf_counter() - self._start.pop(id(module))


def steps(graphs, frames, clock: DcnClock | None = None) -> dict:
    """Tracker.step per frame (the first is warm-up): medians of the step, the backbone and (with clock) the
    deformable convolutions, in seconds."""
    timed = TimedGraphs(graphs)
    tracker = Tracker(timed)
    step_s, dcn_s = [], []
    for i, (frame, images, model_to_img, pose) in enumerate(frames):
        if clock is not None:
            clock.running, clock.seconds = i > 0, 0.0
        start = time.perf_counter()
        tracker.step(images, model_to_img, pose, frame.timestamp_us, frame.token)
        if i > 0:
            step_s.append(time.perf_counter() - start)
            if clock is not None:
                dcn_s.append(clock.seconds)
    backbone_s = [s for graph, _, s in timed.calls if graph == "backbone"][1:]
    out = {"step_s": statistics.median(step_s), "backbone_s": statistics.median(backbone_s),
           "tracks": len(tracker.tracks)}
    if clock is not None:
        out["dcn_s"] = statistics.median(dcn_s)
    return out


def ort_dcn_share(artifacts: Path, images, threads: int | None) -> float:
    """DeformConv nodes' share of the backbone session's node time, from onnxruntime's profiler (one run after a
    warm-up run)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.enable_profiling = True
    opts.profile_file_prefix = str(artifacts / "profile")
    if threads is not None:
        opts.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(artifacts / "backbone.onnx"), sess_options=opts,
                                providers=["CPUExecutionProvider"])
    sess.run(None, {"images": images})
    sess.run(None, {"images": images})
    events = json.loads(Path(sess.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time")]
    last_run = nodes[len(nodes) // 2:]  # the second of the two runs
    total = sum(e["dur"] for e in last_run)
    dcn = sum(e["dur"] for e in last_run if e.get("args", {}).get("op_name") == "DeformConv")
    return dcn / total if total else 0.0


def bench_size(size: tuple[int, int], n_frames: int, threads: int | None, work: Path) -> dict:
    import torch

    from runtime.artifacts.ort_graphs import OrtGraphs
    from startrack_model.dcn import ModulatedDeformConv2d
    from startrack_model.eager_graphs import EagerGraphs

    model, cfg = untrained(PUBLISHED, size)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, ModulatedDeformConv2d):  # offsets of a few pixels: the kernel's real work
                m.conv_offset.weight.normal_(0.0, 0.02)
                m.conv_offset.bias.normal_(0.0, 1.0)
    name = f"{cfg.image_height}x{cfg.image_width}"
    artifacts = work / f"artifacts-{name}"
    print(f"{name}: exporting", file=sys.stderr, flush=True)
    export_s = export(model, cfg, artifacts)
    scenes = work / f"scenes-{name}"
    subprocess.run([sys.executable, "-m", "runtime", "synth", "--out", str(scenes), "--frames", str(n_frames + 1),
                    "--width", str(cfg.image_width), "--height", str(cfg.image_height)], cwd=ROOT, check=True,
                   capture_output=True)
    scene = read_scene(next(scenes.iterdir()))
    config = cfg.to_dict()
    frames = [(f, *preprocess_frame(scene, f, config), model_to_world(scene, f, config)) for f in scene.frames]
    if threads is not None:
        torch.set_num_threads(threads)
    print(f"{name}: eager", file=sys.stderr, flush=True)
    eager_graphs = EagerGraphs(model)
    eager = steps(eager_graphs, frames, DcnClock(model))
    print(f"{name}: onnxruntime", file=sys.stderr, flush=True)
    onnx = steps(OrtGraphs(artifacts, threads=threads), frames)
    share = ort_dcn_share(artifacts, frames[0][1], threads)
    return {"input": name, "export_s": export_s, "frames": n_frames,
            "eager": {**eager, "dcn_share_of_step": eager["dcn_s"] / eager["step_s"]},
            "onnxruntime": {**onnx, "dcn_share_of_backbone": share,
                            "dcn_share_of_step": share * onnx["backbone_s"] / onnx["step_s"]},
            "eager_over_onnx": eager["step_s"] / onnx["step_s"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", nargs="+", default=["900x1600", "450x800"], help="HxW input sizes")
    p.add_argument("--frames", type=int, default=3, help="timed frames per backend (after one warm-up)")
    p.add_argument("--threads", type=int, default=None, help="torch and onnxruntime intra-op threads")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file (atomically)")
    args = p.parse_args()
    if args.frames < 1:
        p.error("--frames must be at least 1")
    warnings.simplefilter("ignore")
    results = []
    with tempfile.TemporaryDirectory(prefix="startrack-bench-published-") as tmp:
        for size in args.sizes:
            h, w = (int(x) for x in size.split("x"))
            r = bench_size((h, w), args.frames, args.threads, Path(tmp))
            results.append(r)
            e, o = r["eager"], r["onnxruntime"]
            print(f"{PUBLISHED} {r['input']:>9}  eager {e['step_s']:7.2f} s (DCN {e['dcn_share_of_step']:.0%})  "
                  f"onnxruntime {o['step_s']:7.2f} s (backbone {o['backbone_s'] / o['step_s']:.0%}, DCN "
                  f"{o['dcn_share_of_step']:.0%} of the step, {o['dcn_share_of_backbone']:.0%} of the backbone)  "
                  f"eager/onnx {r['eager_over_onnx']:.2f}x  export {r['export_s']:.0f} s", flush=True)
    if args.json:
        from runtime.core.atomic_io import write_json_atomic

        write_json_atomic(args.json, {"load_average": os.getloadavg()[0], "results": results}, indent=1)


if __name__ == "__main__":
    main()
