"""The one error type for bad user input: it names the file, the field and what was expected."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input at a boundary (file, CLI, manifest, checkpoint). The CLI turns it into exit code 2."""

    def __init__(self, file: str | Path, field: str, problem: str):
        self.file = str(file)
        self.field = field
        self.problem = problem
        super().__init__(f"{self.file}: {field}: {problem}")

    def __reduce__(self):
        """Pickles by its three parts, so that an error raised in a worker process reaches the parent whole."""
        return type(self), (self.file, self.field, self.problem)
