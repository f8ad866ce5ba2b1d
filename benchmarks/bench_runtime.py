"""Runtime speed (not a test): per-frame Tracker.step, eager torch vs onnxruntime (or OpenVINO: --provider
openvino), and with --report the whole table of issue 9 in one run.

Default mode: for each preset a seeded untrained model (final class bias raised so tracks exist and the LMM and
track embedding run), exported to a temp dir, one synthetic scene at the model's input size; each backend's
Tracker.step over one warm-up frame and --frames timed frames; the medians and the ratio eager / onnxruntime.

--report: the shipped model (artifacts/tiny.pt + artifacts/tiny/) for the tiny preset when present, else an
untrained one as above; the detr3d_r101 preset (DETR3D as published) untrained at --published-size. Scenes are
rendered at 800x450 whatever the model size, so the real decode + resize path is measured. Medians over the frames
after the first:
preprocessing (parallel and serial decode; the reduced and the exact decode), per-graph time and share
of Tracker.step, the decoder at T = 0/50/200/500 random track rows, eager vs onnxruntime, fp32 vs int8
(--int8 DIR, the tiny preset's int8 artifacts), 1 vs 2 threads, IO binding vs numpy features, the backbone's
GFLOP/s against the measured fp32 MatMul peak, and end to end (JPEG files in, tracks out, through track_scene
with prefetch on, off, and on with a serial decode; JSON writing timed too): frames per second against the goal
of 25, host share (wall per frame less the graphs' own time, over the wall) and process CPU time per frame.
Then one end-to-end column per backend, each with the exact and the reduced decode (--decode): onnxruntime fp32,
onnxruntime int8 (with --int8), OpenVINO f32 and OpenVINO bf16 (the auto plan: the backbone in bf16; only on a CPU
with native bf16, the column absent elsewhere), as fps and the ratio to the graphs' floor (the graphs alone on
preprocessed frames, nothing decoding beside them, over the wall per frame end to end).
It refuses to start (exit 3) when the 1-minute load average is above 0.5, unless --allow-busy.

--provider openvino measures OpenVINO's graphs (at --precision-hint, default auto: the backbone in bf16 where the
CPU has it natively) in place of onnxruntime's, records each graph's precision, and adds onnxruntime's
Tracker.step at the same threads for the ratio; IO binding and int8 are onnxruntime's and are skipped.

    python benchmarks/bench_runtime.py [--presets tiny detr3d_r101] [--published-size 450x800] [--frames 10]
                                       [--threads N] [--provider cpu|openvino] [--precision-hint auto|f32|bf16]
    python benchmarks/bench_runtime.py --report [--presets tiny detr3d_r101] [--frames 20] [--published-frames 4]
                                       [--threads 2] [--int8 DIR] [--json OUT] [--allow-busy]
                                       [--provider cpu|openvino] [--precision-hint auto|f32|bf16]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from flops import graph_flops, matmul_peak, repeat_seconds, torch_matmul_peak  # noqa: E402

from runtime.scenes.reader import read_scene  # noqa: E402
from runtime.tracking import preprocess  # noqa: E402
from runtime.tracking.preprocess import model_to_world, preprocess_frame  # noqa: E402
from runtime.tracking.tracker import Tracker  # noqa: E402

PUBLISHED = "detr3d_r101"  # the published architecture measured beside the tiny preset
CLASS_BIAS = -1.5  # scores of the untrained model near birth/keep, so the track count T is not always 0
BUSY_LOAD = 0.5  # a 1-minute load average above this before the start: the numbers would be someone else's too
EXIT_BUSY = 3
GOAL_FPS = 25.0
TRACK_COUNTS = (0, 50, 200, 500)
GRAPHS = ("backbone", "decoder", "lmm", "track_embedding")
SCENE_SIZE = (800, 450)  # width, height: synth's default, so the decode + resize path is the real one


def machine_busy(load: float, limit: float = BUSY_LOAD) -> str | None:
    """The line to print when the 1-minute load average says the machine is busy, else None."""
    if load > limit:
        return (f"machine busy: load average {load:.2f} > {limit} before the start; timings would be shared "
                "with other work (--allow-busy to run anyway)")
    return None


# ----------------------------------------------------------------------------------------------- timing hooks


class TimedGraphs:
    """A Graphs that times each call of the graphs it wraps; frame_starts holds (perf_counter, process_time)
    at the start of each backbone call, i.e. of each frame's decode."""

    def __init__(self, graphs):
        self.graphs, self.config = graphs, graphs.config
        self.calls: list[tuple[str, float, float]] = []  # (graph, start, seconds)
        self.frame_starts: list[tuple[float, float]] = []

    def _timed(self, name, *args):
        start = time.perf_counter()
        if name == "backbone":
            self.frame_starts.append((start, time.process_time()))
        out = getattr(self.graphs, name)(*args)
        self.calls.append((name, start, time.perf_counter() - start))
        return out

    def backbone(self, images):
        return self._timed("backbone", images)

    def decoder(self, feats, ego_to_img, track_query, track_ref):
        return self._timed("decoder", feats, ego_to_img, track_query, track_ref)

    def lmm(self, query, transform):
        return self._timed("lmm", query, transform)

    def track_embedding(self, query):
        return self._timed("track_embedding", query)

    def per_frame(self, start: float, end: float) -> dict[str, float]:
        """Seconds per graph (lmm's two calls together) among the calls that started in [start, end)."""
        out = dict.fromkeys(GRAPHS, 0.0)
        for name, t, s in self.calls:
            if start <= t < end:
                out[name] += s
        return out


