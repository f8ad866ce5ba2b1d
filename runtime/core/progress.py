"""Progress on stderr for long work: click's progress bar on a terminal, progress lines in a piped log."""

from __future__ import annotations

import time

import click

LOG_PERCENT_STEP = 10  # not on a terminal: a progress line each time another 10% is done...
LOG_SECONDS = 5.0  # ...or when this long has passed since the last line


class _LogProgress:
    """click.progressbar prints only its label when stderr is not a terminal; this writes
    `label: done/total (p%)` each LOG_PERCENT_STEP percent or LOG_SECONDS seconds, and at the end."""

    def __init__(self, iterable, length: int, label: str, item_show_func, file):
        self.iterable, self.length, self.label = iterable, length, label
        self.item_show_func, self.file = item_show_func, file
        self.done, self._shown_step, self._shown_at, self._shown_done = 0, 0, time.monotonic(), 0

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None and self.done != self._shown_done:
            self._line(None)
        return False

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1, item)

    def update(self, n: int, current_item=None) -> None:
        self.done += n
        step = self.done * 100 // max(self.length, 1) // LOG_PERCENT_STEP
        if step > self._shown_step or time.monotonic() - self._shown_at >= LOG_SECONDS or self.done >= self.length:
            self._shown_step = step
            self._line(current_item)

    def _line(self, item) -> None:
        percent = self.done * 100 // max(self.length, 1)
        shown = self.item_show_func(item) if self.item_show_func is not None and item is not None else None
        click.echo(f"{self.label}: {self.done}/{self.length} ({percent}%)" + (f" {shown}" if shown else ""),
                   file=self.file)
        self._shown_at, self._shown_done = time.monotonic(), self.done


def progressbar(iterable=None, length: int | None = None, label: str = "", item_show_func=None):
    """click.progressbar on stderr when it is a terminal, progress lines in a log otherwise; the same use:
    `with progressbar(length=n, label=..) as bar: bar.update(1)` or `for x in bar` over an iterable."""
    file = click.get_text_stream("stderr")
    if file.isatty():
        return click.progressbar(iterable, length=length, label=label, item_show_func=item_show_func, file=file)
    if length is None:
        length = len(iterable)
    return _LogProgress(iterable, length, label, item_show_func, file)
