"""The analysis side's subcommands that read run files: ``info`` and ``export``."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from pipeline.cli import Command, output_path
from pipeline.errors import InputError
from pipeline.store import CONFIG_ATTR_PREFIX, open_run, publish


def _add_info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN.h5", help="a grainpipe run file")


def _run_info(args: argparse.Namespace) -> int:
    run = open_run(args.run)
    print(f"{run.path}")
    for key in sorted(run.attrs):
        if key.startswith(CONFIG_ATTR_PREFIX):
            continue
        print(f"  {key}: {run.attrs[key]}")
    stages = sorted(key[len(CONFIG_ATTR_PREFIX) :] for key in run.attrs if key.startswith(CONFIG_ATTR_PREFIX))
    print(f"  stages with a recorded configuration: {', '.join(stages) or 'none'}")
    print("  tables:")
    if not run.tables():
        print("    (none)")
    for name in run.tables():
        print(f"    {name:<14} {run.table_rows(name):>10} rows   /{run.table_paths[name]}")
    return 0


def _add_export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN.h5", help="a grainpipe run file")
    parser.add_argument("--table", required=True, metavar="NAME", help="table to export (see grainpipe info)")
    parser.add_argument("-o", "--output", required=True, metavar="FILE", help="FILE.csv or FILE.parquet")


def _run_export(args: argparse.Namespace) -> int:
    target = output_path(args.output)
    suffix = target.suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise InputError(target, "export writes .csv or .parquet files")
    frame = open_run(args.run).table(args.table)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(descriptor)
    try:
        if suffix == ".csv":
            frame.to_csv(temporary, index=False)
        else:
            frame.to_parquet(temporary, index=False)
        publish(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    if not args.quiet:
        print(f"wrote {len(frame)} rows of '{args.table}' to {target}")
    return 0


COMMANDS = (
    Command("info", "show what a run file holds: attributes, stages, tables", _add_info_arguments, _run_info, False),
    Command("export", "write one table of a run file to CSV or Parquet", _add_export_arguments, _run_export, False),
)