class TimedTracker(Tracker):
    """Tracker.step with emit timed (the lifecycle's only per-box Python loop)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.emit_s: list[float] = []

    def emit(self, ego_to_world, sample_token=""):
        start = time.perf_counter()
        out = super().emit(ego_to_world, sample_token)
        self.emit_s.append(time.perf_counter() - start)
        return out


def runtime_graphs(artifacts, threads: int | None, provider: str = "cpu", precision_hint: str | None = None):
    """The verified graphs of artifacts on onnxruntime's CPU provider or OpenVINO (hint: OpenVINO's alone)."""
    from runtime.artifacts.providers import open_graphs

    return open_graphs(artifacts, provider, threads, precision_hint if provider == "openvino" else None)


def median_ms(seconds) -> float:
    return statistics.median(seconds) * 1e3


def time_steps(graphs, frames, thresholds=None) -> dict:
    """Tracker.step over preprocessed frames; medians (ms) over all but the first of step, each graph, emit."""
    timed = TimedGraphs(graphs)
    tracker = TimedTracker(timed, *([thresholds] if thresholds is not None else []))
    steps, per_graph, tracks = [], {g: [] for g in GRAPHS}, []
    for frame, images, model_to_img, pose in frames:
        tracks.append(len(tracker.tracks))
        start = time.perf_counter()
        tracker.step(images, model_to_img, pose, frame.timestamp_us, frame.token)
        end = time.perf_counter()
        steps.append(end - start)
        for g, s in timed.per_frame(start, end).items():
            per_graph[g].append(s)
    out = {"step_ms": median_ms(steps[1:]), "emit_ms": median_ms(tracker.emit_s[1:]),
           "tracks": [min(tracks[1:]), max(tracks[1:])]}
    out.update({f"{g}_ms": median_ms(v[1:]) for g, v in per_graph.items()})
    out["graphs_ms"] = median_ms([sum(v[i] for v in per_graph.values()) for i in range(1, len(steps))])
    return out


def time_decoder(graphs, images, ego_to_img, repeats: int) -> dict[int, float]:
    """Decoder ms at T random track rows (queries ~ N(0, 1), reference points uniform in [0, 1])."""
    feats = graphs.backbone(images)
    channels = int(graphs.config["embed_dims"])
    rng = np.random.default_rng(0)
    out = {}
    for t in TRACK_COUNTS:
        query = rng.standard_normal((t, channels)).astype(np.float32)
        ref = rng.random((t, 3)).astype(np.float32)
        graphs.decoder(feats, ego_to_img, query, ref)  # warm-up at this T
        out[t] = median_ms(repeat_seconds(lambda: graphs.decoder(feats, ego_to_img, query, ref), repeats))
    return out


def time_io_binding(ort_graphs, images, ego_to_img, repeats: int) -> dict:
    """Backbone + decoder at T = 0 with the features as numpy arrays between them (session.run) vs kept as
    OrtValues (IO binding); the same outputs either way."""
    sessions = ort_graphs.manifest.sessions
    backbone, decoder = sessions["backbone"], sessions["decoder"]
    feat_names = [o.name for o in backbone.get_outputs()]
    out_names = [o.name for o in decoder.get_outputs()]
    channels = int(ort_graphs.config["embed_dims"])
    extra = {ort_graphs.manifest.projection_input: ego_to_img, "track_query": np.zeros((0, channels), np.float32),
             "track_ref": np.zeros((0, 3), np.float32)}

    def plain():
        feed = dict(zip(feat_names, backbone.run(feat_names, {"images": images})), **extra)
        return decoder.run(out_names, feed)

    def bound():
        b = backbone.io_binding()
        b.bind_cpu_input("images", images)
        for n in feat_names:
            b.bind_output(n, "cpu")
        backbone.run_with_iobinding(b)
        d = decoder.io_binding()
        for n, value in zip(feat_names, b.get_outputs()):
            d.bind_ortvalue_input(n, value)
        for n, value in extra.items():
            d.bind_cpu_input(n, value)
        for n in out_names:
            d.bind_output(n, "cpu")
        decoder.run_with_iobinding(d)
        return d.copy_outputs_to_cpu()

    same = all(np.array_equal(a, b) for a, b in zip(plain(), bound()))
    p, b = [], []
    for _ in range(repeats):
        for fn, into in ((plain, p), (bound, b)):
            start = time.perf_counter()
            fn()
            into.append(time.perf_counter() - start)
    return {"numpy_ms": median_ms(p), "iobinding_ms": median_ms(b), "ratio": median_ms(b) / median_ms(p),
            "same_outputs": same}


def time_end_to_end(graphs, scene, thresholds, prefetch: bool, out_json: Path, decode: str = "reduced") -> dict:
    """track_scene (JPEG files in, tracks out) then the JSON; steady state from the second frame: the wall and
    the process CPU time between consecutive frames' backbone starts, and the graphs' time within them (the
    scene needs at least 4 frames)."""
    from runtime.evaluation.submission import write_submission
    from runtime.tracking.track_scene import track_scene

    timed = TimedGraphs(graphs)
    start = time.perf_counter()
    results = track_scene(timed, scene, thresholds, progress=False, prefetch=prefetch, decode=decode)
    end = time.perf_counter()
    write_submission(out_json, results)
    json_s = time.perf_counter() - end
    starts = timed.frame_starts
    walls, graphs_s = [], []
    for (a, _), (b, _) in zip(starts[1:], starts[2:]):
        walls.append(b - a)
        graphs_s.append(sum(timed.per_frame(a, b).values()))
    cpu = [b - a for (_, a), (_, b) in zip(starts[1:], starts[2:])]
    wall = statistics.median(walls)
    graph = statistics.median(graphs_s)
    n = len(scene.frames)
    return {"prefetch": prefetch, "decode": decode, "wall_ms": wall * 1e3, "graphs_ms": graph * 1e3,
            "host_share": (wall - graph) / wall,
            "cpu_ms": median_ms(cpu), "fps": 1.0 / wall,
            "fps_overall": n / (end - start + json_s), "json_ms_per_frame": json_s / n * 1e3,
            "boxes": sum(map(len, results.values()))}


def time_preprocessing(scene, config: dict) -> dict:
    """ms per frame of preprocess_frame, parallel (default) and serial decode, each with the reduced (default)
    and the exact decode, and of decode + resize to the model size with a full JPEG decode vs libjpeg's 1/2 scale
    (IMREAD_REDUCED_COLOR_2, what --decode reduced uses) in one thread, with their mean pixel difference."""
    import cv2

    from runtime.tracking.preprocess import camera_order, resize_image

    frames = scene.frames[1:] or scene.frames
    out = {}
    for key, threads, decode in (("parallel_ms", None, "reduced"), ("serial_ms", 1, "reduced"),
                                 ("exact_parallel_ms", None, "exact"), ("exact_serial_ms", 1, "exact")):
        seconds = []
        for frame in frames:
            start = time.perf_counter()
            preprocess_frame(scene, frame, config, threads=threads, decode=decode)
            seconds.append(time.perf_counter() - start)
        out[key] = median_ms(seconds)
    width, height = config["image_width"], config["image_height"]
    cam = scene.cameras[camera_order(scene)[0]]
    if cam.width < 2 * width or cam.height < 2 * height:
        out["reduced"] = f"not measured: the {cam.width}x{cam.height} input is not 2x the {width}x{height} model size"
        return out
    full, reduced, diff = [], [], []
    for frame in frames:
        blobs = [np.fromfile(scene.image_path(frame, c), np.uint8) for c in camera_order(scene)]
        for flag, into in ((cv2.IMREAD_COLOR, full), (cv2.IMREAD_REDUCED_COLOR_2, reduced)):
            start = time.perf_counter()
            images = [resize_image(cv2.imdecode(b, flag | cv2.IMREAD_IGNORE_ORIENTATION), width, height)
                      for b in blobs]
            into.append(time.perf_counter() - start)
            if flag == cv2.IMREAD_COLOR:
                first = images
        diff.append(np.mean([np.abs(a.astype(np.int16) - b).mean() for a, b in zip(first, images)]))
    out["reduced"] = {"full_ms": median_ms(full), "reduced2_ms": median_ms(reduced),
                      "ratio": median_ms(reduced) / median_ms(full), "mean_abs_pixel_diff": float(np.mean(diff))}
    return out


# ------------------------------------------------------------------------------------------------------ models


def untrained(name: str, size: tuple[int, int] | None):
    """A seeded untrained model of the preset (class bias raised) and its config."""
    import torch

    from runtime.tracking.model_config import preset
    from startrack_model.builder import build_model

    cfg = preset(name)
    if size is not None:
        cfg = dataclasses.replace(cfg, image_height=size[0], image_width=size[1])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():
        model.decoder.heads[-1].cls_branch[-1].bias.fill_(CLASS_BIAS)
    return model, cfg


def export(model, cfg, out: Path) -> float:
    from export.artifacts import export_model

    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # after torch's import, which sets its loggers' levels
    start = time.perf_counter()
    export_model(model, cfg, "0" * 64, out)
    return time.perf_counter() - start


def time_int8(int8_dir: str | None, name: str, model: str, threads: int, frames, thresholds) -> dict | str:
    """Tracker.step of the shipped tiny model's int8 export, or why it was not measured."""
    from runtime.artifacts.ort_graphs import OrtGraphs

    if int8_dir is None:
        return "skipped: no --int8 DIR (`startrack export --precision int8 --calibrate SCENES` writes one)"
    if name != "tiny" or model != "shipped":
        return "skipped: --int8 is the shipped tiny model's int8 export"
    return time_steps(OrtGraphs(int8_dir, threads=threads), frames, thresholds)


