"""`startrack parity`: eager torch vs the exported ONNX graphs over one scene (torch is imported inside)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import click
import numpy as np

from runtime.atomic_io import check_output, write_json_atomic
from runtime.commands import PATH, user_errors
from runtime.progress import progressbar
from runtime.errors import InputError
from runtime.graphs import GRAPH_NAMES
from runtime.ort_graphs import OrtGraphs
from runtime.scene import read_scene

_HELP = """Compare the eager model with the ONNX graphs over a scene, two ways.

\b
stepwise: the eager tracker drives; at every frame each ONNX graph gets the eager
  run's exact inputs; per graph and output the largest difference is kept, and the
  tracks the frame would emit from the ONNX decoder output are compared too.
independent: the eager and the ONNX tracker loops run on their own; the first frame
  where they part ways is reported with the threshold decision that flipped.

\b
Measures: max_abs = max|onnx - eager|, max_rel = max_abs / max|eager| (relative to the
largest eager magnitude of that output). An output passes when
max_abs <= atol + rtol * max|eager|. Defaults (atol, rtol) per output:
  backbone feat*                   (0, 1e-4)
  decoder query, logits            (2e-3, 0)
  decoder ref                      (1e-4, 0)
  decoder boxes                    (2e-3, 1e-5)
  lmm moved_query                  (1e-4, 1e-5)
  track_embedding embedded_query   (1e-4, 1e-5)
--atol / --rtol replace that value for every output. Emitted tracks must have the
same ids and classes, and agree within 0.01 m (translation, size), 0.01 rad (yaw),
0.01 m/s (velocity) and 0.001 (score).

Exit 0 when everything is within tolerance, 1 when not, 2 on bad input."""


@click.command("parity", help=_HELP)
@click.option("--ckpt", required=True, type=PATH, help="Checkpoint (.pt) the artifacts were exported from.")
@click.option("--onnx", "onnx_dir", required=True, type=PATH, help="Artifacts directory written by `startrack export`.")
@click.option("--scene", "scene_dir", required=True, type=PATH, help="Scene directory (startrack.scene/1).")
@click.option("--atol", type=float, default=None, help="Absolute tolerance for every graph output.")
@click.option("--rtol", type=float, default=None, help="Tolerance relative to max|eager| for every graph output.")
@click.option("--report", default=None, type=PATH,
              help="Write the full report (per graph, frame and output) as JSON here.")
@click.option("--provider", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="onnxruntime execution provider.")
@user_errors
def parity(ckpt: str, onnx_dir: str, scene_dir: str, atol: float | None, rtol: float | None, report: str | None,
           provider: str):
    if report is not None:
        check_output(report, "--report", inputs=[("--ckpt", ckpt), ("--onnx", onnx_dir), ("--scene", scene_dir)])
    for name, value in (("--atol", atol), ("--rtol", rtol)):
        if value is not None and not value >= 0:
            raise InputError("<command line>", name, f"expected a number >= 0, got {value}")
    onnx = OrtGraphs(onnx_dir, provider=provider)
    scene = read_scene(scene_dir)
    if not Path(ckpt).is_file():
        raise InputError(ckpt, "file", "checkpoint not found")
    from export.parity import format_table, parity_report
    from startrack_model.checkpoint import load_checkpoint
    from startrack_model.eager_graphs import EagerGraphs

    model, _, ckpt_sha = load_checkpoint(ckpt)
    if ckpt_sha != onnx.manifest.checkpoint_sha256:
        click.echo(f"warning: {onnx_dir} was exported from another checkpoint (sha256 "
                   f"{onnx.manifest.checkpoint_sha256[:12]}..., {ckpt} is {ckpt_sha[:12]}...)", err=True)
    eager = EagerGraphs(model)
    if eager.config != onnx.config:
        raise InputError(Path(onnx_dir) / "manifest.json", "config", f"differs from the config of {ckpt}")

    def progress(frames, label):
        with progressbar(frames, label=label) as bar:
            yield from bar

    result = parity_report(eager, onnx, scene, onnx.thresholds, atol, rtol, progress)
    result.update(ckpt=str(ckpt), checkpoint_sha256=ckpt_sha, onnx=str(onnx_dir))
    click.echo(format_table(result["stepwise"]["graphs"]))
    called = {s["graph"] for s in result["stepwise"]["graphs"]}
    idle = [g for g in GRAPH_NAMES if g not in called]
    if idle:
        click.echo(f"not called (no tracks on any frame): {', '.join(idle)}")
    step_bad = [f for f in result["stepwise"]["frames"] if f["problems"]]
    line = f"stepwise tracks: {len(scene.frames) - len(step_bad)}/{len(scene.frames)} frames identical"
    if step_bad:
        line += f"; first difference at frame {step_bad[0]['frame']}: {'; '.join(step_bad[0]['problems'][:3])}"
    click.echo(line)
    first = result["independent"]["first_divergence"]
    if first is None:
        click.echo(f"independent loops: identical ids on all {len(scene.frames)} frames, boxes within tolerance")
    else:
        click.echo(f"independent loops part ways at frame {first['frame']} ({first['token']}): "
                   f"{first['problems'][0]}; why: {'; '.join(first['why'][:3])}")
    if report:
        write_json_atomic(report, _plain(result), indent=1)
        click.echo(f"report written to {report}", err=True)
    click.echo("parity: OK" if result["ok"] else "parity: FAILED")
    sys.exit(0 if result["ok"] else 1)


def _plain(obj):
    """numpy scalars/arrays -> JSON numbers/lists; inf (an output that should be all zeros is not) -> a string."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj
