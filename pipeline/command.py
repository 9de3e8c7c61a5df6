"""What every ``grainpipe`` subcommand shares: the :class:`Command` record, checked output paths, the stage's
configuration from its options, and notes on standard error.

Both the CLI (:mod:`pipeline.cli`) and the modules that define subcommands import this module; it imports neither.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import Any

from pipeline.config import stage_settings
from pipeline.errors import InputError


@dataclass(frozen=True)
class Command:
    """A subcommand: its name, one-line help, how it adds its arguments and what it runs.

    ``run`` is the handler, or its place as ``"module:function"``, imported only when the subcommand runs: a
    command whose work needs SciPy, Numba or pymunk then costs nothing to list or to ask for ``--help``.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int | None] | str
    takes_config: bool = True

    def handler(self) -> Callable[[argparse.Namespace], int | None]:
        """The handler, imported from its module if ``run`` names it."""
        if callable(self.run):
            return self.run
        module, _, name = self.run.partition(":")
        return getattr(import_module(module), name)


def output_path(text: str | os.PathLike[str]) -> Path:
    """An output path argument, checked for a folder that exists and can be written before any work starts."""
    path = Path(text)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(path, f"cannot be written: folder {folder} does not exist")
    if path.is_dir():
        raise InputError(path, "is a folder; give a file name")
    if not os.access(folder, os.W_OK):
        raise InputError(path, f"cannot be written: folder {folder} is not writable")
    return path


def settings_of(name: str, args: argparse.Namespace, **options: Any) -> dict[str, Any]:
    """A stage's configuration mapping from its command's options: the defaults ``configs/<name>.toml``, then
    ``--config FILE``, then each ``--set key=value``, then the stage's own options given (those not None)."""
    given = {key: value for key, value in options.items() if value is not None}
    return stage_settings(name, args.config, args.overrides, given)


def say_notes(notes: Iterable[Any], args: argparse.Namespace) -> None:
    """Print each note's text (an object with ``text``) on standard error as ``note: …``, unless ``--quiet``."""
    if args.quiet:
        return
    for note in notes:
        print(f"note: {note.text}", file=sys.stderr)


@contextmanager
def compile_note(args: argparse.Namespace) -> Iterator[None]:
    """Within it, say once on standard error that grainpipe's kernels are being compiled, when numba compiles the
    first of them (:func:`pipeline.compiled.first_compilation`). Like a progress bar, the note is for a terminal and
    never with ``--quiet``: a script or a log sees a refused movie's one line only."""
    if args.quiet or not sys.stderr.isatty():
        yield
        return
    from pipeline.compiled import COMPILE_NOTE, first_compilation

    with first_compilation(lambda: print(f"note: {COMPILE_NOTE}", file=sys.stderr, flush=True)):
        yield


def progress_of(args: argparse.Namespace, desc: str) -> Callable[[Iterable, int | None], Iterable]:
    """A progress-bar wrapper ``(iterable, total) → iterable`` for a stage's long loop (off with ``--quiet``)."""
    from pipeline.progress import progress

    return lambda iterable, total: progress(iterable, total=total, desc=desc, quiet=args.quiet)
