"""The analysis side's subcommands: ``detect``, and ``info`` and ``export`` for run files."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.cli import Command, output_path
from pipeline.config import build, merge, parse_overrides, read_toml, to_mapping, to_toml
from pipeline.detect import COLUMNS, DetectConfig, Locator
from pipeline.errors import InputError
from pipeline.progress import progress
from pipeline.readers import MovieBroken, Selection, open_movie, parse_frames
from pipeline.store import CONFIG_ATTR_PREFIX, file_fingerprint, open_run, publish, write_stage

DETECT_DEFAULTS = Path(__file__).resolve().parents[1] / "configs" / "detect.toml"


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


def _add_detect_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("movie", metavar="MOVIE", help="movie file (.avi .mp4 .mov .tif .h5) or a folder of images")
    parser.add_argument("-o", "--output", required=True, metavar="RUN.h5", help="run file to write (or add to)")
    parser.add_argument("--diameter-px", type=float, help="sphere diameter in pixels (overrides diameter_px)")
    parser.add_argument("--frames", metavar="A:B", help="frame range, e.g. 0:100 (default: all)")


def _run_detect(args: argparse.Namespace) -> int:
    target = output_path(args.output)
    data = merge(read_toml(DETECT_DEFAULTS), read_toml(args.config) if args.config else {})
    data = merge(data, parse_overrides(args.overrides))
    start, stop = parse_frames(args.frames)
    movie = open_movie(args.movie, Selection(start=start, stop=stop))
    with movie:
        diameter = args.diameter_px or movie.attrs.get("diameter_px")
        if diameter is not None:
            data["diameter_px"] = float(diameter)
        config = build(DetectConfig, data, source=args.config or DETECT_DEFAULTS)
        if movie.colour and not args.quiet:
            print(f"note: {args.movie} is in colour; frames are converted to grey", file=sys.stderr)
        locator = Locator(config)
        tables: list[pd.DataFrame] = []
        broken: MovieBroken | None = None
        try:
            for index, frame in progress(movie, total=len(movie), desc="detect", quiet=args.quiet):
                table = locator.locate(frame)
                table.insert(0, "frame", np.full(len(table), index, dtype=np.int64))
                tables.append(table)
        except MovieBroken as error:
            broken = error
    empty = pd.DataFrame({"frame": np.zeros(0, np.int64), **{name: np.zeros(0) for name in COLUMNS}})
    detections = pd.concat(tables, ignore_index=True) if tables else empty
    source = file_fingerprint(args.movie) if Path(args.movie).is_file() else {"input_path": str(args.movie)}
    attrs = {**source, "diameter_px": config.diameter_px, "detected_frames": len(tables)}
    if "fps" in movie.attrs:
        attrs["fps"] = movie.attrs["fps"]
    write_stage(target, "detections", {"detections": detections}, attrs=attrs, config_toml=to_toml(to_mapping(config)))
    if broken is not None:
        raise InputError(
            broken.source, f"{broken.problem}; the detections of the {len(tables)} frames before it are in {target}"
        )
    if not args.quiet:
        print(f"detected {len(detections)} spheres in {len(tables)} frames of {args.movie}; wrote {target}")
    return 0


COMMANDS = (
    Command("detect", "find and fit every sphere in every frame of a movie", _add_detect_arguments, _run_detect),
    Command("info", "show what a run file holds: attributes, stages, tables", _add_info_arguments, _run_info, False),
    Command("export", "write one table of a run file to CSV or Parquet", _add_export_arguments, _run_export, False),
)
