"""Bad input becomes one `InputError` that names the file or field; the CLI prints it on
one line and exits with code 2."""

from __future__ import annotations

from pathlib import Path

EXIT_BAD_INPUT = 2


class InputError(Exception):
    """A file, field or value given by the user is missing or malformed."""

    def __init__(self, where: str | Path, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")
