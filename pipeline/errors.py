"""The one exception type that the CLI turns into exit code 2 and a single line of text."""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad input or configuration, named by the file (or option) it came from and the problem.

    The CLI prints ``str(error)`` as one line and exits with status 2; nothing else catches it.

    Parameters
    ----------
    source
        The file path, or the option (``--set``, ``--phi``), that holds the bad value.
    problem
        What is wrong, in words a user can act on.
    """

    def __init__(self, source: str | os.PathLike[str], problem: str) -> None:
        self.source = os.fspath(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self):
        # Rebuilt from its two parts when it crosses processes (a Dask worker's refusal reaches the client).
        return (type(self), (self.source, self.problem))
