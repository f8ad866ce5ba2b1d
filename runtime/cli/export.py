"""`startrack export`: checkpoint -> four ONNX graphs + manifest.json, fp32 or the int8 variant (torch and onnx are
imported inside)."""

from __future__ import annotations

import contextlib
import logging
import sys
import warnings

import click

from runtime.artifacts.formats import MANIFEST_FILE, MANIFEST_FORMAT
from runtime.cli.options import PATH, check_score_options, user_errors
from runtime.core.atomic_io import check_output, replacing_allowed
from runtime.core.errors import InputError
from runtime.core.progress import progressbar

DEFAULT_CALIBRATION_FRAMES = 32  # export.quantize.DEFAULT_CALIBRATION_FRAMES, likewise


@click.command("export")
@click.option("--ckpt", required=True, type=PATH,
              help="Checkpoint (.pt) written by `startrack init` or `startrack train`.")
@click.option("--out", required=True, type=PATH,
              help="Artifacts directory to write; replaced whole, so it must be new, empty, or an earlier export "
                   "holding nothing else (or --force).")
@click.option("--opset", type=int, default=None,
              help="ONNX opset, 18 or newer (the dynamo exporter writes an invalid Split at 17); a model with "
                   "deformable convolutions needs 19 (ONNX DeformConv) [default: 18, or 19 with DCN].")
@click.option("--precision", type=click.Choice(["fp32", "int8"]), default="fp32", show_default=True,
              help="int8: the backbone in static QDQ int8 (per-channel weights), calibrated on --calibrate; "
                   "the other graphs stay fp32.")
@click.option("--calibrate", default=None, type=PATH,
              help="With --precision int8: a folder of scene directories (or one scene) to calibrate on; never "
                   "the evaluation split. Its scene names, frame count and hash go into the manifest.")
@click.option("--calibration-frames", type=int, default=None,
              help=f"With --precision int8: at most this many frames, taken in turn from each calibration scene "
                   f"[default: {DEFAULT_CALIBRATION_FRAMES}].")
@click.option("--force", is_flag=True, help="Replace whatever directory is at --out, whatever it holds.")
@click.option("--birth", type=float, default=None,
              help="Tracker birth score written into the manifest [default: MUTR3D's 0.4].")
@click.option("--keep", type=float, default=None,
              help="Tracker keep score written into the manifest [default: MUTR3D's 0.35].")
@click.option("--max-misses", type=int, default=None,
              help="Consecutive misses before a track is removed, for the manifest [default: 5].")
@click.option("--nms-radius", type=float, default=None,
              help="Duplicate-suppression radius in metres for the manifest (not in MUTR3D) [default: 0, off].")
@click.option("--score-range-scale", type=float, default=None,
              help="Written scores decay as exp(-range / this many metres), for the manifest [default: 0, off].")
@user_errors
def export(ckpt: str, out: str, precision: str, calibrate: str | None, calibration_frames: int | None,
           opset: int | None, force: bool, birth: float | None, keep: float | None, max_misses: int | None,
           nms_radius: float | None, score_range_scale: float | None):
    """Export the four graphs (backbone, decoder, lmm, track_embedding), check each, write the manifest with
    the tracker thresholds the graphs are meant to run at."""
    check_score_options(birth=birth, keep=keep, max_misses=max_misses, nms_radius=nms_radius,
                        score_range_scale=score_range_scale)
    if precision == "int8" and calibrate is None:
        raise InputError("<command line>", "--calibrate",
                         "--precision int8 needs calibration scenes: --calibrate SCENES_DIR")
    if precision == "fp32":
        for name, value in (("--calibrate", calibrate), ("--calibration-frames", calibration_frames)):
            if value is not None:
                raise InputError("<command line>", name, "only with --precision int8")
    inputs = [("--ckpt", ckpt)] + ([("--calibrate", calibrate)] if calibrate is not None else [])
    check_output(out, "--out", kind="dir", inputs=inputs, own=(MANIFEST_FILE, MANIFEST_FORMAT),
                 force=force)  # before torch is imported
    calibration = None
    if precision == "int8":
        from export.quantize import read_calibration

        frames = DEFAULT_CALIBRATION_FRAMES if calibration_frames is None else calibration_frames
        calibration = read_calibration(calibrate, frames)  # every scene valid before the export starts
    from export.artifacts import check_out_dir, export_model
    from export.onnx_export import ExportCheckError, check_opset
    from runtime.tracking.thresholds import TrackerThresholds
    from startrack_model.checkpoint import load_checkpoint

    if opset is not None:
        check_opset(opset)
    given = {"birth": birth, "keep": keep, "max_misses": max_misses, "nms_radius": nms_radius,
             "score_range_scale": score_range_scale}
    thresholds = TrackerThresholds(**{k: v for k, v in given.items() if v is not None})
    if not force:
        check_out_dir(out)  # an earlier export with files of the user's in it needs --force too
    model, cfg, ckpt_sha = load_checkpoint(ckpt)
    if opset is not None:
        check_opset(opset, cfg)  # before any file is written: 18 cannot hold a DeformConv
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" and the like
    names = ("backbone", "decoder", "lmm", "track_embedding")
    forced = replacing_allowed(out) if force else contextlib.nullcontext()
    steps = len(names) + (0 if calibration is None else len(calibration.picks))
    with progressbar(length=steps, label="exporting", item_show_func=lambda n: n) as bar, \
            warnings.catch_warnings(), forced:
        warnings.simplefilter("ignore")  # the exporter's deprecation chatter, not the user's concern
        try:
            manifest = export_model(model, cfg, ckpt_sha, out, opset, thresholds,
                                    progress=lambda name: bar.update(1, name), calibration=calibration,
                                    calibration_progress=lambda: bar.update(1, "calibrating"))
        except ExportCheckError as e:
            click.echo(f"error: export check failed: {e}", err=True)
            sys.exit(1)
    graphs = manifest["graphs"]
    int8 = [name for name, g in graphs.items() if g["precision"] == "int8"]
    variant = "" if calibration is None else (
        f", int8 {', '.join(int8)} calibrated on {len(calibration.picks)} frames of "
        f"{len(calibration.scenes)} scene{'s' if len(calibration.scenes) != 1 else ''}")
    nms = f", nms_radius {thresholds.nms_radius:g} m" if thresholds.nms_radius else ""
    if thresholds.score_range_scale:
        nms += f", score_range_scale {thresholds.score_range_scale:g} m"
    click.echo(f"wrote {out}: {', '.join(g['file'] for g in graphs.values())}, manifest.json "
               f"(opset {manifest['opset']}, IR {manifest['ir_version']}, config {manifest['config']['name']}, "
               f"birth {thresholds.birth}, keep {thresholds.keep}{nms}{variant})")
