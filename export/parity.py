"""A reference backend vs the ONNX graphs (on onnxruntime or OpenVINO) over a scene, two ways:
stepwise: the reference tracker drives, and every graph call's exact inputs also go to the ONNX graph;
independent: both tracker loops run on their own, and the first frame where they part ways is explained.

The reference of an fp32 artifact is the eager torch model; of an int8 artifact, the fp32 ONNX graphs of the
same checkpoint; of OpenVINO's graphs, either (Variant). Difference measures, per output tensor: max_abs =
max |onnx - reference|; max_rel = max_abs / max |reference| (relative to the largest reference magnitude, so
elements near zero do not blow it up). An output passes when max_abs <= atol + rtol * max |reference|.
("eager" below names the reference.)
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from runtime.scenes.scene import Scene
from runtime.tracking.graphs import Graphs, feature_names
from runtime.tracking.preprocess import model_to_world, preprocess_frame
from runtime.tracking.suppression import duplicates, row_scores
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.tracker import Tracker

PARITY_FORMAT = "startrack.parity/2"  # /2: on_a_threshold in stepwise frames and first_divergence


@dataclass(frozen=True)
class Tolerance:
    atol: float
    rtol: float

    def allows(self, max_abs: float, scale: float) -> bool:
        return max_abs <= self.atol + self.rtol * scale


# Per output defaults, from fp32 measurements. The decoder's are twice how far eager fp32 itself is from the same
# decoder in float64 on identical inputs, over the 40 frames of held-out scene synth-s2000-000 with the shipped
# model: query 2.36e-3, logits 1.26e-3, boxes 1.76e-3 (the model shipped before it: 1.33e-3, 4.3e-4, 8.7e-4).
# Two fp32 implementations each that far from the truth can be twice as far from each other.
# The backbone is judged relative to its largest activation: its magnitudes depend on the weights.
DEFAULT_TOLERANCES = {
    ("backbone", "feat*"): Tolerance(atol=0.0, rtol=1e-4),
    ("decoder", "query"): Tolerance(atol=5e-3, rtol=0.0),
    ("decoder", "ref"): Tolerance(atol=1e-4, rtol=0.0),
    ("decoder", "logits"): Tolerance(atol=5e-3, rtol=0.0),
    ("decoder", "boxes"): Tolerance(atol=5e-3, rtol=1e-5),
    ("lmm", "moved_query"): Tolerance(atol=1e-4, rtol=1e-5),
    ("track_embedding", "embedded_query"): Tolerance(atol=1e-4, rtol=1e-5),
}
# Emitted tracks (world frame): metres, metres, radians, m/s, score.
TRACK_TOLERANCES = {"translation": 1e-2, "size": 1e-2, "yaw": 1e-2, "velocity": 1e-2, "score": 1e-3}

# The int8 variant (int8 backbone, fp32 rest) against the fp32 ONNX graphs of the same checkpoint, with the
# decoder fed the int8 backbone's own features, so its rows show what int8 does to a frame. Each bound is twice
# the largest difference measured, rounded up to two digits: the shipped tiny model (artifacts/tiny.pt) calibrated
# on `synth --seed 4000 --scenes 2 --frames 10` (20 frames), measured on the 40 frames of `synth --seed 4100
# --scenes 2 --frames 20` (calibration-disjoint, not an evaluation split), onnxruntime 1.32:
#   feat* max_rel 0.228 | query max_abs 2.69 | ref 0.0430 | logits 1.09 | boxes 3.28 (metres: a box centre)
# Calibrated on 8 scenes instead (synth --seed 4200 --scenes 8 --frames 4), the same frames measured 0.141 | 1.84
# | 0.0323 | 1.31 | 3.31, and held-out synth-s2000-000 passed (0.29 | 1.49 | 0.0387 | 0.875 | 3.96); with the
# 2-scene calibration it failed (0.654 | 2.59 | 0.089 | 2.13 | 9.12). The README asks for 8 scenes or more.
# lmm and track_embedding are fp32 in both and get the same inputs: they keep the fp32 tolerances.
INT8_TOLERANCES = {
    ("backbone", "feat*"): Tolerance(atol=0.0, rtol=0.46),
    ("decoder", "query"): Tolerance(atol=5.4, rtol=0.0),
    ("decoder", "ref"): Tolerance(atol=0.086, rtol=0.0),
    ("decoder", "logits"): Tolerance(atol=2.2, rtol=0.0),
    ("decoder", "boxes"): Tolerance(atol=6.6, rtol=0.0),
    ("lmm", "moved_query"): DEFAULT_TOLERANCES[("lmm", "moved_query")],
    ("track_embedding", "embedded_query"): DEFAULT_TOLERANCES[("track_embedding", "embedded_query")],
}


# The bf16 variant (OpenVINO, bf16 backbone, f32 rest) against the fp32 onnxruntime graphs of the same checkpoint,
# the decoder fed the bf16 backbone's own features as for int8. Each bound is twice the largest difference
# measured, rounded up to two digits: the shipped tiny model (artifacts/tiny) on the 320 frames of the held-out
# split (`synth --seed 2000 --scenes 8 --frames 40`), OpenVINO 2026.5.0 on an AMD EPYC with AVX512-BF16 (no AMX),
# onnxruntime 1.32:
#   feat* max_rel 0.0197 | query max_abs 1.90 | ref 0.0577 | logits 1.40 | boxes 5.91 (metres: a box centre)
# The features move by 1.3-2.0 % of their largest value, a tenth of int8's, but the decoder rows move by half as
# much as int8's: a few rows of each frame answer strongly to any change of the features (1 % Gaussian noise moves
# the onnxruntime decoder's logits by up to 0.24 and its boxes by up to 0.86 m).
# lmm and track_embedding are f32 in both and get the same inputs (measured: 1.4e-6 and 0): the fp32 tolerances.
BF16_TOLERANCES = {
    ("backbone", "feat*"): Tolerance(atol=0.0, rtol=0.040),
    ("decoder", "query"): Tolerance(atol=3.9, rtol=0.0),
    ("decoder", "ref"): Tolerance(atol=0.12, rtol=0.0),
    ("decoder", "logits"): Tolerance(atol=2.9, rtol=0.0),
    ("decoder", "boxes"): Tolerance(atol=12.0, rtol=0.0),
    ("lmm", "moved_query"): DEFAULT_TOLERANCES[("lmm", "moved_query")],
    ("track_embedding", "embedded_query"): DEFAULT_TOLERANCES[("track_embedding", "embedded_query")],
}


@dataclass(frozen=True)
class Variant:
    """What an artifact is compared with, and at which tolerances."""

    name: str  # "fp32" | "int8" | "bf16": the graphs' `variant` (runtime.artifacts.checked_graphs.CheckedGraphs)
    reference: str  # what the "eager" side of the report is
    graph_tolerances: dict  # (graph, output) -> Tolerance
    chain: bool  # the ONNX decoder takes the ONNX backbone's features of the same frame, not the reference's
    # Whether the emitted tracks (stepwise) and the independent loops are part of the verdict. int8 moves scores
    # by up to 0.12 (measured above), so it takes some birth/keep decisions and classes differently on most
    # scenes: its tracks are reported against TRACK_TOLERANCES but judged by AMOTA, not by parity. So are bf16's:
    # it moves scores by up to 0.084 and flips a birth/keep decision on 17 of the 320 held-out frames, and only 38
    # of them emit the same boxes within 1 cm.
    judge_tracks: bool


VARIANTS = {"fp32": Variant("fp32", "eager torch", DEFAULT_TOLERANCES, chain=False, judge_tracks=True),
            "int8": Variant("int8", "fp32 onnx", INT8_TOLERANCES, chain=True, judge_tracks=False),
            "bf16": Variant("bf16", "eager torch", BF16_TOLERANCES, chain=True, judge_tracks=False)}


def tolerance_for(graph: str, output: str, atol: float | None = None, rtol: float | None = None,
                  table: dict = DEFAULT_TOLERANCES) -> Tolerance:
    key = (graph, "feat*") if graph == "backbone" else (graph, output)
    tol = table[key]
    return Tolerance(tol.atol if atol is None else atol, tol.rtol if rtol is None else rtol)


def diff_stats(onnx_out: np.ndarray, eager_out: np.ndarray) -> tuple[float, float, float]:
    """-> (max_abs, max_rel, scale = max |eager|); empty tensors differ by 0."""
    a, b = np.asarray(onnx_out, np.float64), np.asarray(eager_out, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    if a.size == 0:
        return 0.0, 0.0, 0.0
    max_abs = float(np.max(np.abs(a - b)))
    scale = float(np.max(np.abs(b)))
    return max_abs, (max_abs / scale if scale > 0 else (0.0 if max_abs == 0 else math.inf)), scale


def call_graph(graphs: Graphs, graph: str, inputs: dict) -> dict:
    """Call one graph of `graphs` with inputs by ONNX name -> outputs by ONNX name."""
    if graph == "backbone":
        feats = graphs.backbone(inputs["images"])
        return dict(zip(feature_names(len(feats)), feats))
    if graph == "decoder":
        feats = [inputs[n] for n in feature_names(int(graphs.config["fpn_levels"]))]
        out = graphs.decoder(feats, inputs["model_to_img"], inputs["track_query"], inputs["track_ref"])
        return {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
    if graph == "lmm":
        return {"moved_query": graphs.lmm(inputs["query"], inputs["transform"])}
    assert graph == "track_embedding", graph
    return {"embedded_query": graphs.track_embedding(inputs["query"])}


class GraphComparer:
    """A tracker recorder: sends every eager graph call's inputs to the ONNX graphs too and keeps, per graph
    and output, the worst difference and per frame the rows; `last_decoder` is the ONNX decoder output.
    With variant.chain the ONNX decoder gets the ONNX backbone's features of the frame instead of the eager ones."""

    def __init__(self, onnx_graphs: Graphs, atol: float | None = None, rtol: float | None = None,
                 variant: Variant = VARIANTS["fp32"]):
        self.onnx = onnx_graphs
        self.atol, self.rtol = atol, rtol
        self.variant = variant
        self.frame = 0
        self.rows: list[dict] = []
        self.last_decoder: dict | None = None
        self._feats: dict | None = None

    def __call__(self, graph: str, inputs: dict, outputs: dict) -> None:
        if graph == "decoder" and self.variant.chain:
            inputs = {**inputs, **self._feats}
        theirs = call_graph(self.onnx, graph, inputs)
        if graph == "backbone":
            self._feats = theirs
        if graph == "decoder":
            self.last_decoder = theirs
        rows_in = {"backbone": None, "decoder": "track_query"}.get(graph, "query")  # the input whose axis 0 is T
        tracks = None if rows_in is None else int(inputs[rows_in].shape[0])
        for name, eager_out in outputs.items():
            max_abs, max_rel, scale = diff_stats(theirs[name], eager_out)
            tol = tolerance_for(graph, name, self.atol, self.rtol, self.variant.graph_tolerances)
            self.rows.append({"frame": self.frame, "graph": graph, "output": name, "tracks": tracks,
                              "max_abs": max_abs, "max_rel": max_rel, "scale": scale,
                              "ok": tol.allows(max_abs, scale)})

    def summary(self) -> list[dict]:
        """One row per (graph, output): worst max_abs and max_rel over frames, the tolerance, ok."""
        out = {}
        for r in self.rows:
            key = (r["graph"], r["output"])
            tol = tolerance_for(*key, self.atol, self.rtol, self.variant.graph_tolerances)
            s = out.setdefault(key, {"graph": key[0], "output": key[1], "calls": 0, "max_abs": 0.0, "max_rel": 0.0,
                                     "worst_frame": r["frame"], "atol": tol.atol, "rtol": tol.rtol, "ok": True})
            s["calls"] += 1
            if r["max_abs"] > s["max_abs"]:
                s["max_abs"], s["worst_frame"] = r["max_abs"], r["frame"]
            s["max_rel"] = max(s["max_rel"], r["max_rel"])
            s["ok"] = s["ok"] and r["ok"]
        return list(out.values())


