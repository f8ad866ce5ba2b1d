"""The `startrack` command line. Torch-only commands import their packages inside the command body."""

from __future__ import annotations

import signal
import sys
import threading

import click


class Terminated(BaseException):
    """SIGTERM, raised where the program is, so that every `finally` (the temp folders of atomic writes) runs.
    A BaseException, as KeyboardInterrupt, so that no `except Exception` swallows it."""


def _raise_terminated(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise Terminated()


class OneLineErrors(click.Group):
    """Click's own usage errors (a missing option, `--frames abc`) also come as one line with exit code 2;
    SIGTERM cleans up like Ctrl-C and exits 143 (128 + 15)."""

    def main(self, *args, **kwargs):
        kwargs["standalone_mode"] = False
        in_main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
        try:
            rv = super().main(*args, **kwargs)
        except click.exceptions.Abort:
            click.echo("aborted", err=True)
            sys.exit(1)
        except Terminated:
            click.echo("terminated", err=True)
            sys.exit(128 + signal.SIGTERM)
        except click.ClickException as e:
            ctx = getattr(e, "ctx", None)
            where = f"{ctx.command_path}: " if ctx is not None else ""
            click.echo(f"error: {where}{e.format_message()}", err=True)
            sys.exit(e.exit_code)
        finally:
            if in_main_thread and previous is not None:
                signal.signal(signal.SIGTERM, previous)
        sys.exit(rv if isinstance(rv, int) else 0)


@click.group(cls=OneLineErrors, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="startrack", prog_name="startrack")  # read from the installed metadata
def main():
    """startrack: STAR-Track multi-camera 3D multi-object tracking, from torch to ONNX to a tracker runtime."""


# Each subcommand is registered below by its owning module section.
from runtime.cli.track import track  # noqa: E402

main.add_command(track)
from runtime.cli.eval import eval_command  # noqa: E402

main.add_command(eval_command)
from runtime.cli.import_nuscenes import import_nuscenes  # noqa: E402

main.add_command(import_nuscenes)
from runtime.cli.init import init  # noqa: E402

main.add_command(init)
from runtime.cli.export import export  # noqa: E402

main.add_command(export)
from runtime.cli.infer import infer, merge  # noqa: E402

main.add_command(infer)
main.add_command(merge)
from runtime.cli.parity import parity  # noqa: E402

main.add_command(parity)
from runtime.cli.synth import synth  # noqa: E402

main.add_command(synth)
from runtime.cli.gt_tracks import gt_tracks  # noqa: E402

main.add_command(gt_tracks)
from runtime.cli.render import render  # noqa: E402

main.add_command(render)
from runtime.cli.train import train  # noqa: E402

main.add_command(train)
from runtime.cli.demo import demo  # noqa: E402

main.add_command(demo)
from runtime.cli.import_checkpoint import import_checkpoint  # noqa: E402

main.add_command(import_checkpoint)
