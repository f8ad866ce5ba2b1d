"""`startrack parity`: eager torch vs the exported ONNX graphs over one scene, or for an int8 artifact the fp32
ONNX graphs of the same checkpoint vs the int8 ones; the graphs on onnxruntime or OpenVINO (torch is imported
inside)."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import sys
import tempfile
import warnings
from pathlib import Path

import click
import numpy as np

from runtime.artifacts.checked_graphs import CheckedGraphs
from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.artifacts.providers import open_graphs
from runtime.cli.options import PATH, provider_options, user_errors
from runtime.core.atomic_io import check_output, write_json_atomic
from runtime.core.errors import InputError
from runtime.core.progress import progressbar
from runtime.scenes.reader import read_scene
from runtime.tracking.graphs import GRAPH_NAMES

ON_A_THRESHOLD = "every decoder row within the track tolerances of score and position, not a failure"

_HELP = """Compare the eager model with the ONNX graphs over a scene, two ways (an int8
artifact: the fp32 ONNX graphs of the same checkpoint with the int8 ones, below).

\b
stepwise: the eager tracker drives; at every frame each ONNX graph gets the eager
  run's exact inputs; per graph and output the largest difference is kept, and the
  tracks the frame would emit from the ONNX decoder output are compared too.
independent: the eager and the ONNX tracker loops run on their own; the first frame
  where they part ways is reported with the threshold decision that flipped.
A decision that differs while every decoder row's score and bird's-eye centre agree
within the track tolerances below sits on a threshold: it is reported, not failed
(two fp32 implementations within tolerance may fall on either side of it).

\b
Measures: max_abs = max|onnx - eager|, max_rel = max_abs / max|eager| (relative to the
largest eager magnitude of that output). An output passes when
max_abs <= atol + rtol * max|eager|. Defaults (atol, rtol) per output:
  backbone feat*                   (0, 1e-4)
  decoder query, logits            (5e-3, 0)
  decoder ref                      (1e-4, 0)
  decoder boxes                    (5e-3, 1e-5)
  lmm moved_query                  (1e-4, 1e-5)
  track_embedding embedded_query   (1e-4, 1e-5)
--atol / --rtol replace that value for every output. Emitted tracks must have the
same ids and classes, and agree within 0.01 m (translation, size), 0.01 rad (yaw),
0.01 m/s (velocity) and 0.001 (score).

\b
An int8 artifact (manifest precision int8) is compared with fp32 ONNX graphs of the
same checkpoint: --reference DIR, or exported from --ckpt into a temporary folder.
Its decoder gets the int8 backbone's own features. Bounds (twice the largest
difference measured on calibration-disjoint frames of the shipped model):
  backbone feat*                   (0, 0.46)
  decoder query                    (5.4, 0)
  decoder ref                      (0.086, 0)
  decoder logits                   (2.2, 0)
  decoder boxes                    (6.6, 0)
  lmm, track_embedding             as fp32
Its emitted tracks and loops are reported but not judged: int8 takes some
threshold decisions differently, which AMOTA scores.

\b
--provider openvino runs the graphs on OpenVINO, compared with the eager model of
--ckpt, or with the fp32 onnxruntime graphs of the same checkpoint (--reference).
At f32 (--precision-hint f32, or a CPU without native bf16) the fp32 tolerances
apply. With the backbone in bf16 (auto on a CPU with AMX or AVX512-BF16, or
--precision-hint bf16) its decoder gets the bf16 backbone's own features, and the
bounds are twice the largest difference over the 8 held-out scenes
(synth --seed 2000 --scenes 8 --frames 40), against the fp32 onnxruntime graphs:
  backbone feat*                   (0, 0.040)
  decoder query                    (3.9, 0)
  decoder ref                      (0.12, 0)
  decoder logits                   (2.9, 0)
  decoder boxes                    (12, 0)
  lmm, track_embedding             as fp32
Its emitted tracks and loops are reported but not judged, as for int8. The report
records each graph's precision as OpenVINO reads it back (compute_precision).