def _yaw(box: dict) -> float:
    qw, _, _, qz = box["rotation"]
    return 2.0 * math.atan2(qz, qw)


def _field_diffs(x: dict, y: dict) -> dict:
    """Differences of one track's two emitted boxes, per TRACK_TOLERANCES field."""
    out = {k: float(np.max(np.abs(np.subtract(x[k], y[k])))) for k in ("translation", "size", "velocity")}
    out["yaw"] = abs((_yaw(x) - _yaw(y) + math.pi) % (2 * math.pi) - math.pi)
    out["score"] = abs(x["tracking_score"] - y["tracking_score"])
    return out


def compare_boxes(eager: list[dict], onnx: list[dict], tolerances: dict = TRACK_TOLERANCES) -> list[str]:
    """Problems between two frames of emitted boxes (same ids, class, and numbers within `tolerances`)."""
    a, b = {x["tracking_id"]: x for x in eager}, {x["tracking_id"]: x for x in onnx}
    problems = []
    if set(a) != set(b):
        only_e, only_o = sorted(set(a) - set(b), key=int), sorted(set(b) - set(a), key=int)
        problems.append(f"emitted ids differ: eager only {only_e}, onnx only {only_o}")
    for tid in sorted(set(a) & set(b), key=int):
        if a[tid]["tracking_name"] != b[tid]["tracking_name"]:
            problems.append(f"track {tid} class eager {a[tid]['tracking_name']} vs onnx {b[tid]['tracking_name']}")
        for k, d in _field_diffs(a[tid], b[tid]).items():
            if d > tolerances[k]:
                problems.append(f"track {tid} {k} differs by {d:.3g} (tolerance {tolerances[k]:g})")
    return problems


