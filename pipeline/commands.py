"""The analysis side's subcommands: ``detect``, ``link``, ``metrics``, and ``info`` and ``export`` for run files.

Each handler parses its options into a stage's configuration, calls the stage's Python API (the same call a notebook
or a sweep worker makes), stores what it returns and prints a summary; the stages decide everything else. The
handlers import the stages when they run, so that ``grainpipe --help`` and each subcommand's ``--help`` start at
once.
"""

from __future__ import annotations

import argparse
import itertools
import re
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.command import Command, compile_note, output_path, progress_of, say_notes, settings_of
from pipeline.config import to_mapping, to_toml
from pipeline.errors import InputError
from pipeline.parallel import default_workers

if TYPE_CHECKING:
    import pandas as pd

TABLE_SUFFIXES = (".csv", ".parquet")
METHODS = ("fast", "accurate", "profile", "centroid", "radial-symmetry", "spot")
METHOD_HELP = (
    "fast: the ideal particle fitted on each sphere's edge (hundreds of frames/s); accurate: the whole frame's model "
    "jointly; profile: each sphere fitted inside its outline with the radial profile measured on the first frame "
    "(e.g. a specular sphere's highlight ring); centroid, radial-symmetry: model-free centres of radially symmetric "
    "images; spot: band-passed centroids of small blurred spots (colloids under a microscope; Crocker & Grier), D the "
    "centroid mask's diameter (default: the configuration's, fast, or profile where the first frame's spheres are not "
    "bright disks, or spot where it shows small spots and no layer of disks)"
)


def _add_info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN.h5", help="a grainpipe run file")


def _run_info(args: argparse.Namespace) -> int:
    from pipeline.store import CONFIG_ATTR_PREFIX, open_run

    run = open_run(args.run)
    print(f"{run.path}")
    for key in sorted(run.attrs):
        if not key.startswith(CONFIG_ATTR_PREFIX):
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
    from pipeline.store import open_run, write_table_file

    target = output_path(args.output)
    suffix = target.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise InputError(target, "export writes .csv or .parquet files")
    frame = open_run(args.run).table(args.table)
    write_table_file(frame, target)
    if not args.quiet:
        print(f"wrote {len(frame)} rows of '{args.table}' to {target}")
    return 0


def _add_detect_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "movie", metavar="MOVIE", help="movie file (.avi .mp4 .mov .cine .tif .h5) or a folder of images"
    )
    parser.add_argument("-o", "--output", required=True, metavar="RUN.h5", help="run file to write (or add to)")
    _add_detection_options(parser)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted detection into RUN.h5 from its last committed chunk (kept in RUN.h5.partial/)",
    )


def _add_detection_options(parser: argparse.ArgumentParser) -> None:
    """The options of detection, shared by ``detect`` and ``run``."""
    parser.add_argument(
        "--diameter-px", type=float, help="sphere diameter in pixels (default: the movie's, or estimated from it)"
    )
    parser.add_argument("--frames", metavar="A:B", help="frame range, e.g. 0:100 (default: all)")
    parser.add_argument(
        "--region",
        metavar="X0:X1,Y0:Y1",
        help="detect only in columns X0:X1 and rows Y0:Y1 (px); positions stay in the whole frame's pixels",
    )
    parser.add_argument("--method", choices=METHODS, help=METHOD_HELP)
    parser.add_argument(
        "--fps", type=float, help="frame rate, for a movie that does not record it (TIFF stacks, image folders)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help=f"threads detecting frames (default: one per core, {default_workers()})",
    )


def parse_region(text: str | None) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """A ``--region X0:X1,Y0:Y1`` as ((column start, stop), (row start, stop)), or None for the whole frame.

    Examples
    --------
    >>> parse_region("10:200,0:128")
    ((10, 200), (0, 128))
    """
    if text is None:
        return None
    match = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*,\s*(\d+)\s*:\s*(\d+)\s*", text)
    if not match:
        raise InputError("--region", f"'{text}' is not X0:X1,Y0:Y1 in pixels")
    x0, x1, y0, y1 = (int(value) for value in match.groups())
    if x1 <= x0 or y1 <= y0:
        raise InputError("--region", f"'{text}' is empty (each end must come after its start)")
    return (x0, x1), (y0, y1)


def _run_detect(args: argparse.Namespace) -> int:
    target = output_path(args.output)
    _detect_into(target, args, settings_of("detect", args), args.config or "detect.toml")
    return 0


