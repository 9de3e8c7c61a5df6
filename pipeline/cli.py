"""The ``grainpipe`` command line: one subcommand per stage.

Subcommands are :class:`pipeline.command.Command` objects. The analysis side's own are listed in
:mod:`pipeline.commands`; other packages add theirs through the ``grainpipe.commands`` entry-point group, so this
package never imports them. Every subcommand takes ``--quiet``, those with a configuration also ``--config FILE``
and ``--set key=value`` (repeatable); each exits 0 on success and 2 on bad input with one line on standard error
that names the file and the problem.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import NoReturn

from pipeline import __version__
from pipeline.command import Command
from pipeline.errors import InputError

ENTRY_POINT_GROUP = "grainpipe.commands"
COMMAND_ORDER = (
    "simulate",
    "render",
    "detect",
    "link",
    "metrics",
    "curve",
    "run",
    "validate",
    "bench",
    "export",
    "info",
)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def discover_commands() -> list[Command]:
    """The analysis side's commands and those registered by other installed packages, in the design's order."""
    from pipeline.commands import COMMANDS

    found = {command.name: command for command in COMMANDS}
    for point in entry_points(group=ENTRY_POINT_GROUP):
        command = point.load()
        found.setdefault(command.name, command)
    rank = {name: index for index, name in enumerate(COMMAND_ORDER)}
    return sorted(found.values(), key=lambda command: (rank.get(command.name, len(rank)), command.name))


def build_parser(commands: Sequence[Command]) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="grainpipe",
        description="Structure of vibrated quasi-2D granular layers from high-speed video, "
        "with a synthetic twin that knows the exact answers.",
    )
    parser.add_argument("--version", action="version", version=f"grainpipe {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for command in commands:
        child = sub.add_parser(command.name, help=command.help, description=command.help)
        command.add_arguments(child)
        common = child.add_argument_group("common options")
        if command.takes_config:
            common.add_argument("--config", metavar="FILE", help="TOML file whose keys override the defaults")
            common.add_argument(
                "--set",
                dest="overrides",
                metavar="KEY=VALUE",
                action="append",
                default=[],
                help="override one dotted key, e.g. --set effects.out_of_plane=false (repeatable)",
            )
        common.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
        child.set_defaults(command_record=command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``grainpipe`` command line and return its exit status."""
    quiet_library_logs()
    parser = build_parser(discover_commands())
    args = parser.parse_args(argv)
    try:
        status = args.command_record.handler()(args)
    except InputError as error:
        print(f"grainpipe {args.command}: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        resume = "; grainpipe detect --resume goes on from its last committed chunk" if args.command == "detect" else ""
        print(f"grainpipe {args.command}: interrupted; files already written are unchanged{resume}", file=sys.stderr)
        return 130
    return int(status or 0)


def quiet_library_logs() -> None:
    """Keep libraries' log records (tifffile's warning about a damaged page, say) off standard error: a problem is
    reported once, in grainpipe's own line. Python prints a warning of a logger without handlers through its
    last-resort handler; a handler on the root logger that drops records stops that, and handlers a user or a
    library (Dask) set up themselves still work."""
    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.NullHandler())


def entry() -> NoReturn:
    """Console-script entry point."""
    try:
        status = main()
        sys.stdout.flush()
    except BrokenPipeError:
        # The reader of the output went away (``grainpipe info RUN.h5 | head``): stop quietly, as Unix tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        status = 0
    sys.exit(status)