def max_box_diffs(eager: list[dict], onnx: list[dict]) -> dict:
    """Largest difference of each emitted field over the ids both emitted."""
    a, b = {x["tracking_id"]: x for x in eager}, {x["tracking_id"]: x for x in onnx}
    out = {k: 0.0 for k in TRACK_TOLERANCES}
    for tid in set(a) & set(b):
        for k, d in _field_diffs(a[tid], b[tid]).items():
            out[k] = max(out[k], d)
    return out


def _pair(x: float, y: float) -> str:
    digits = 4
    while digits < 8 and f"{x:.{digits}f}" == f"{y:.{digits}f}":
        digits += 1
    return f"eager {x:.{digits}f} vs onnx {y:.{digits}f}"


def threshold_flips(track_ids: np.ndarray, eager_logits: np.ndarray, onnx_logits: np.ndarray, num_queries: int,
                    th: TrackerThresholds, eager_boxes: np.ndarray | None = None,
                    onnx_boxes: np.ndarray | None = None) -> list[str]:
    """Decisions the two decoder outputs take differently: rows [0, Q) against birth, track rows against
    keep (miss / emitted) and birth (misses reset), and with nms_radius (given the decoded boxes) the
    duplicate decisions. Scores are the tracker's own (runtime.tracking.suppression.row_scores, float32), so a flip is
    reported exactly when the two trackers decide differently."""
    se, so = row_scores(eager_logits)[0], row_scores(onnx_logits)[0]  # [N]
    out = []
    if th.nms_radius > 0 and eager_boxes is not None and onnx_boxes is not None:
        out += _duplicate_flips(track_ids, eager_logits, onnx_logits, eager_boxes, onnx_boxes, num_queries, th)
    for q in range(num_queries):
        if (se[q] >= th.birth) != (so[q] >= th.birth):
            born = "eager" if se[q] >= th.birth else "onnx"
            out.append(f"query {q} score {_pair(float(se[q]), float(so[q]))} across birth={th.birth:g} "
                       f"(a track is born in {born} only)")
    for j, tid in enumerate(track_ids):
        x, y = se[num_queries + j], so[num_queries + j]
        for name, value in (("keep", th.keep), ("birth", th.birth)):
            if (x >= value) != (y >= value):
                out.append(f"track {int(tid)} score {_pair(float(x), float(y))} across {name}={value:g}")
    return out


