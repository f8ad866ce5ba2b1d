"""Official nuScenes tracking metrics (nuscenes-devkit TrackingEval, config tracking_nips_2019) over our scenes:
the scenes become a temporary nuScenes dataroot with a custom split, the submission is scored unchanged."""

from __future__ import annotations

import contextlib
import io
import math
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Iterable

from runtime.core.atomic_io import write_json_atomic
from runtime.core.errors import InputError
from runtime.evaluation.nuscenes_tables import SPLIT_NAME, VERSION, build_tables
from runtime.evaluation.submission import read_submission, read_submissions, validate_submission, write_submission
from runtime.scenes.scene_dirs import load_scenes

CONFIG_NAME = "tracking_nips_2019"
# (column title, key in the devkit's metrics summary, print format)
TABLE_COLUMNS = (("AMOTA", "amota", "{:.3f}"), ("AMOTP", "amotp", "{:.3f}"), ("MOTA", "mota", "{:.3f}"),
                 ("RECALL", "recall", "{:.3f}"), ("IDS", "ids", "{:.0f}"), ("FRAG", "frag", "{:.0f}"),
                 ("MT", "mt", "{:.0f}"), ("ML", "ml", "{:.0f}"))


def evaluate(results_path: str | Path | list, scene_dirs: Iterable[str | Path], out_path: str | Path | None = None,
             verbose: bool = False) -> dict:
    """Score a tracking submission against the scenes' annotations; returns the devkit's metrics summary
    (per class in summary["label_metrics"][metric][class], overall in summary[metric]; NaN where a class
    has no ground truth) and writes it to out_path when given. verbose passes the devkit's output through.

    results_path may also be a list of submissions (e.g. one per scene, as `startrack track` writes them);
    together they must cover every frame exactly once."""
    scenes = load_scenes(scene_dirs)
    frame_tokens = [fr.token for s in scenes for fr in s.frames]
    submission = merge_submissions(results_path if isinstance(results_path, list) else [results_path],
                                   frame_tokens)
    with tempfile.TemporaryDirectory(prefix="startrack-eval-") as tmp:
        tmp = Path(tmp)
        dataroot = build_tables(scenes, tmp / "nuscenes")
        result_copy = tmp / "results.json"  # exactly what was validated, even if the original changes
        write_submission(result_copy, submission["results"], submission["meta"])
        summary = _run_devkit(result_copy, dataroot, tmp / "eval", verbose)
    if out_path is not None:
        write_json_atomic(out_path, summary, indent=2)
    return summary


def merge_submissions(paths: list, frame_tokens: list[str]) -> dict:
    """Read the submissions (meta from the first) and check that together they hold exactly `frame_tokens`."""
    if len(paths) == 1:
        submission = read_submission(paths[0], expected_tokens=frame_tokens)
    else:
        submission = read_submissions(paths)
        validate_submission(submission, " + ".join(map(str, paths)), expected_tokens=frame_tokens)
    if not any(submission["results"].values()):
        # The devkit's box filter needs one box to find the class field and would crash.
        raise InputError(paths[0], "results", "no box in any frame: the devkit cannot score an empty submission")
    return submission


def _run_devkit(result_path: Path, dataroot: Path, output_dir: Path, verbose: bool) -> dict:
    """TrackingEval with its printing, tqdm bars and warnings captured unless verbose; on failure the
    captured output goes to stderr before the error propagates."""
    captured = io.StringIO()
    quiet = contextlib.ExitStack()
    if not verbose:
        quiet.enter_context(contextlib.redirect_stdout(captured))
        quiet.enter_context(contextlib.redirect_stderr(captured))
        quiet.enter_context(warnings.catch_warnings())
        warnings.simplefilter("ignore")
    try:
        with quiet:
            import sklearn
            from nuscenes.eval.common.config import config_factory
            from nuscenes.eval.tracking.evaluate import TrackingEval

            # motmetrics calls sklearn's euclidean_distances once per frame and threshold; its argument
            # checks cost ~20% of the CPU time (measured) and the boxes are already validated finite.
            quiet.enter_context(sklearn.config_context(skip_parameter_validation=True, assume_finite=True))

            ev = TrackingEval(config=config_factory(CONFIG_NAME), result_path=str(result_path), eval_set=SPLIT_NAME,
                              output_dir=str(output_dir), nusc_version=VERSION, nusc_dataroot=str(dataroot),
                              verbose=verbose)
            return ev.main(render_curves=False)
    except BaseException:
        sys.stderr.write(captured.getvalue())
        raise


def format_metrics_table(summary: dict) -> str:
    """Per-class rows and an overall row of AMOTA, AMOTP, MOTA, RECALL, IDS, FRAG, MT, ML; '-' where NaN."""
    classes = sorted(summary["label_metrics"]["amota"])
    rows = [[c] + [_cell(summary["label_metrics"][key][c], fmt) for _, key, fmt in TABLE_COLUMNS] for c in classes]
    rows.append(["overall"] + [_cell(summary[key], fmt) for _, key, fmt in TABLE_COLUMNS])
    header = ["class"] + [title for title, _, _ in TABLE_COLUMNS]
    widths = [max(len(r[i]) for r in rows + [header]) for i in range(len(header))]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(header))
    return "\n".join([line(header), rule] + [line(r) for r in rows[:-1]] + [rule, line(rows[-1])])


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return fmt.format(value)
