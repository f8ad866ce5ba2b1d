"""The `startrack` command line. Torch-only commands import their packages inside the command body."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click

from runtime.errors import InputError


def user_errors(fn):
    """Turn bad input into one line on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(2)

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """startrack: STAR-Track multi-camera 3D multi-object tracking, from torch to ONNX to a tracker runtime."""


# Each subcommand is registered below by its owning module section.