def _detect_into(target: Path, args: argparse.Namespace, settings: dict, source: str) -> None:
    """Detect ``args.movie`` into the run file ``target`` (streamed), saying its notes and a summary."""
    from pipeline.chain import detect_into
    from pipeline.detect import plan_detection
    from pipeline.partial import PartialDetection, committed
    from pipeline.readers import parse_frames
    from pipeline.store import file_fingerprint

    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"must be at least 1, not {args.workers}")
    frames, region = parse_frames(args.frames), parse_region(args.region)
    with compile_note(args):
        plan = plan_detection(
            args.movie,
            settings,
            method=args.method,
            diameter_px=args.diameter_px,
            frames=frames,
            region=region,
            source=source,
            look_check=not args.quiet,
            fps=args.fps,
            workers=args.workers,
        )
        with plan.movie:
            say_notes(plan.notes, args)
            fingerprint = file_fingerprint(args.movie) if Path(args.movie).is_file() else {}
            config_toml = to_toml(to_mapping(plan.config))
            partial = PartialDetection(target, {**plan.attrs, **fingerprint, "config": config_toml})
            done: list = []
            if getattr(args, "resume", False):
                done, plan.detected_frames, plan.detected_rows = partial.resumed()
                if not args.quiet:
                    print(f"note: resuming after frame {plan.detected_frames} of the selection", file=sys.stderr)
            elif partial.start() and not args.quiet:
                print(
                    f"note: the chunks an interrupted detection left in {partial.folder} were removed and detection "
                    "starts again (--resume continues an interrupted detection)",
                    file=sys.stderr,
                )
            fresh = plan.chunks(args.workers, progress_of(args, "detect"), skip=plan.detected_frames)
            chunks = itertools.chain(done, committed(fresh, partial, lambda: plan.detected_frames))
            detect_into(plan, target, chunks, fingerprint)
    partial.discard()
    if plan.broken:
        problem = (
            f"{plan.broken.problem}; the detections of the {plan.detected_frames} frames before it are in {target}"
        )
        raise InputError(plan.broken.source, problem)
    if not args.quiet:
        print(f"detected {plan.detected_rows} spheres in {plan.detected_frames} frames of {args.movie}; wrote {target}")


def _add_link_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input",
        metavar="RUN.h5|TABLE",
        help="run file with detections, or a .csv/.parquet table with columns frame, x, y (px)",
    )
    parser.add_argument("-o", "--output", metavar="RUN.h5", help="run file to write (default: the input run file)")
    parser.add_argument(
        "--search-range",
        type=float,
        metavar="PX",
        help="largest displacement per frame in px (default: max_speed_diameters_per_s × D / fps)",
    )
    parser.add_argument("--memory", type=int, metavar="K", help="frames a sphere may be missed and re-joined")
    parser.add_argument(
        "--diameter-px", type=float, metavar="D", help="sphere diameter in px (default: the run file's)"
    )
    parser.add_argument("--fps", type=float, help="frame rate (default: the run file's)")


def read_table(path: Path) -> pd.DataFrame:
    """A user's CSV or Parquet table (CSV read with pyarrow)."""
    import pandas as pd

    try:
        return pd.read_csv(path, engine="pyarrow") if path.suffix.lower() == ".csv" else pd.read_parquet(path)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except Exception as error:  # pandas and pyarrow raise many kinds for unreadable files
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise InputError(path, f"is not a readable table ({reason})") from None


def _run_link(args: argparse.Namespace) -> int:
    from pipeline.link import frames_of
    from pipeline.store import open_run

    source = Path(args.input)
    if source.suffix.lower() in TABLE_SUFFIXES:
        if args.output is None:
            raise InputError(source, "is a table; give the run file to write with -o RUN.h5")
        attrs, frames, known = {"input_path": str(source)}, frames_of(read_table(source), source), {}
    else:
        run = open_run(source)
        if not run.has_table("detections"):
            raise InputError(source, "has no detections to link (run grainpipe detect first)")
        attrs, frames, known = {}, run.frames("detections", ["x", "y"]), run.attrs
    target = output_path(args.output or args.input)
    if args.search_range is not None and not args.search_range > 0:
        raise InputError(source, f"--search-range must be a positive number of px, not {args.search_range}")
    settings = settings_of("link", args, search_range_px=args.search_range, memory=args.memory)
    _link_into(
        target,
        frames,
        args.diameter_px or known.get("diameter_px"),
        args.fps or known.get("fps"),
        attrs,
        settings,
        source,
        args,
    )
    return 0


def _link_into(
    target: Path, frames, diameter, fps, attrs: dict, settings: dict, source: Path, args: argparse.Namespace
) -> None:
    """Link detections (``frames``, as :class:`pipeline.link.Linking` takes them) into the run file ``target``."""
    from pipeline.chain import link_into

    linking = link_into(target, frames, diameter, fps, settings, source, attrs, progress_of(args, "link"))
    if not args.quiet:
        mean = linking.rows / linking.tracks if linking.tracks else 0.0
        print(
            f"linked {linking.rows} detections in {linking.frames} frames into {linking.tracks} tracks (mean length "
            f"{mean:.1f} frames, search range {linking.tracker.search_range:.2f} px); wrote {target}"
        )