Exit 0 when everything is within tolerance, 1 when not, 2 on bad input."""


@click.command("parity", help=_HELP)
@click.option("--ckpt", default=None, type=PATH,
              help="Checkpoint (.pt) the artifacts were exported from (required unless --reference is given).")
@click.option("--onnx", "onnx_dir", required=True, type=PATH, help="Artifacts directory written by `startrack export`.")
@click.option("--reference", "reference_dir", default=None, type=PATH,
              help="The fp32 artifacts of the same checkpoint to compare with, on onnxruntime: for an int8 artifact "
                   "(default: exported from --ckpt into a temporary folder) or with --provider openvino (default: "
                   "the eager model of --ckpt).")
@click.option("--scene", "scene_dir", required=True, type=PATH, help="Scene directory (startrack.scene/1).")
@click.option("--atol", type=float, default=None, help="Absolute tolerance for every graph output.")
@click.option("--rtol", type=float, default=None, help="Tolerance relative to max|eager| for every graph output.")
@click.option("--report", default=None, type=PATH,
              help="Write the full report (per graph, frame and output) as JSON here.")
@provider_options
@user_errors
def parity(ckpt: str | None, onnx_dir: str, reference_dir: str | None, scene_dir: str, atol: float | None,
           rtol: float | None, report: str | None, provider: str, precision_hint: str | None):
    if report is not None:
        given = [("--ckpt", ckpt), ("--onnx", onnx_dir), ("--reference", reference_dir), ("--scene", scene_dir)]
        check_output(report, "--report", inputs=[(k, v) for k, v in given if v is not None])
    for name, value in (("--atol", atol), ("--rtol", rtol)):
        if value is not None and not value >= 0:
            raise InputError("<command line>", name, f"expected a number >= 0, got {value}")
    onnx = open_graphs(onnx_dir, provider, precision_hint=precision_hint)
    variant = onnx.variant
    if reference_dir is not None and variant != "int8" and provider != "openvino":
        raise InputError("<command line>", "--reference", f"only for an int8 artifact or with --provider openvino; "
                                                          f"{onnx_dir} is fp32 and is compared with the eager model "
                                                          "of --ckpt")
    if provider == "openvino":
        click.echo(onnx.summary(), err=True)
    if ckpt is None and reference_dir is None:
        raise InputError("<command line>", "--ckpt", "missing: the checkpoint the artifacts were exported from")
    scene = read_scene(scene_dir)
    if ckpt is not None and not Path(ckpt).is_file():
        raise InputError(ckpt, "file", "checkpoint not found")
    from export.parity import VARIANTS, format_table, parity_report

    def progress(frames, label):
        with progressbar(frames, label=label) as bar:
            yield from bar

    with contextlib.ExitStack() as stack:
        onnx_reference = reference_dir is not None or variant == "int8"
        if onnx_reference:  # the reference runs on onnxruntime, on the CPU beside OpenVINO
            reference, ckpt_sha = _fp32_reference(onnx, onnx_dir, reference_dir, ckpt,
                                                  "cpu" if provider == "openvino" else provider, stack)
        else:
            from startrack_model.checkpoint import load_checkpoint
            from startrack_model.eager_graphs import EagerGraphs

            model, _, ckpt_sha = load_checkpoint(ckpt)
            reference = EagerGraphs(model)
        if ckpt_sha != onnx.manifest.checkpoint_sha256:
            click.echo(f"warning: {onnx_dir} was exported from another checkpoint (sha256 "
                       f"{onnx.manifest.checkpoint_sha256[:12]}..., {ckpt} is {ckpt_sha[:12]}...)", err=True)
        if reference.config != onnx.config:
            raise InputError(Path(onnx_dir) / "manifest.json", "config",
                             f"differs from the config of {reference_dir or ckpt}")
        chosen = dataclasses.replace(VARIANTS[variant], reference="fp32 onnx" if onnx_reference else "eager torch")
        result = parity_report(reference, onnx, scene, onnx.thresholds, atol, rtol, progress, chosen)
    result.update(ckpt=None if ckpt is None else str(ckpt), checkpoint_sha256=ckpt_sha, onnx=str(onnx_dir),
                  reference_dir=None if reference_dir is None else str(reference_dir),
                  precision=onnx.manifest.precision, provider=provider,
                  precision_hint=(precision_hint or "auto") if provider == "openvino" else None,
                  compute_precision=onnx.precision)
    click.echo(format_table(result["stepwise"]["graphs"]))
    called = {s["graph"] for s in result["stepwise"]["graphs"]}
    idle = [g for g in GRAPH_NAMES if g not in called]
    if idle:
        click.echo(f"not called (no tracks on any frame): {', '.join(idle)}")
    step_bad = [f for f in result["stepwise"]["frames"] if f["problems"]]
    line = f"stepwise tracks: {len(scene.frames) - len(step_bad)}/{len(scene.frames)} frames identical"
    if step_bad:
        line += f"; first difference at frame {step_bad[0]['frame']}: {'; '.join(step_bad[0]['problems'][:3])}"
        edge = sum(f["on_a_threshold"] for f in step_bad)
        line += f" ({edge} of the {len(step_bad)} on a threshold: {ON_A_THRESHOLD})" if edge else ""
    click.echo(line)
    first = result["independent"]["first_divergence"]
    if first is None:
        click.echo(f"independent loops: identical ids on all {len(scene.frames)} frames, boxes within tolerance")
    else:
        click.echo(f"independent loops part ways at frame {first['frame']} ({first['token']}): "
                   f"{first['problems'][0]}; why: {'; '.join(first['why'][:3])}"
                   + (f" (on a threshold: {ON_A_THRESHOLD}; not compared after it)" if first["on_a_threshold"] else ""))
    if report:
        write_json_atomic(report, _plain(result), indent=1)
        click.echo(f"report written to {report}", err=True)
    if not chosen.judge_tracks:
        click.echo(f"{variant}: judged on the graph outputs against the {chosen.reference} graphs; emitted tracks "
                   "and loops are reported, not judged (threshold decisions near birth/keep differ; AMOTA scores "
                   "them)")
    click.echo("parity: OK" if result["ok"] else "parity: FAILED")
    sys.exit(0 if result["ok"] else 1)


def _fp32_reference(onnx: CheckedGraphs, onnx_dir: str, reference_dir: str | None, ckpt: str | None, provider: str,
                    stack: contextlib.ExitStack) -> tuple[OrtGraphs, str]:
    """The fp32 onnxruntime graphs an int8 artifact (or OpenVINO's graphs, given --reference) is compared with:
    --reference, or --ckpt exported into a temporary folder (removed with `stack`) -> (graphs, checkpoint
    sha256)."""
    if reference_dir is None:
        from export.artifacts import export_model
        from startrack_model.checkpoint import load_checkpoint

        model, cfg, ckpt_sha = load_checkpoint(ckpt)
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" and the like
        reference_dir = str(Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="startrack-fp32-"))) / "fp32")
        with progressbar(length=4, label="fp32 reference", item_show_func=lambda n: n) as bar, \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation chatter
            export_model(model, cfg, ckpt_sha, reference_dir, progress=lambda name: bar.update(1, name))
        return OrtGraphs(reference_dir, provider=provider), ckpt_sha
    reference = OrtGraphs(reference_dir, provider=provider)
    where = Path(reference_dir) / "manifest.json"
    if reference.manifest.variant != "fp32":
        raise InputError(where, "graphs", f"--reference must be fp32 graphs; it has int8 "
                                          f"{[g for g, p in reference.manifest.precision.items() if p == 'int8']}")
    if reference.manifest.checkpoint_sha256 != onnx.manifest.checkpoint_sha256:
        raise InputError(where, "checkpoint_sha256", f"the reference comes from another checkpoint than {onnx_dir} "
                                                     f"({reference.manifest.checkpoint_sha256[:12]}... vs "
                                                     f"{onnx.manifest.checkpoint_sha256[:12]}...)")
    if ckpt is not None:
        from runtime.core.regular_files import file_sha256

        return reference, file_sha256(ckpt)
    return reference, reference.manifest.checkpoint_sha256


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
