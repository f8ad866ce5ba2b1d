"""Score checkpoints on annotated scenes with the official metrics, at one or more tracker thresholds: the
learning curves and the threshold choices of docs/experiments.md come from here.

    python scripts/score_checkpoints.py --scenes runs/tiny/val --out curve.json runs/tiny/stage1.step*.pt \
        [--thresholds 0.4/0.35 --thresholds 0.3/0.25] [--plot curve.png --label-from-dir]

Each checkpoint's backbone runs once per frame; every threshold pair then replays the tracker loop over those
features (eager torch, the same loop as `startrack track`). Rows are appended to --out (JSON list), one per
checkpoint and threshold pair, with the overall and per-class metrics.

An experiment, not a shipped path: `--proposals K/MIN_SCORE --aux-from TRAIN_CKPT` adds K queries initialised from
the training-only auxiliary heatmap (startrack_model.aux_head.heatmap_proposals, read from the `train` state of
TRAIN_CKPT, which must have trained the same backbone) after the learned detection queries. They have zero content
and a position from the track position encoder, the form denoising trains, and the tracker treats them as detection
rows; those scoring below MIN_SCORE on the heatmap can never start a track."""

from __future__ import annotations

import json
import re
import sys
import tempfile
from pathlib import Path

import click
import numpy as np
import torch

from runtime.cli.options import decode_option, parse_thresholds
from runtime.core.atomic_io import write_json_atomic
from runtime.evaluation.metrics import TABLE_COLUMNS, evaluate
from runtime.evaluation.submission import write_submission
from runtime.scenes.reader import read_scene
from runtime.scenes.scene_dirs import find_scene_dirs
from runtime.tracking.graphs import DecoderOutput
from runtime.tracking.preprocess import model_to_world, preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.tracker import Tracker
from startrack_model.aux_head import DenseAuxHead, heatmap_proposals, load_aux_head
from startrack_model.checkpoint import load_checkpoint, read_checkpoint
from startrack_model.eager_graphs import EagerGraphs

KEYS = [key for _, key, _ in TABLE_COLUMNS]


class CachedBackbone(EagerGraphs):
    """EagerGraphs whose backbone returns features computed beforehand, in call order."""

    def __init__(self, model, feats: list[list[np.ndarray]]):
        super().__init__(model)
        self.feats = feats
        self.calls = 0

    def backbone(self, images):
        self.calls += 1
        return self.feats[self.calls - 1]


class WithProposals(CachedBackbone):
    """CachedBackbone whose decoder also runs k heatmap proposals (see the module docstring): rows [0, Q) are the
    learned detection queries, [Q, Q + k) the proposals, then the tracks, and config["num_queries"] says Q + k."""

    def __init__(self, model, feats, aux_head: DenseAuxHead, k: int, min_score: float):
        super().__init__(model, feats)
        self.aux_head, self.k, self.min_score = aux_head, k, min_score
        self.config = {**self.config, "num_queries": int(self.config["num_queries"]) + k}

    def decoder(self, feats, ego_to_img, track_query, track_ref):
        with torch.no_grad():
            heads = self.aux_head(torch.from_numpy(feats[0]))
        cfg = self.model.config
        ref, score = heatmap_proposals(*heads, ego_to_img, image_hw=(cfg.image_height, cfg.image_width),
                                       pc_range=cfg.pc_range, k=self.k, min_score=self.min_score)
        out = super().decoder(feats, ego_to_img, np.concatenate([np.zeros((self.k, track_query.shape[1]),
                                                                           np.float32), track_query]),
                              np.concatenate([ref, track_ref]))
        logits = out.logits.copy()
        q = cfg.num_queries
        logits[q:q + self.k][score < self.min_score] = -30.0  # a weak heatmap peak never starts a track
        return DecoderOutput(query=out.query, ref=out.ref, logits=logits, boxes=out.boxes)


def score(ckpt: Path, scenes: list, thresholds: list[TrackerThresholds], tmp: Path,
          proposals: tuple[DenseAuxHead, int, float] | None = None, decode: str = "reduced") -> list[dict]:
    model, _, _ = load_checkpoint(ckpt)
    graphs = EagerGraphs(model)
    per_scene = []
    for scene in scenes:
        frames = [preprocess_frame(scene, fr, graphs.config, decode=decode) for fr in scene.frames]
        per_scene.append((scene, frames, [graphs.backbone(images) for images, _ in frames]))
    rows = []
    for th in thresholds:
        paths, boxes = [], 0
        for scene, frames, feats in per_scene:
            tracker = Tracker(WithProposals(model, feats, *proposals) if proposals else CachedBackbone(model, feats),
                              th)
            results = {fr.token: tracker.step(images, e2i, model_to_world(scene, fr, graphs.config), fr.timestamp_us,
                                              sample_token=fr.token)
                       for fr, (images, e2i) in zip(scene.frames, frames)}
            paths.append(tmp / f"{scene.name}.json")
            write_submission(paths[-1], results)
            boxes += sum(map(len, results.values()))
        row = {"checkpoint": str(ckpt), "step": int(read_checkpoint(ckpt)["meta"].get("step", 0)),
               "birth": th.birth, "keep": th.keep, "nms_radius": th.nms_radius,
               "score_range_scale": th.score_range_scale, "decode": decode, "boxes": boxes}
        if proposals:
            row.update(proposals=proposals[1], proposal_min_score=proposals[2])
        if boxes:
            summary = evaluate(paths, [s.root for s in scenes])
            row.update({k: _num(summary[k]) for k in KEYS})
            row["per_class"] = {k: {c: _num(v) for c, v in summary["label_metrics"][k].items()} for k in KEYS}
        else:
            row.update({k: None for k in KEYS})
        rows.append(row)
        click.echo(f"{ckpt.name} step {row['step']} birth {th.birth} keep {th.keep} nms {th.nms_radius} "
                   f"scale {th.score_range_scale}"
                   + (f" proposals {proposals[1]}/{proposals[2]}" if proposals else "") + ": "
                   + " ".join(f"{k} {row[k]}" for k in ("amota", "recall", "mota", "ids")), err=True)
    return rows


def _num(x):
    x = float(x)
    return None if np.isnan(x) else x


def plot(rows: list[dict], path: Path, label_of) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    groups: dict[str, list[dict]] = {}
    for r in rows:
        nms = f"/{r['nms_radius']}" if r.get("nms_radius") else ""
        groups.setdefault(f"{label_of(r)} @ {r['birth']}/{r['keep']}{nms}", []).append(r)
    for name, rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["step"])
        for ax, key in zip(axes, ("amota", "recall")):
            ax.plot([r["step"] for r in rs], [r[key] or 0.0 for r in rs], marker="o", label=name)
    for ax, key in zip(axes, ("AMOTA", "RECALL")):
        ax.set_xlabel("optimiser step")
        ax.set_ylabel(key)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


@click.command()
@click.argument("checkpoints", nargs=-1, required=True)
@click.option("--scenes", required=True, multiple=True, help="Annotated scene directories or folders of them.")
@click.option("--out", required=True, help="JSON list of rows; new rows are appended.")
@click.option("--thresholds", "pairs", multiple=True, default=("0.4/0.35",), show_default=True,
              help="birth/keep[/nms_radius[/score_range_scale]] (metres), repeatable.")
@click.option("--threads", default=2, show_default=True)
@click.option("--plot", "plot_path", default=None, help="Also draw AMOTA and recall against the step (PNG).")
@click.option("--label-from-dir", is_flag=True, help="Label curves by the checkpoint's folder (one per arm).")
@click.option("--proposals", "proposal_spec", default=None, metavar="K/MIN_SCORE",
              help="Experiment: add K heatmap-initialised queries (needs --aux-from).")
@click.option("--aux-from", default=None, help="Training checkpoint whose auxiliary head makes the proposals.")
@decode_option
def main(checkpoints, scenes, out, pairs, threads, plot_path, label_from_dir, proposal_spec, aux_from, decode):
    torch.set_num_threads(threads)
    thresholds = [parse_thresholds(p) for p in pairs]
    proposals = None
    if (proposal_spec is None) != (aux_from is None):
        raise click.UsageError("--proposals and --aux-from go together")
    if proposal_spec:
        k, min_score = proposal_spec.split("/")
        proposals = (load_aux_head(Path(aux_from)), int(k), float(min_score))
    scene_objs = [read_scene(d) for d in find_scene_dirs(scenes)]
    out_path = Path(out)
    rows = json.loads(out_path.read_text()) if out_path.exists() else []
    with tempfile.TemporaryDirectory() as tmp:
        for ckpt in checkpoints:
            rows += score(Path(ckpt), scene_objs, thresholds, Path(tmp), proposals, decode)
            write_json_atomic(out_path, rows, indent=1)
    if plot_path:
        label_of = (lambda r: Path(r["checkpoint"]).parent.name) if label_from_dir else (
            lambda r: re.sub(r"\.step\d+", "", Path(r["checkpoint"]).stem))
        plot(rows, Path(plot_path), label_of)


if __name__ == "__main__":
    sys.exit(main())