def report_preset(name: str, size, n_frames: int, threads: int, int8_dir: str | None, work: Path,
                  peaks: tuple[float, float] = (0.0, 0.0), provider: str = "cpu",
                  precision_hint: str | None = None) -> dict:
    """Every figure of the table for one preset; peaks: (onnxruntime, torch) MatMul FLOP/s measured before;
    provider: the graphs measured (cpu: onnxruntime, openvino: OpenVINO at precision_hint)."""
    import onnx
    import torch

    from runtime.artifacts.ort_graphs import OrtGraphs
    from runtime.scenes.synth import write_scene
    from runtime.tracking.thresholds import TrackerThresholds
    from startrack_model.eager_graphs import EagerGraphs

    shipped = ROOT / "artifacts" / "tiny"
    r = {"preset": name, "threads": threads, "frames": n_frames, "provider": provider}
    if name == "tiny" and (ROOT / "artifacts" / "tiny.pt").is_file() and (shipped / "manifest.json").is_file():
        from startrack_model.checkpoint import load_checkpoint

        model, cfg, _ = load_checkpoint(ROOT / "artifacts" / "tiny.pt")
        artifacts, r["model"] = shipped, "shipped"
    else:
        model, cfg = untrained(name, size)
        artifacts, r["model"] = work / f"{name}-artifacts", "untrained"
        r["export_s"] = export(model, cfg, artifacts)
    r["input"] = f"{cfg.image_height}x{cfg.image_width}"
    config = cfg.to_dict()
    scene = read_scene(write_scene(work / f"{name}-scenes", 0, 0, n_frames + 1, *SCENE_SIZE))
    r["scene"] = f"{SCENE_SIZE[1]}x{SCENE_SIZE[0]}, {len(scene.frames)} frames"
    r["preprocessing"] = time_preprocessing(scene, config)
    frames = [(f, *preprocess_frame(scene, f, config), model_to_world(scene, f, config)) for f in scene.frames]

    torch.set_num_threads(threads)
    ort = {t: runtime_graphs(artifacts, t, provider, precision_hint) for t in sorted({1, threads})}
    r["precision"] = ort[threads].precision
    thresholds = ort[threads].thresholds if r["model"] == "shipped" else TrackerThresholds()
    r["step"] = {t: time_steps(g, frames, thresholds) for t, g in ort.items()}
    r["eager"] = time_steps(EagerGraphs(model), frames, thresholds)
    r["decoder_at_t"] = time_decoder(ort[threads], frames[0][1], frames[0][2], max(3, n_frames // 2))
    if provider != "cpu":  # IO binding and int8 are onnxruntime's: its Tracker.step instead, for the ratio
        r["io_binding"] = r["int8"] = f"skipped: onnxruntime's, not measured with --provider {provider}"
        r["onnxruntime_step"] = time_steps(OrtGraphs(artifacts, threads=threads), frames, thresholds)
    else:
        r["io_binding"] = time_io_binding(ort[threads], frames[0][1], frames[0][2], max(3, n_frames // 2))
        r["int8"] = time_int8(int8_dir, name, r["model"], threads, frames, thresholds)
    flops = graph_flops(onnx.load(str(artifacts / "backbone.onnx")))
    # the machine's fp32 matmul peak: the faster of onnxruntime's MLAS and torch's MKL / oneDNN kernels
    peak_ort = max(matmul_peak(threads), peaks[0])
    peak_torch = max(torch_matmul_peak(threads), peaks[1])
    peak = max(peak_ort, peak_torch)
    achieved = flops / (r["step"][threads]["backbone_ms"] * 1e-3)
    r["gflops"] = {"backbone_gflop_per_frame": flops / 1e9, "achieved_gflops": achieved / 1e9,
                   "peak_gflops": peak / 1e9, "peak_onnxruntime_gflops": peak_ort / 1e9,
                   "peak_torch_gflops": peak_torch / 1e9, "of_peak": achieved / peak}
    r["end_to_end"] = {}
    runs = [("prefetch_on", threads, True, None), ("prefetch_off", threads, False, None),
            ("prefetch_on_serial_decode", threads, True, 1), ("prefetch_off_serial_decode", threads, False, 1)]
    if threads != 1:
        runs.append(("prefetch_on_1_thread", 1, True, None))
    graphs_of = dict(ort)
    if isinstance(r["int8"], dict):  # the int8 variant end to end as well
        runs.append(("int8_prefetch_on", "int8", True, None))
        graphs_of["int8"] = OrtGraphs(int8_dir, threads=threads)
    for key, t, prefetch, decode_threads in runs:
        default, preprocess.DECODE_THREADS = preprocess.DECODE_THREADS, decode_threads or preprocess.DECODE_THREADS
        try:
            r["end_to_end"][key] = time_end_to_end(graphs_of[t], scene, thresholds, prefetch,
                                                   work / f"{name}-{key}.json")
        finally:
            preprocess.DECODE_THREADS = default
    r["backends"] = time_backends(artifacts, int8_dir if isinstance(r["int8"], dict) else None, threads, scene,
                                  frames, thresholds, work / name)
    return r


def backend_variants(artifacts, int8_dir: str | None, threads: int) -> dict:
    """column -> the graphs, or why the column is absent: onnxruntime fp32 and int8 (--int8), OpenVINO f32 and
    bf16 (only where the CPU computes bf16 natively; elsewhere absent, never a zero)."""
    from runtime.artifacts.ort_graphs import OrtGraphs

    out = {"onnxruntime fp32": OrtGraphs(artifacts, threads=threads),
           "onnxruntime int8": OrtGraphs(int8_dir, threads=threads) if int8_dir else "absent: no --int8 DIR"}
    try:
        import openvino  # noqa: F401
    except ImportError:
        out["OpenVINO f32"] = out["OpenVINO bf16"] = "absent: openvino is not installed"
        return out
    from runtime.artifacts.ov_graphs import OvGraphs

    out["OpenVINO f32"] = OvGraphs(artifacts, threads=threads, precision_hint="f32")
    ov = OvGraphs(artifacts, threads=threads, precision_hint="auto")
    out["OpenVINO bf16"] = ov if ov.native_bf16 else "absent: this CPU has no native bf16 (AMX or AVX512-BF16)"
    return out


def time_backends(artifacts, int8_dir: str | None, threads: int, scene, frames, thresholds, work: Path) -> dict:
    """column -> {"floor_ms": the graphs alone (Tracker.step's graphs on preprocessed frames, nothing decoding
    beside them), decode: time_end_to_end with prefetch on} for each backend variant and both decodes, in one run;
    a column that cannot run here holds the reason instead."""
    out = {}
    for column, graphs in backend_variants(artifacts, int8_dir, threads).items():
        if isinstance(graphs, str):
            out[column] = graphs
            continue
        out[column] = {"floor_ms": time_steps(graphs, frames, thresholds)["graphs_ms"]}
        out[column].update({decode: time_end_to_end(graphs, scene, thresholds, True, work.with_name(
            f"{work.name}-{column.replace(' ', '_')}-{decode}.json"), decode=decode) for decode in ("exact", "reduced")})
        if hasattr(graphs, "precision"):
            out[column]["precision"] = graphs.precision
    return out


# ------------------------------------------------------------------------------------------------------ table


def _ms(x: float) -> str:
    return f"{x:.1f} ms"


def _share(part: float, whole: float) -> str:
    return f"{part:.1f} ms ({100 * part / whole:.0f} %)"


def report_rows(r: dict) -> list[tuple[str, str]]:
    """(figure, value) rows of one preset's results (report_preset's dict, or one read back from --json)."""
    th = r["threads"]
    step = r["step"][th] if th in r["step"] else r["step"][str(th)]
    one = r["step"].get(1, r["step"].get("1"))
    pre = r["preprocessing"]
    rows = [("model / input / scene", f"{r['model']} / {r['input']} / {r['scene']}"),
            ("preprocessing parallel / serial decode", f"{_ms(pre['parallel_ms'])} / {_ms(pre['serial_ms'])} "
                                                       f"({pre['parallel_ms'] / pre['serial_ms']:.2f}x)")]
    if "exact_parallel_ms" in pre:
        rows.append(("preprocessing exact / reduced decode, parallel",
                     f"{_ms(pre['exact_parallel_ms'])} / {_ms(pre['parallel_ms'])} "
                     f"({pre['parallel_ms'] / pre['exact_parallel_ms']:.2f}x); serial "
                     f"{_ms(pre['exact_serial_ms'])} / {_ms(pre['serial_ms'])} "
                     f"({pre['serial_ms'] / pre['exact_serial_ms']:.2f}x)"))
    red = pre["reduced"]
    rows.append(("decode+resize full / JPEG 1/2, one thread",
                 red if isinstance(red, str) else f"{_ms(red['full_ms'])} / {_ms(red['reduced2_ms'])} "
                 f"({red['ratio']:.2f}x, mean |pixel diff| {red['mean_abs_pixel_diff']:.2f})"))
    backend = {"cpu": "onnxruntime"}.get(r.get("provider", "cpu"), r.get("provider"))
    if "precision" in r and backend != "onnxruntime":
        rows.append((f"{backend} precision", ", ".join(f"{g} {p}" for g, p in r["precision"].items())))
    rows.append((f"Tracker.step, {backend} {th} threads", f"{_ms(step['step_ms'])} (T {step['tracks'][0]}-"
                                                          f"{step['tracks'][1]})"))
    for g in GRAPHS:
        rows.append((f"  {g}" + (" (x2)" if g == "lmm" else ""), _share(step[f"{g}_ms"], step["step_ms"])))
    rows.append(("  host in step (lifecycle, emit)", _share(step["step_ms"] - step["graphs_ms"], step["step_ms"])))
    rows.append(("  of which emit", _share(step["emit_ms"], step["step_ms"])))
    dec = r["decoder_at_t"]
    rows.append(("decoder at T = " + " / ".join(str(t) for t in TRACK_COUNTS),
                 " / ".join(f"{dec[t] if t in dec else dec[str(t)]:.1f}" for t in TRACK_COUNTS) + " ms"))
    eager = r["eager"]
    rows.append((f"Tracker.step eager / {backend}",
                 f"{_ms(eager['step_ms'])} / {_ms(step['step_ms'])} "
                 f"({backend} at {step['step_ms'] / eager['step_ms']:.2f} of eager)"))
    ort = r.get("onnxruntime_step")
    if ort is not None:
        rows.append((f"Tracker.step onnxruntime / {backend}",
                     f"{_ms(ort['step_ms'])} / {_ms(step['step_ms'])} ({ort['step_ms'] / step['step_ms']:.2f}x; "
                     f"backbone {ort['backbone_ms']:.1f} / {step['backbone_ms']:.1f} ms)"))
    int8 = r["int8"]
    rows.append(("Tracker.step fp32 / int8", int8 if isinstance(int8, str) else
                 f"{_ms(step['step_ms'])} / {_ms(int8['step_ms'])} ({step['step_ms'] / int8['step_ms']:.2f}x; "
                 f"backbone {step['backbone_ms'] / int8['backbone_ms']:.2f}x)"))
    if one is not None and th != 1:
        rows.append((f"Tracker.step 1 / {th} threads", f"{_ms(one['step_ms'])} / {_ms(step['step_ms'])} "
                                                       f"({one['step_ms'] / step['step_ms']:.2f}x)"))
    io = r["io_binding"]
    rows.append(("backbone+decoder IO binding / numpy", io if isinstance(io, str) else
                 f"{_ms(io['iobinding_ms'])} / {_ms(io['numpy_ms'])} ({io['ratio']:.3f}; same outputs: "
                 f"{io['same_outputs']})"))
    gf = r["gflops"]
    rows.append(("backbone GFLOP/s (achieved / fp32 MatMul peak)",
                 f"{gf['achieved_gflops']:.1f} / {gf['peak_gflops']:.1f} = {gf['of_peak']:.2f} of peak "
                 f"({gf['backbone_gflop_per_frame']:.1f} GFLOP a frame; MatMul peak of torch "
                 f"{gf['peak_torch_gflops']:.0f}, of onnxruntime {gf['peak_onnxruntime_gflops']:.0f})"
                 + ("; the backbone in bf16, the peak fp32's" if r.get("precision", {}).get("backbone") == "bf16"
                    else "")))
    for key, e in r["end_to_end"].items():
        label = {"prefetch_on": f"prefetch on, {th} threads", "prefetch_off": f"prefetch off, {th} threads",
                 "prefetch_on_serial_decode": f"prefetch on, {th} threads, serial decode",
                 "prefetch_off_serial_decode": f"prefetch off, {th} threads, serial decode (as before)",
                 "prefetch_on_1_thread": "prefetch on, 1 thread",
                 "int8_prefetch_on": f"int8 backbone, prefetch on, {th} threads"}[key]
        meets = "meets" if e["fps"] >= GOAL_FPS else "below"
        rows.append((f"end to end, {label}",
                     f"{e['fps']:.1f} fps ({meets} the goal of {GOAL_FPS:.0f}; overall {e['fps_overall']:.1f}), "
                     f"{_ms(e['wall_ms'])} a frame, graphs {_ms(e['graphs_ms'])}, host {100 * e['host_share']:.1f} %, "
                     f"CPU {_ms(e['cpu_ms'])} a frame"))
    for column, by_decode in r.get("backends", {}).items():
        if isinstance(by_decode, str):
            rows.append((f"end to end, {column}", by_decode))
            continue
        floor = by_decode["floor_ms"]
        cells = [f"{d} {by_decode[d]['fps']:.1f} fps ({floor / by_decode[d]['wall_ms']:.2f} of the floor)"
                 for d in ("exact", "reduced")]
        rows.append((f"end to end, {column}", f"graphs alone {1e3 / floor:.1f} fps; " + "; ".join(cells)))
    off = r["end_to_end"].get("prefetch_off")
    if off is not None:
        rows.append(("  preprocessing share, prefetch off", f"{100 * pre['parallel_ms'] / off['wall_ms']:.0f} %"))
        rows.append(("  JSON writing", f"{off['json_ms_per_frame']:.2f} ms a frame "
                                       f"({100 * off['json_ms_per_frame'] / off['wall_ms']:.2f} %)"))
    return rows


def format_report(results: list[dict], header: str = "") -> str:
    """The table: one block of rows per preset, figure names left, values right."""
    lines = [header] if header else []
    for r in results:
        rows = report_rows(r)
        width = max(len(k) for k, _ in rows)
        lines.append(f"== {r['preset']} ==")
        lines += [f"{k:<{width}}  {v}" for k, v in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ the old default mode


def time_backend(graphs, frames) -> tuple[list[float], list[int]]:
    """Seconds of Tracker.step per frame (warm-up frame excluded) and the track count entering each frame."""
    tracker = Tracker(graphs)
    seconds, tracks = [], []
    for frame, images, model_to_img, pose in frames:
        tracks.append(len(tracker.tracks))
        start = time.perf_counter()
        tracker.step(images, model_to_img, pose, frame.timestamp_us, frame.token)
        seconds.append(time.perf_counter() - start)
    return seconds[1:], tracks[1:]


def bench(name: str, size: tuple[int, int] | None, n_frames: int, threads: int | None, work: Path,
          provider: str = "cpu", precision_hint: str | None = None) -> dict:
    import torch

    from startrack_model.eager_graphs import EagerGraphs

    model, cfg = untrained(name, size)
    artifacts = work / f"{name}-artifacts"
    export_s = export(model, cfg, artifacts)
    subprocess.run([sys.executable, "-m", "runtime", "synth", "--out", str(work / f"{name}-scenes"), "--frames",
                    str(n_frames + 1), "--width", str(cfg.image_width), "--height", str(cfg.image_height)],
                   cwd=ROOT, check=True, capture_output=True)
    scene = read_scene(next((work / f"{name}-scenes").iterdir()))
    frames = [(f, *preprocess_frame(scene, f, cfg.to_dict()), model_to_world(scene, f, cfg.to_dict()))
              for f in scene.frames]
    if threads is not None:
        torch.set_num_threads(threads)
    eager_s, eager_t = time_backend(EagerGraphs(model), frames)
    onnx_s, onnx_t = time_backend(runtime_graphs(artifacts, threads, provider, precision_hint), frames)
    return {"preset": name, "input": f"{cfg.image_height}x{cfg.image_width}", "export_s": export_s,
            "eager_median_s": statistics.median(eager_s), "onnx_median_s": statistics.median(onnx_s),
            "ratio": statistics.median(eager_s) / statistics.median(onnx_s),
            "tracks": (min(eager_t), max(eager_t)), "same_tracks": eager_t == onnx_t}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--report", action="store_true", help="the whole table (see above)")
    p.add_argument("--presets", nargs="+", default=["tiny", PUBLISHED], choices=["tiny", PUBLISHED])
    p.add_argument("--published-size", default="450x800", help=f"HxW for {PUBLISHED} ('full' for 900x1600)")
    p.add_argument("--frames", type=int, default=None, help="timed frames (default 10; --report: 20 for tiny, "
                                                             "at least 3)")
    p.add_argument("--published-frames", type=int, default=4, help=f"--report: timed frames of {PUBLISHED} (>= 3)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch and onnxruntime (or OpenVINO) threads (--report: default the cores)")
    p.add_argument("--provider", choices=["cpu", "openvino"], default="cpu",
                   help="the graphs measured: onnxruntime's CPU provider, or OpenVINO")
    p.add_argument("--precision-hint", choices=["auto", "f32", "bf16"], default=None,
                   help="--provider openvino: each graph's precision (runtime.artifacts.ov_graphs; default auto)")
    p.add_argument("--int8", default=None, help="--report: the shipped tiny model's int8 artifacts directory")
    p.add_argument("--json", default=None, help="--report: also write the numbers to this JSON file (atomically)")
    p.add_argument("--allow-busy", action="store_true", help="--report: run even when the machine is busy")
    args = p.parse_args()
    for flag, value in (("--frames", args.frames), ("--published-frames", args.published_frames),
                        ("--threads", args.threads)):
        if value is not None and value < 1:
            p.error(f"{flag} must be at least 1")
    if args.precision_hint is not None and args.provider != "openvino":
        p.error("--precision-hint needs --provider openvino")
    warnings.simplefilter("ignore")  # the exporter's deprecation chatter
    published_size = (None if args.published_size == "full"
                      else tuple(int(x) for x in args.published_size.split("x")))
    if args.report:
        if min(args.frames or 3, args.published_frames) < 3:
            p.error("--report needs at least 3 frames (the end-to-end steady state is taken between frames)")
        sys.exit(report(args, published_size))
    import torch

    frames = args.frames or 10
    print(f"torch {torch.__version__} threads {args.threads or torch.get_num_threads()}, {frames} frames, "
          "median of Tracker.step (backbone + decoder + lmm + track embedding + lifecycle)")
    with tempfile.TemporaryDirectory(prefix="startrack-bench-") as tmp:
        for name in args.presets:
            r = bench(name, published_size if name == PUBLISHED else None, frames, args.threads, Path(tmp),
                      args.provider, args.precision_hint)
            backend = "openvino" if args.provider == "openvino" else "onnxruntime"
            print(f"{r['preset']:<6} {r['input']:>9}  eager {r['eager_median_s'] * 1e3:8.1f} ms  {backend} "
                  f"{r['onnx_median_s'] * 1e3:8.1f} ms  eager/onnx {r['ratio']:.2f}x  T {r['tracks'][0]}-"
                  f"{r['tracks'][1]} (same in both: {r['same_tracks']})  export {r['export_s']:.0f} s", flush=True)


def openvino_version() -> str:
    import openvino

    return f"openvino {openvino.__version__.split('-')[0]}"


def report(args, published_size) -> int:
    load = os.getloadavg()[0]
    busy = machine_busy(load)
    if busy and not args.allow_busy:
        print(busy)
        return EXIT_BUSY
    import onnxruntime
    import torch

    threads = args.threads or os.cpu_count() or 1
    header = (f"startrack runtime report: {os.cpu_count()} cores, load average {load:.2f} at the start"
              + (" (BUSY: --allow-busy, figures are shared with other work)" if busy else "")
              + f"; onnxruntime {onnxruntime.__version__}, torch {torch.__version__}"
              + (f", {openvino_version()} (--provider openvino)" if args.provider == "openvino" else "")
              + "; medians over the frames after the first")
    # the peak is the best of this measurement and each preset's own (one slow repeat must not set it)
    peaks = (matmul_peak(threads, repeats=10), torch_matmul_peak(threads, repeats=10))
    results = []
    with tempfile.TemporaryDirectory(prefix="startrack-bench-") as tmp:
        for name in args.presets:
            frames = args.published_frames if name == PUBLISHED else (args.frames or 20)
            results.append(report_preset(name, published_size if name == PUBLISHED else None, frames, threads,
                                         args.int8, Path(tmp), peaks, args.provider, args.precision_hint))
            print(format_report(results[-1:], header if len(results) == 1 else ""), flush=True)
    if args.json:
        from runtime.core.atomic_io import write_json_atomic

        write_json_atomic(args.json, {"load_average": load, "busy": bool(busy), "results": results}, indent=1)
    return 0


if __name__ == "__main__":
    main()
