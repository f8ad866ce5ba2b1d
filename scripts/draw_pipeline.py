"""Draw the deployed pipeline (four ONNX graphs in onnxruntime, the numpy tracker loop around them) as one PNG.

Run: python scripts/draw_pipeline.py [--out docs/pipeline.png]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyBboxPatch  # noqa: E402

ONNX = dict(face="#dce9f8", edge="#1f5fa8", style="-", tag="ONNX graph, onnxruntime")
HOST = dict(face="#fdf0d8", edge="#a86400", style="--", tag="host, numpy")
ARROW = "#333333"


def box(ax, x, y, w, h, title, body, kind, size=10.5):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0,rounding_size=0.12", lw=2,
                                facecolor=kind["face"], edgecolor=kind["edge"], linestyle=kind["style"]))
    ax.text(x + 0.12, y + h - 0.1, title, ha="left", va="top", fontsize=12.5, fontweight="bold",
            color=kind["edge"])
    ax.text(x + w - 0.1, y + 0.08, kind["tag"], ha="right", va="bottom", fontsize=10, style="italic",
            color=kind["edge"])
    ax.text(x + 0.12, y + h - 0.5, body, ha="left", va="top", fontsize=size, linespacing=1.35)


def arrow(ax, *points, label=None, at=None, ha="left", va="center", color=ARROW):
    """A polyline through points with an arrowhead at the last one; label at `at`."""
    for (x0, y0), (x1, y1) in zip(points[:-2], points[1:-1]):
        ax.plot([x0, x1], [y0, y1], color=color, lw=1.8, solid_capstyle="butt")
    ax.annotate("", xy=points[-1], xytext=points[-2],
                arrowprops=dict(arrowstyle="-|>", color=color, lw=1.8, mutation_scale=18, shrinkA=0, shrinkB=0))
    if label:
        ax.text(*at, label, ha=ha, va=va, fontsize=10, family="monospace", color="#111111", linespacing=1.3)


def draw(out: Path) -> None:
    fig = plt.figure(figsize=(16, 10), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 16)
    ax.set_ylim(0, 10)
    ax.axis("off")
    ax.text(0.2, 9.75, "startrack at inference: Tracker.step(frame t) = 1 predict -> 2 decode -> 3 update -> 4 emit",
            ha="left", va="center", fontsize=15, fontweight="bold")

    # top row: frame input, the two per-frame graphs, the lifecycle
    box(ax, 0.2, 6.0, 2.3, 2.6, "frame t", "scene.json + 6 camera\nimages (JPEG/PNG)\n\n"
        "preprocess_frame:\nopencv decode, resize\nto the config's size;\nframe t+1 prefetched\n"
        "in a thread", HOST, size=10)
    box(ax, 3.6, 6.0, 2.3, 2.6, "2 backbone", "backbone.onnx\n\nResNet + FPN\n\nuint8 cast and\n"
        "normalisation are\ninside the graph", ONNX)
    box(ax, 7.3, 6.0, 3.1, 2.6, "2 decoder step", "decoder.onnx\nDETR3D decoder\n\nQ learned detection\nqueries "
        "(inside the graph)\n+ T track queries;\nrows N = Q + T", ONNX)
    box(ax, 11.5, 6.0, 4.3, 2.6, "3 Tracker.update: lifecycle",
        "score = highest class sigmoid of a row\n"
        "birth: detection row >= birth (0.4) -> new id\n"
        "keep: track < keep (0.35) counts a miss,\n   >= birth resets; removed at max_misses (5)\n"
        "duplicates (nms_radius, same class, BEV):\n   a track misses, a detection is not born\n"
        "at most max_tracks (1000), highest scores\n"
        "(all from manifest.json thresholds)", HOST, size=10)

    # bottom: the track state and the motion that carries it into the next frame
    box(ax, 11.5, 2.7, 4.3, 2.2, "track table: state carried to t+1",
        "TrackTable, one row per track:\nquery [T, C]  ref [T, 3]  box [T, 10]\nscore  label  id  misses\n"
        "+ next_id, the previous pose\n  and timestamp_us", HOST, size=10)
    box(ax, 12.6, 0.2, 3.2, 2.0, "4 Tracker.emit", "score >= keep, not a duplicate,\nhighest first, <= 500;"
        "\nmodel frame -> world, tracking_score\nx exp(-range / score_range_scale)\n-> nuScenes submission boxes", HOST,
        size=10)
    box(ax, 3.1, 0.6, 3.2, 2.7, "1 geometry (motion)",
        "dt from timestamp_us\nobject_tf = object_motion(vx, vy, dt)\nego_tf = ego_motion(prev pose, pose)\n"
        "move_reference_points(ref,\n    object_tf, ego_tf, pc_range)\nrigid_to_9d(object_tf), then\n"
        "    rigid_to_9d(ego_tf)", HOST, size=10)
    box(ax, 7.3, 1.6, 3.1, 1.7, "1 LMM (TfNet)", "lmm.onnx\nquery, transform -> moved_query\ncalled twice: "
        "object motion,\nthen ego motion", ONNX, size=10)
    box(ax, 7.3, 3.8, 3.1, 1.4, "1 track embedding", "track_embedding.onnx\nevery carried track (born, kept)\n"
        "t + FFN([t, e]) -> embedded_query",
        ONNX, size=10)

    # data flow of frame t
    arrow(ax, (2.5, 6.9), (3.6, 6.9), label="images\nuint8\n[6, H, W, 3]", at=(2.57, 7.45), va="center")
    arrow(ax, (1.35, 8.6), (1.35, 9.1), (8.0, 9.1), (8.0, 8.6), label="model_to_img [6, 4, 4]  (projection "
          "matrices, model frame -> image)", at=(3.6, 9.28))
    arrow(ax, (5.9, 6.9), (7.3, 6.9), label="feat0 ..\nfeat{L-1}\n[6, C,\n H_l, W_l]", at=(5.97, 7.6))
    arrow(ax, (10.4, 6.9), (11.5, 6.9), label="query\n [N, C]\nref\n [N, 3]\nlogits\n [N, K]\nboxes\n [N, 10]",
          at=(10.47, 7.65))
    arrow(ax, (12.3, 6.0), (12.3, 4.9), label="survivors take their row's\nquery, ref, box; births join",
          at=(12.4, 5.45))
    arrow(ax, (14.2, 2.7), (14.2, 2.2))
    # the frame-to-frame loop: the table is carried into frame t+1 by predict
    arrow(ax, (12.1, 2.7), (12.1, 1.25), (6.3, 1.25), label="ref, box vx vy (carried to t+1)",
          at=(7.3, 1.0), va="center")
    arrow(ax, (11.5, 3.0), (10.4, 3.0), label="query\n(to t+1)", at=(10.47, 3.55))
    arrow(ax, (6.3, 2.5), (7.3, 2.5), label="transform\n[T, 9]", at=(6.36, 2.9))
    arrow(ax, (8.85, 3.3), (8.85, 3.8), label="moved_query", at=(8.95, 3.55))
    arrow(ax, (8.85, 5.2), (8.85, 6.0), label="embedded_query\n= track_query [T, C]", at=(8.95, 5.6))
    arrow(ax, (4.7, 3.3), (4.7, 5.5), (7.7, 5.5), (7.7, 6.0), label="moved ref =\ntrack_ref [T, 3]",
          at=(4.8, 4.6))
    arrow(ax, (0.9, 6.0), (0.9, 2.9), (3.1, 2.9), label="model_to_world,\ntimestamp_us", at=(1.0, 4.6))

    # legend and shape key
    for i, kind in enumerate((ONNX, HOST)):
        ax.add_patch(FancyBboxPatch((0.25, 1.75 - 0.55 * i), 0.5, 0.35, boxstyle="round,pad=0,rounding_size=0.06",
                                    lw=2, facecolor=kind["face"], edgecolor=kind["edge"], linestyle=kind["style"]))
        ax.text(0.9, 1.92 - 0.55 * i, kind["tag"], va="center", fontsize=10.5)
    ax.text(0.25, 0.95, "V = 6 cameras, T tracks,\nN = Q + T rows (tiny:\nC 128, Q 100, K 7, L 3)",
            va="top", fontsize=10, linespacing=1.3)

    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise
    finally:
        plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "pipeline.png",
                        help="PNG to write (default: docs/pipeline.png)")
    draw(parser.parse_args().out)


if __name__ == "__main__":
    main()
