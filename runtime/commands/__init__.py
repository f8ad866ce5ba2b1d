"""One click command a file; `user_errors` turns bad input into one line on stderr and exit code 2."""

from __future__ import annotations

import functools
import sys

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