def _add_metrics_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "input",
        metavar="RUN.h5|TABLE",
        help="run file, or a .csv/.parquet table with columns frame, particle, x, y (px)",
    )
    parser.add_argument("--source", choices=["tracks", "truth"], default="tracks", help="table of a run file to use")
    parser.add_argument("-o", "--output", metavar="OUT.h5", help="run file to write (default: the input run file)")
    parser.add_argument("--diameter-px", type=float, metavar="D", help="sphere diameter in px (default: the run's)")
    parser.add_argument(
        "--window-px", type=float, nargs=2, metavar=("W", "H"), help="frame size in px (default: the run's)"
    )
    parser.add_argument("--phi", type=float, help="filling fraction of the movie, kept beside its measures")


def _metrics_input(args: argparse.Namespace) -> tuple[Iterable, dict, str]:
    """The table ``grainpipe metrics`` measures, frame by frame; what its run file knows (D, frame size, φ); and the
    table's name."""
    import numpy as np

    from pipeline.store import open_run

    source = Path(args.input)
    needed = ("frame", "particle", "x", "y")
    if source.suffix.lower() in TABLE_SUFFIXES:
        if args.output is None:
            raise InputError(source, "is a table; give the run file to write with -o OUT.h5")
        table = read_table(source)
        _check_columns(source, [column for column in needed if column not in table])
        for column in ("frame", "particle"):
            values = table[column]
            if not np.issubdtype(values.dtype, np.number) or values.isna().any() or np.any(np.mod(values, 1) != 0):
                raise InputError(source, f"column {column} must hold whole numbers in every row")
        table = table.sort_values("frame", kind="stable")
        bounds = np.flatnonzero(np.diff(table.frame.to_numpy())) + 1
        columns = {name: table[name].to_numpy() for name in needed}
        frames = (
            (int(columns["frame"][part[0]]), {name: columns[name][part] for name in needed[1:]})
            for part in np.split(np.arange(len(table)), bounds)
            if len(part)
        )
        return frames, {}, "table"
    run = open_run(source)
    if not run.has_table(args.source):
        hint = "run grainpipe link first, or use --source truth" if args.source == "tracks" else "no ground truth"
        raise InputError(source, f"has no {args.source} to measure ({hint})")
    _check_columns(source, [column for column in needed if column not in run.columns(args.source)])
    return run.frames(args.source, needed[1:]), run.attrs, args.source


def _check_columns(source: Path, missing: list[str]) -> None:
    if missing:
        need = " (the Lindemann ratio follows each particle)" if missing == ["particle"] else ""
        raise InputError(source, f"has no column {', '.join(missing)}{need}")


def _run_metrics(args: argparse.Namespace) -> int:
    frames, known, label = _metrics_input(args)
    target = output_path(args.output or args.input)
    size = args.window_px or known.get("frame_px") or known.get("sensor_px")
    phi = args.phi if args.phi is not None else known.get("phi")
    settings = settings_of("metrics", args)
    _measure_into(target, frames, args.diameter_px or known.get("diameter_px"), size, phi, label, settings, args)
    return 0


def _measure_into(
    target: Path, frames: Iterable, diameter, size, phi, label: str, settings: dict, args: argparse.Namespace
) -> None:
    """Measure a table streamed frame by frame into the run file ``target``; ``label`` says which table it is."""
    from pipeline.chain import measure_into
    from pipeline.config import build
    from pipeline.metrics import MetricsConfig

    source = Path(getattr(args, "input", None) or target)
    config = build(MetricsConfig, settings, source=args.config or "metrics.toml")
    if not diameter:
        raise InputError(source, "needs the sphere diameter: give --diameter-px D")
    if size is None:
        raise InputError(source, "needs the frame size: give --window-px W H")
    result = measure_into(target, frames, float(diameter), tuple(size), config, phi=phi, label=label, source=source)
    if not args.quiet:
        if result.masked:
            reasons = ", ".join(f"{reason}: {count}" for reason, count in result.masked.items())
            print(f"note: frames without Voronoi cells are masked ({reasons})", file=sys.stderr)
        movie = result.movie_metrics.iloc[0]
        print(
            f"measured {len(result.frame_metrics)} frames of {label}: ψ6 = {movie.psi6:.3f} ± {movie.psi6_err:.3f}, "
            f"γ_m = {movie.gamma_m:.3f} ± {movie.gamma_m_err:.3f}, g(D) = {movie.g_contact:.2f} ± "
            f"{movie.g_contact_err:.2f}, A/B/C = {movie.frac_a:.3f}/{movie.frac_b:.3f}/{movie.frac_c:.3f}; "
            f"wrote {target}"
        )


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "movie", metavar="MOVIE", help="movie file (.avi .mp4 .mov .cine .tif .h5) or a folder of images"
    )
    parser.add_argument("-o", "--output", required=True, metavar="RUN.h5", help="run file to write")
    parser.add_argument("--phi", type=float, help="filling fraction of the movie, kept beside its measures")
    _add_detection_options(parser)
    parser.add_argument("--search-range", type=float, metavar="PX", help="linking: largest displacement per frame")
    parser.add_argument("--memory", type=int, metavar="K", help="linking: frames a sphere may be missed and re-joined")


