"""The `startrack` command line. Torch-only commands import their packages inside the command body."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """startrack: STAR-Track multi-camera 3D multi-object tracking, from torch to ONNX to a tracker runtime."""


# Each subcommand is registered below by its owning module section.