def on_a_threshold(eager_logits: np.ndarray, onnx_logits: np.ndarray, eager_rows: np.ndarray,
                   onnx_rows: np.ndarray) -> bool:
    """Whether every decoder row's score and bird's-eye centre agree within TRACK_TOLERANCES. A decision that
    still differs then sits on a threshold (a score at birth or keep, two near-equal scores or a distance at
    nms_radius), where two fp32 implementations within tolerance of each other may fall on either side. Both
    outputs come from the same track table (stepwise: the same inputs; independent: only with the same ids in),
    so their rows match one to one."""
    se, so = (row_scores(x)[0].astype(np.float64) for x in (eager_logits, onnx_logits))
    ce, co = (np.asarray(x, np.float64)[:, :2] for x in (eager_rows, onnx_rows))
    return bool(np.abs(se - so).max(initial=0.0) <= TRACK_TOLERANCES["score"]
                and np.abs(ce - co).max(initial=0.0) <= TRACK_TOLERANCES["translation"])


def _duplicate_flips(track_ids, eager_logits, onnx_logits, eager_boxes, onnx_boxes, num_queries: int,
                     th: TrackerThresholds) -> list[str]:
    """The rows that runtime.tracking.suppression.duplicates calls a duplicate in one decoder output and not in the
    other."""
    masks = []
    for logits, boxes in ((eager_logits, eager_boxes), (onnx_logits, onnx_boxes)):
        score, label = row_scores(logits)
        born = np.flatnonzero(score[:num_queries] >= th.birth)
        dup_tracks, kept = duplicates(np.asarray(boxes)[:, :2], score, label, born, num_queries, th)
        masks.append((dup_tracks, set(born.tolist()) - set(kept.tolist())))
    (te, qe), (to, qo) = masks
    out = [f"track {int(tid)} is a duplicate (nms_radius={th.nms_radius:g}) in {'eager' if te[j] else 'onnx'} only"
           for j, tid in enumerate(track_ids) if te[j] != to[j]]
    out += [f"query {q} is a duplicate (nms_radius={th.nms_radius:g}), not born, in {'eager' if q in qe else 'onnx'} "
            "only" for q in sorted(qe ^ qo)]
    return out