def _run_run(args: argparse.Namespace) -> int:
    from pipeline.chain import run_settings
    from pipeline.config import merge, parse_overrides, read_toml
    from pipeline.store import open_run

    target = output_path(args.output)
    source = args.config or "--set"
    data = merge(read_toml(args.config) if args.config else {}, parse_overrides(args.overrides))
    settings = run_settings(data, source)
    if args.search_range is not None and not args.search_range > 0:
        raise InputError("--search-range", f"must be a positive number of px, not {args.search_range}")
    given = (("search_range_px", args.search_range), ("memory", args.memory))
    link = {key: value for key, value in given if value is not None}
    _detect_into(target, args, settings["detect"], source)
    run = open_run(target)
    known = run.attrs
    frames = run.frames("detections", ["x", "y"])
    _link_into(
        target, frames, known.get("diameter_px"), known.get("fps"), {}, {**settings["link"], **link}, target, args
    )
    run = open_run(target)
    tracks = run.frames("tracks", ["particle", "x", "y"])
    _measure_into(
        target, tracks, run.attrs["diameter_px"], run.attrs["frame_px"], args.phi, "tracks", settings["metrics"], args
    )
    return 0


def _add_curve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN.h5", help="measured run files, one per movie")
    parser.add_argument(
        "-o", "--output", required=True, metavar="RESULTS", help="folder for curve.csv, curve.h5, phase_points.csv"
    )
    parser.add_argument(
        "--replicates", type=int, default=400, help="bootstrap replicates of the phase points (default 400)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")


def _run_curve(args: argparse.Namespace) -> int:
    from pipeline.curve import write_curve

    if args.replicates < 1:
        raise InputError("--replicates", f"must be at least 1, not {args.replicates}")
    curve, points = write_curve(args.runs, Path(args.output), args.replicates, args.seed)
    if not args.quiet:
        print(f"φ-curve of {len(curve)} movies, φ = {curve.phi.min():g}–{curve.phi.max():g}; wrote {args.output}")
        for row in points.itertuples():
            print(f"  {row.point}: {row.phi:.3f} [{row.low:.3f}, {row.high:.3f}] (paper {row.paper})")
    return 0


def _add_annotate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("movie", metavar="MOVIE", help="the movie the run file was detected in")
    parser.add_argument("run", metavar="RUN.h5", help="run file with detections (and tracks)")
    parser.add_argument("-o", "--output", required=True, metavar="OUT", help="OUT.png (one frame), OUT.mp4 or OUT.avi")
    parser.add_argument(
        "--frames", metavar="A:B", help="frames to draw (default: those the run detected; a PNG draws the first)"
    )
    parser.add_argument("--tail", type=int, help="frames of each track's path drawn (default 10)")


COMMANDS = (
    Command("detect", "find and fit every sphere in every frame of a movie", _add_detect_arguments, _run_detect),
    Command("link", "link detections into trajectories (tracks table)", _add_link_arguments, _run_link),
    Command(
        "metrics",
        "the paper's structure measures per frame and per movie: ψ6, Voronoi ζ classes, g(r), g(D), Lindemann",
        _add_metrics_arguments,
        _run_metrics,
    ),
    Command("curve", "φ-curves and phase points of a set of measured movies", _add_curve_arguments, _run_curve, False),
    Command("run", "detect, link and measure one movie into one run file", _add_run_arguments, _run_run),
    Command("info", "show what a run file holds: attributes, stages, tables", _add_info_arguments, _run_info, False),
    Command("export", "write one table of a run file to CSV or Parquet", _add_export_arguments, _run_export, False),
    Command(
        "annotate",
        "draw a run's detections and track tails on the movie's frames (PNG, MP4 or AVI)",
        _add_annotate_arguments,
        "pipeline.annotate:run_annotate",
        takes_config=False,
    ),
)
