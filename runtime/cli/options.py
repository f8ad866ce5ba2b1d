"""One click command a file; `user_errors` turns bad input into one line on stderr and exit code 2, `PATH` is
the type of every path option, `provider_options` the backend options of the commands that run the graphs
(progress bars: runtime.core.progress)."""

from __future__ import annotations

import functools
import sys

import click

from runtime.artifacts.ov_graphs import PRECISION_HINTS
from runtime.artifacts.providers import PROVIDERS
from runtime.core.atomic_io import check_path_text
from runtime.core.errors import InputError
from runtime.core.fields import printable


def user_errors(fn):
    """Turn bad input into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            # a path or key of the user's may hold a newline or a control character: still one line
            click.echo(printable(f"error: {e}"), err=True)
            sys.exit(2)

    return wrapper


class PathText(click.ParamType):
    """A path option: refused at once (one line, exit 2) when empty, holding a NUL byte or a lone surrogate,
    or too long for the file system. Whether it exists is for the command to say."""

    name = "path"

    def convert(self, value, param, ctx):
        try:
            return check_path_text(value, param.opts[0] if param is not None else "path")
        except InputError as e:
            self.fail(e.problem, param, ctx)


PATH = PathText()


def provider_options(fn):
    """--provider (runtime.artifacts.providers.PROVIDERS, default cpu) and --precision-hint (OpenVINO's; None
    when not given, which open_graphs reads as auto and refuses with another provider)."""
    fn = click.option("--precision-hint", type=click.Choice(PRECISION_HINTS), default=None,
                      help="openvino only, default auto: the backbone in bf16 where the CPU computes bf16 natively "
                           "(AMX, AVX512-BF16), f32 elsewhere; f32 throughout; or bf16, refused on a CPU without "
                           "it. The decoder, LMM and track embedding stay f32.")(fn)
    return click.option("--provider", type=click.Choice(PROVIDERS), default="cpu", show_default=True,
                        help="cpu or cuda: onnxruntime's execution provider (cuda needs onnxruntime-gpu); openvino: "
                             'OpenVINO on the CPU (pip install "startrack[openvino]").')(fn)


def decode_option(fn):
    """--decode (runtime.tracking.preprocess.DECODES): how camera images become the model's input."""
    return click.option("--decode", type=click.Choice(("reduced", "exact")), default="reduced", show_default=True,
                        help="reduced: a JPEG at least twice the model input on both axes (even sides) is decoded "
                             "by libjpeg at half size, then resized (about half the decode cost, mean pixel "
                             "difference about 0.5 of 255); exact: every image decoded at full size. Train and "
                             "infer with the same.")(fn)


def parse_thresholds(text: str, option: str = "--thresholds"):
    """"birth/keep", "birth/keep/nms_radius" or "birth/keep/nms_radius/score_range_scale" -> TrackerThresholds
    (its own checks, naming `option`)."""
    from runtime.tracking.thresholds import TrackerThresholds

    parts = text.split("/")
    if len(parts) not in (2, 3, 4):
        raise click.BadParameter(f"expected birth/keep[/nms_radius[/score_range_scale]], got {text!r}")
    names = ("birth", "keep", "nms_radius", "score_range_scale")[:len(parts)]
    try:
        values = {n: float(v) for n, v in zip(names, parts)}
    except ValueError:
        raise click.BadParameter(f"expected numbers, got {text!r}") from None
    return TrackerThresholds.from_dict(values, option)


def check_score_options(**options) -> None:
    """Tracker thresholds given on the command line: --birth and --keep are scores in [0, 1], --max-misses
    an integer >= 1, --nms-radius metres in [0, 100] and --score-range-scale metres in [0, 10000] (None: not
    given). Errors name the option, not the manifest field."""
    for name, value in options.items():
        if value is None:
            continue
        option = "--" + name.replace("_", "-")
        if name == "max_misses":
            if value < 1:
                raise InputError("<command line>", option, f"expected an integer >= 1, got {value}")
        elif name in ("nms_radius", "score_range_scale"):
            from runtime.tracking.thresholds import MAX_NMS_RADIUS, MAX_SCORE_RANGE_SCALE

            limit = MAX_NMS_RADIUS if name == "nms_radius" else MAX_SCORE_RANGE_SCALE
            if not 0.0 <= value <= limit:  # NaN fails too
                raise InputError("<command line>", option, f"expected metres from 0 to {limit:g}, got {value:g}")
        elif not 0.0 <= value <= 1.0:
            raise InputError("<command line>", option, f"expected a score in [0, 1], got {value:g}")