def stepwise(eager: Graphs, onnx: Graphs, scene: Scene, thresholds: TrackerThresholds, atol=None, rtol=None,
             frames=None, variant: Variant = VARIANTS["fp32"]) -> dict:
    """The eager tracker drives; each graph call is repeated on onnx with the same inputs, and the frame's
    emission is also computed from the onnx decoder output on the same track state."""
    comparer = GraphComparer(onnx, atol, rtol, variant)
    tracker = Tracker(eager, thresholds, recorder=comparer)
    q = int(eager.config["num_queries"])
    per_frame = []
    for i, frame in enumerate(scene.frames if frames is None else frames):
        comparer.frame = i
        images, model_to_img = preprocess_frame(scene, frame, eager.config)
        pose = model_to_world(scene, frame, eager.config)
        tracker.predict(pose, frame.timestamp_us)
        track_ids = tracker.tracks.id.copy()
        out = tracker.decode(images, model_to_img)
        shadow = copy.copy(tracker)  # same track state and id counter; update() replaces, never mutates
        shadow.recorder = None
        theirs = comparer.last_decoder
        shadow.update(type(out)(**theirs))
        onnx_boxes = shadow.emit(pose, frame.token)
        tracker.update(out)
        eager_boxes = tracker.emit(pose, frame.token)
        problems = compare_boxes(eager_boxes, onnx_boxes)
        if problems:
            problems += threshold_flips(track_ids, out.logits, theirs["logits"], q, thresholds, out.boxes,
                                        theirs["boxes"])
        per_frame.append({"frame": i, "token": frame.token, "tracks_in": int(len(track_ids)),
                          "emitted": len(eager_boxes), "ids": sorted((b["tracking_id"] for b in eager_boxes), key=int),
                          "box_max_diff": max_box_diffs(eager_boxes, onnx_boxes), "problems": problems,
                          "on_a_threshold": bool(problems) and on_a_threshold(out.logits, theirs["logits"], out.boxes,
                                                                              theirs["boxes"])})
    tracks_ok = not any(f["problems"] and not f["on_a_threshold"] for f in per_frame) or not variant.judge_tracks
    return {"graphs": comparer.summary(), "calls": comparer.rows, "frames": per_frame,
            "ok": all(s["ok"] for s in comparer.summary()) and tracks_ok}


class _ScoreRecorder:
    def __init__(self):
        self.logits = self.boxes = None

    def __call__(self, graph: str, inputs: dict, outputs: dict) -> None:
        if graph == "decoder":
            self.logits, self.boxes = outputs["logits"], outputs["boxes"]


def run_loop(graphs: Graphs, scene: Scene, thresholds: TrackerThresholds, frames=None) -> list[dict]:
    """One tracker loop (the same steps as runtime.tracking.track_scene) keeping, per frame, what explains a
    decision."""
    rec = _ScoreRecorder()
    tracker = Tracker(graphs, thresholds, recorder=rec)
    out = []
    for frame in scene.frames if frames is None else frames:
        images, model_to_img = preprocess_frame(scene, frame, graphs.config)
        ids_in = tracker.tracks.id.copy()
        boxes = tracker.step(images, model_to_img, model_to_world(scene, frame, graphs.config), frame.timestamp_us,
                             sample_token=frame.token)
        t = tracker.tracks
        out.append({"token": frame.token, "ids_in": ids_in, "logits": rec.logits, "rows": rec.boxes, "boxes": boxes,
                    "ids": t.id.copy(), "misses": t.misses.copy()})
    return out


def independent(eager_run: list[dict], onnx_run: list[dict], num_queries: int, thresholds: TrackerThresholds) -> dict:
    """Compare two complete loops frame by frame; the first frame whose track table (ids, misses) or emission
    differs is where they part ways, explained by the threshold decisions the decoders took differently."""
    frames, first = [], None
    for i, (e, o) in enumerate(zip(eager_run, onnx_run)):
        problems = compare_boxes(e["boxes"], o["boxes"])
        same_state = np.array_equal(e["ids"], o["ids"]) and np.array_equal(e["misses"], o["misses"])
        if not same_state and not problems:
            problems.append(f"track tables differ: eager ids {e['ids'].tolist()} misses {e['misses'].tolist()}, "
                            f"onnx ids {o['ids'].tolist()} misses {o['misses'].tolist()}")
        if problems and first is None:
            why = (threshold_flips(e["ids_in"], e["logits"], o["logits"], num_queries, thresholds, e["rows"], o["rows"])
                   if np.array_equal(e["ids_in"], o["ids_in"]) else [])
            first = {"frame": i, "token": e["token"], "problems": problems,
                     "why": why or ["no threshold decision differs: the numbers drifted beyond tolerance"],
                     "on_a_threshold": bool(why) and on_a_threshold(e["logits"], o["logits"], e["rows"], o["rows"])}
        frames.append({"frame": i, "token": e["token"],
                       "eager_ids": sorted((b["tracking_id"] for b in e["boxes"]), key=int),
                       "onnx_ids": sorted((b["tracking_id"] for b in o["boxes"]), key=int),
                       "eager_tracks": e["ids"].tolist(), "onnx_tracks": o["ids"].tolist(),
                       "box_max_diff": max_box_diffs(e["boxes"], o["boxes"]), "problems": problems})
    # Parted on a threshold, the loops track different objects from then on: what follows is not compared.
    return {"frames": frames, "first_divergence": first, "ok": first is None or first["on_a_threshold"]}


def parity_report(eager: Graphs, onnx: Graphs, scene: Scene, thresholds: TrackerThresholds,
                  atol: float | None = None, rtol: float | None = None, progress=None,
                  variant: Variant = VARIANTS["fp32"]) -> dict:
    """Both comparisons over the whole scene -> the JSON-ready report ("ok" is the verdict); `eager` is the
    variant's reference (the eager model for fp32, the fp32 ONNX graphs for int8)."""
    frames = scene.frames if progress is None else progress(scene.frames, "stepwise")
    step = stepwise(eager, onnx, scene, thresholds, atol, rtol, frames, variant)
    q = int(eager.config["num_queries"])
    frames = scene.frames if progress is None else progress(scene.frames, "eager loop")
    eager_run = run_loop(eager, scene, thresholds, frames)
    frames = scene.frames if progress is None else progress(scene.frames, "onnx loop")
    onnx_run = run_loop(onnx, scene, thresholds, frames)
    ind = independent(eager_run, onnx_run, q, thresholds)
    return {"format": PARITY_FORMAT, "scene": scene.name, "frames": len(scene.frames),
            "variant": variant.name, "reference": variant.reference, "chained_decoder": variant.chain,
            "tracks_judged": variant.judge_tracks,
            "thresholds": thresholds.to_dict(), "measure": "max_abs = max|onnx - eager|; max_rel = max_abs / "
            "max|eager|; ok when max_abs <= atol + rtol * max|eager| (eager: the reference)",
            "track_tolerances": dict(TRACK_TOLERANCES),
            "stepwise": step, "independent": ind, "ok": bool(step["ok"] and (ind["ok"] or not variant.judge_tracks))}


def format_table(summary: list[dict]) -> str:
    head = f"{'graph':<16} {'output':<15} {'calls':>5} {'max abs':>10} {'max rel':>10} {'frame':>5} " \
           f"{'atol':>8} {'rtol':>8}  ok"
    lines = [head, "-" * len(head)]
    for s in summary:
        lines.append(f"{s['graph']:<16} {s['output']:<15} {s['calls']:>5} {s['max_abs']:>10.3g} {s['max_rel']:>10.3g} "
                     f"{s['worst_frame']:>5} {s['atol']:>8.2g} {s['rtol']:>8.2g}  {'yes' if s['ok'] else 'NO'}")
    return "\n".join(lines)
