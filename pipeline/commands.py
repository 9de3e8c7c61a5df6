"""The analysis side's subcommands: ``detect``, and ``info`` and ``export`` for run files."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.cli import Command, output_path
from pipeline.config import build, merge, parse_overrides, read_toml, to_mapping, to_toml
from pipeline.detect import (
    COLUMNS,
    DISK_LOOK_MIN_BRIGHT,
    DISK_MODEL_MAX_UNEXPLAINED,
    DetectConfig,
    FastLocator,
    FlatFielded,
    bright_share,
    estimate_illumination,
    estimate_plate,
    estimated_diameter,
    make_locator,
    method_for_look,
    unexplained_ratio,
)
from pipeline.errors import InputError
from pipeline.link import LinkConfig, Tracker
from pipeline.metrics import MetricsConfig, Window, measure
from pipeline.parallel import default_workers, ordered_map
from pipeline.progress import progress
from pipeline.readers import MovieBroken, Selection, open_movie, parse_frames
from pipeline.store import CONFIG_ATTR_PREFIX, StreamedTable, file_fingerprint, open_run, publish, write_stage

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DETECT_DEFAULTS = CONFIGS / "detect.toml"
LINK_DEFAULTS = CONFIGS / "link.toml"
METRICS_DEFAULTS = CONFIGS / "metrics.toml"
TABLE_SUFFIXES = (".csv", ".parquet")
ROWS_PER_CHUNK = 1 << 16


def _configuration(defaults: Path, args: argparse.Namespace) -> dict:
    """A stage's configuration: its defaults, then ``--config FILE``, then each ``--set key=value``."""
    data = merge(read_toml(defaults), read_toml(args.config) if args.config else {})
    return merge(data, parse_overrides(args.overrides))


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
    parser.add_argument(
        "movie", metavar="MOVIE", help="movie file (.avi .mp4 .mov .cine .tif .h5) or a folder of images"
    )
    parser.add_argument("-o", "--output", required=True, metavar="RUN.h5", help="run file to write (or add to)")
    parser.add_argument(
        "--diameter-px", type=float, help="sphere diameter in pixels (default: the movie's, or estimated from it)"
    )
    parser.add_argument("--frames", metavar="A:B", help="frame range, e.g. 0:100 (default: all)")
    parser.add_argument(
        "--region",
        metavar="X0:X1,Y0:Y1",
        help="detect only in columns X0:X1 and rows Y0:Y1 (px); positions stay in the whole frame's pixels",
    )
    parser.add_argument(
        "--method",
        choices=("fast", "accurate", "profile", "centroid", "radial-symmetry"),
        help="fast: the ideal particle fitted on each sphere's edge (hundreds of frames/s); accurate: the whole "
        "frame's model jointly; profile: each sphere fitted inside its outline with the radial profile measured on "
        "the first frame (e.g. a specular sphere's highlight ring); centroid, radial-symmetry: model-free centres "
        "of radially symmetric images (default: the configuration's, fast, or profile where the first frame's "
        "spheres are not bright disks)",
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
    data = _configuration(DETECT_DEFAULTS, args)
    if args.method:
        data["method"] = args.method
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", f"must be at least 1, not {args.workers}")
    start, stop = parse_frames(args.frames)
    region = parse_region(args.region)
    columns, rows = region if region else (None, None)
    movie = open_movie(args.movie, Selection(start=start, stop=stop, rows=rows, columns=columns))
    offset = np.array([columns[0] if columns else 0, rows[0] if rows else 0, 0, 0, 0, 0, 0], dtype=float)
    with movie:
        diameter = args.diameter_px or movie.attrs.get("diameter_px")
        if diameter is not None:
            data["diameter_px"] = float(diameter)
        config = build(DetectConfig, data, source=args.config or DETECT_DEFAULTS)
        if movie.colour and not args.quiet:
            print(f"note: {args.movie} is in colour; frames are converted to grey", file=sys.stderr)
        estimated = config.diameter_px == 0
        first = _FirstFrame(args.movie, movie.selection)
        if estimated:
            diameter, how = _estimated_diameter(first, config)
            config = dataclasses.replace(config, diameter_px=diameter)
            if not args.quiet:
                print(
                    f"note: D = {config.diameter_px:.2f} px, estimated from frame {start} by {how} "
                    "(give --diameter-px to set it)",
                    file=sys.stderr,
                )
        # The default picks the method for the look; one asked for by name is kept.
        method, share = (config.method, math.nan) if args.method else method_for_look(first.frame(), config)
        if method != config.method:
            config = dataclasses.replace(config, method=method)
            if not args.quiet:
                print(
                    f"note: the spheres of frame {start} are not bright disks ({share:.0%} of the disks the fast "
                    f"method finds is bright, over 90 % for such disks); they are fitted with their own radial "
                    f"profile, measured on that frame (--method {method})",
                    file=sys.stderr,
                )
        try:
            locator = make_locator(config, first.frame())
        except ValueError as error:
            raise InputError(args.movie, f"frame {start}: {error}") from None
        light = None
        if config.flat_field and first.frame() is not None:
            light = estimate_illumination(first.frame(), locator)
        if light is not None:
            if config.method == "profile":
                # The mean profile of spheres lit alike: measured again on the first frame divided by the light.
                locator = make_locator(config, (first.frame() / light).astype(np.float32))
            locator = FlatFielded(locator, light)
            if not args.quiet:
                print(
                    f"note: illumination {light.min():.3f}–{light.max():.3f} of its mean, fitted to the spheres of "
                    f"frame {start}; frames are divided by it (--set flat_field=false to keep them)",
                    file=sys.stderr,
                )
        if config.method in ("fast", "accurate") and not args.quiet and first.frame() is not None:
            _note_look(first.frame(), locator, config, start)
        plate = None
        if config.plate_map and config.method == "fast":
            plate, sampled = _estimated_plate(args.movie, movie.selection, len(movie), locator)
            if plate is not None:
                locator = FastLocator(config, plate)
                locator = FlatFielded(locator, light) if light is not None else locator
                if not args.quiet:
                    print(
                        f"note: the plate is textured (brightness {np.percentile(plate, 1):.3f}–"
                        f"{np.percentile(plate, 99):.3f} of its median, 1st–99th percentile, seen between the spheres "
                        f"of {sampled} frames); spheres are fitted against it (--set plate_map=false to ignore it)",
                        file=sys.stderr,
                    )
        counts = {"frames": 0, "rows": 0}
        broken: list[MovieBroken] = []

        def locate(item: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
            index, frame = item
            return index, locator.locate_array(frame) + offset

        def chunks():
            found: list[np.ndarray] = []
            indices: list[np.ndarray] = []
            pending_rows = 0
            try:
                for index, rows_of_frame in progress(
                    ordered_map(locate, movie, args.workers), total=len(movie), desc="detect", quiet=args.quiet
                ):
                    found.append(rows_of_frame)
                    indices.append(np.full(len(rows_of_frame), index, dtype=np.int64))
                    counts["frames"] += 1
                    pending_rows += len(rows_of_frame)
                    if pending_rows >= ROWS_PER_CHUNK:
                        yield _detections_chunk(indices, found)
                        counts["rows"] += pending_rows
                        found, indices, pending_rows = [], [], 0
            except MovieBroken as error:
                broken.append(error)
            counts["rows"] += pending_rows
            yield _detections_chunk(indices, found)

        height, width = movie.full_shape
        source = file_fingerprint(args.movie) if Path(args.movie).is_file() else {"input_path": str(args.movie)}
        attrs = {
            **source,
            "diameter_px": config.diameter_px,
            "diameter_estimated": estimated,
            "detect_method": config.method,
        }
        attrs["frame_px"] = [int(width), int(height)]
        attrs["flat_field"] = light is not None
        attrs["plate_map"] = plate is not None
        if region:
            attrs["region_px"] = [*columns, *rows]
        if "fps" in movie.attrs:
            attrs["fps"] = movie.attrs["fps"]
        write_stage(
            target,
            "detections",
            {"detections": StreamedTable(chunks())},
            attrs=attrs,
            config_toml=to_toml(to_mapping(config)),
            late_attrs=lambda: {"detected_frames": counts["frames"]},
        )
    if broken:
        raise InputError(
            broken[0].source,
            f"{broken[0].problem}; the detections of the {counts['frames']} frames before it are in {target}",
        )
    if not args.quiet:
        print(f"detected {counts['rows']} spheres in {counts['frames']} frames of {args.movie}; wrote {target}")
    return 0


def _detections_chunk(indices: list[np.ndarray], found: list[np.ndarray]) -> pd.DataFrame:
    """One chunk of the detections table from per-frame index and row arrays."""
    rows = np.concatenate(found) if found else np.zeros((0, len(COLUMNS)))
    chunk = pd.DataFrame(rows, columns=list(COLUMNS))
    chunk.insert(0, "frame", np.concatenate(indices) if indices else np.zeros(0, dtype=np.int64))
    return chunk


class _FirstFrame:
    """The first selected frame of a movie, read once when first asked for (None if the selection holds none); the
    estimates of D, of the illumination and of the spheres' look all start from it."""

    def __init__(self, path: str, selection: Selection) -> None:
        self.path, self.selection = path, selection
        self._read = False
        self._frame: np.ndarray | None = None

    def frame(self) -> np.ndarray | None:
        if not self._read:
            with open_movie(self.path, dataclasses.replace(self.selection, stop=self.selection.start + 1)) as movie:
                for _, frame in movie:
                    self._frame = frame
            self._read = True
        return self._frame


def _unwrapped(locator: Any) -> tuple[Any, Any]:
    """(frame → the frame as the locator fits it, the locator that fits it): a flat-fielded locator's division and
    inner locator, else the identity and the locator."""
    if isinstance(locator, FlatFielded):
        return locator.flat, locator.locator
    return (lambda frame: frame), locator


def _note_look(frame: np.ndarray, locator: Any, config: DetectConfig, start: int) -> None:
    """A note when the first frame's spheres do not look like the bright disks in the focal plane that the fits
    assume: too few bright pixels within D/2 of the centres found (:func:`pipeline.detect.bright_share`), or too
    much light the model leaves unexplained (:func:`pipeline.detect.unexplained_ratio`; not judged with
    ``fit_size``, whose model differs from the one measured)."""
    share = _bright_share(frame, locator)
    unexplained = float("nan") if config.fit_size else unexplained_ratio(frame, config)
    if not (share < DISK_LOOK_MIN_BRIGHT or unexplained > DISK_MODEL_MAX_UNEXPLAINED):
        return
    seen = f"{share:.0%} of the disks found is bright (over 90 % for such disks)"
    hints = "for a specular highlight or a gaussian spot try --method profile"
    if not config.fit_size:
        if math.isinf(unexplained):
            seen += " and the model fits no sphere"
        elif math.isfinite(unexplained):  # NaN: a frame without noise to compare with
            seen += f" and the model leaves {unexplained:.1f} times the pixel noise unexplained (1-2)"
        if config.method != "accurate":
            hints += (
                ", for spheres moving out of the focal plane --method accurate (it finds the most of those partly"
                " hidden) or --set fit_size=true"
            )
    print(
        f"note: the spheres of frame {start} may not be the bright disks in the focal plane that --method "
        f"{config.method} fits: {seen}; {hints}",
        file=sys.stderr,
    )


def _bright_share(frame: np.ndarray | None, locator: Any) -> float:
    """:func:`pipeline.detect.bright_share` of the first frame (NaN without one)."""
    if frame is None:
        return float("nan")
    prepare, inner = _unwrapped(locator)
    image = prepare(frame)
    return bright_share(image, inner.locate_array(image), locator.config.diameter_px)


PLATE_FRAMES = 100
"""Frames, spread evenly over the selection, in which the plate's texture is looked for."""


def _estimated_plate(path: str, selection: Selection, frames: int, locator: Any) -> tuple[np.ndarray | None, int]:
    """The plate's relative brightness from up to :data:`PLATE_FRAMES` frames spread over the selection
    (:func:`pipeline.detect.estimate_plate`), on frames divided by the illumination first if ``locator`` does, and
    the number of frames used. A movie that breaks stops the sampling there (the detection reports the break)."""
    step = max(1, frames // PLATE_FRAMES)
    prepare, inner = _unwrapped(locator)
    stop = min(selection.start + step * PLATE_FRAMES, selection.start + frames)
    used = [0]

    def sampled():
        used[0] = 0
        with open_movie(path, dataclasses.replace(selection, stop=stop)) as movie:
            try:
                for index, frame in movie:
                    if (index - selection.start) % step == 0:
                        used[0] += 1
                        yield prepare(frame)
            except MovieBroken:
                return

    return estimate_plate(sampled, inner), used[0]


def _estimated_diameter(first: _FirstFrame, config: DetectConfig) -> tuple[float, str]:
    """D in px estimated on the first selected frame and region of a movie, and how
    (:func:`pipeline.detect.estimated_diameter`)."""
    start = first.selection.start
    frame = first.frame()
    if frame is None:
        raise InputError(first.path, f"frame {start}: cannot estimate D (no frame); give --diameter-px")
    try:
        return estimated_diameter(frame, config)
    except ValueError as error:
        raise InputError(first.path, f"frame {start}: cannot estimate D ({error}); give --diameter-px") from None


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


def _read_table(path: Path) -> pd.DataFrame:
    """A user's CSV or Parquet table."""
    try:
        return pd.read_csv(path) if path.suffix.lower() == ".csv" else pd.read_parquet(path)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except Exception as error:  # pandas and pyarrow raise many kinds for unreadable files
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise InputError(path, f"is not a readable table ({reason})") from None


def _table_frames(path: Path) -> tuple[dict, object]:
    """Frames of a user's CSV/Parquet table of detections: (attributes, iterator of (frame, {x, y}))."""
    table = _read_table(path)
    missing = [column for column in ("frame", "x", "y") if column not in table]
    if missing:
        raise InputError(path, f"has no column {', '.join(missing)} (a table of detections needs frame, x, y)")
    if not np.issubdtype(table.frame.dtype, np.number) or not np.all(np.mod(table.frame.dropna(), 1) == 0):
        raise InputError(path, "column frame must hold whole numbers")
    if table.frame.isna().any():
        raise InputError(path, f"column frame is empty in row {int(np.flatnonzero(table.frame.isna())[0])}")
    table = table.sort_values("frame", kind="stable")
    frames = (
        (int(frame), {"x": part.x.to_numpy(float), "y": part.y.to_numpy(float)})
        for frame, part in table.groupby("frame", sort=True)
    )
    return {"input_path": str(path)}, frames


def _run_link(args: argparse.Namespace) -> int:
    source = Path(args.input)
    if source.suffix.lower() in TABLE_SUFFIXES:
        if args.output is None:
            raise InputError(source, "is a table; give the run file to write with -o RUN.h5")
        attrs, frames = _table_frames(source)
        known: dict = {}
    else:
        run = open_run(source)
        if not run.has_table("detections"):
            raise InputError(source, "has no detections to link (run grainpipe detect first)")
        frames = run.frames("detections", ["x", "y"])
        known = run.attrs
        attrs = {}
    target = output_path(args.output or args.input)
    data = _configuration(LINK_DEFAULTS, args)
    if args.search_range is not None:
        if not np.isfinite(args.search_range) or args.search_range <= 0:
            raise InputError(source, f"--search-range must be a positive number of px, not {args.search_range}")
        data["search_range_px"] = args.search_range
    if args.memory is not None:
        data["memory"] = args.memory
    config = build(LinkConfig, data, source=args.config or LINK_DEFAULTS)
    diameter = args.diameter_px or known.get("diameter_px")
    fps = args.fps or known.get("fps")
    try:
        search_range = config.search_range(diameter, fps)
    except ValueError as error:
        raise InputError(source, f"{error}: give --search-range PX, or --diameter-px and --fps") from None
    tracker = Tracker(search_range=search_range, memory=config.memory, predict=config.predict)
    lengths = np.zeros(0, dtype=np.int64)
    counts = {"rows": 0, "frames": 0}

    def chunks():
        nonlocal lengths
        pending: list[pd.DataFrame] = []
        held = 0
        for frame, columns in progress(frames, total=None, desc="link", quiet=args.quiet):
            positions = np.column_stack([columns["x"], columns["y"]])
            if not np.isfinite(positions).all():
                row = int(np.flatnonzero(~np.isfinite(positions).all(axis=1))[0])
                raise InputError(source, f"frame {frame}: position {row} of the frame is NaN or infinite")
            ids = tracker.link(frame, positions)
            if tracker.started > len(lengths):  # grow geometrically: one resize per doubling of the track count
                lengths = np.concatenate(
                    [lengths, np.zeros(max(tracker.started, 2 * len(lengths)) - len(lengths), np.int64)]
                )
            np.add.at(lengths, ids, 1)
            pending.append(
                pd.DataFrame(
                    {
                        "frame": np.full(len(ids), frame, np.int64),
                        "particle": ids,
                        "x": positions[:, 0],
                        "y": positions[:, 1],
                    }
                )
            )
            held += len(ids)
            counts["rows"] += len(ids)
            counts["frames"] += 1
            if held >= ROWS_PER_CHUNK:
                yield pd.concat(pending, ignore_index=True)
                pending, held = [], 0
        yield (
            pd.concat(pending, ignore_index=True)
            if pending
            else pd.DataFrame(
                {"frame": np.zeros(0, np.int64), "particle": np.zeros(0, np.int64), "x": np.zeros(0), "y": np.zeros(0)}
            )
        )

    table = StreamedTable(chunks(), derived={"length": lambda chunk: lengths[chunk.particle.to_numpy()]})
    attrs = {**attrs, "search_range_px": search_range, "memory": config.memory}
    if diameter:
        attrs["diameter_px"] = float(diameter)
    if fps:
        attrs["fps"] = float(fps)
    write_stage(target, "tracks", {"tracks": table}, attrs=attrs, config_toml=to_toml(to_mapping(config)))
    if not args.quiet:
        tracks = int(np.count_nonzero(lengths))
        mean = counts["rows"] / tracks if tracks else 0.0
        print(
            f"linked {counts['rows']} detections in {counts['frames']} frames into {tracks} tracks "
            f"(mean length {mean:.1f} frames, search range {search_range:.2f} px); wrote {target}"
        )
    return 0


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


def _run_metrics(args: argparse.Namespace) -> int:
    source = Path(args.input)
    known: dict = {}
    if source.suffix.lower() in TABLE_SUFFIXES:
        if args.output is None:
            raise InputError(source, "is a table; give the run file to write with -o OUT.h5")
        table = _read_table(source)
        label = "table"
    else:
        run = open_run(source)
        if not run.has_table(args.source):
            hint = "run grainpipe link first, or use --source truth" if args.source == "tracks" else "no ground truth"
            raise InputError(source, f"has no {args.source} to measure ({hint})")
        table = run.table(args.source)
        known = run.attrs
        label = args.source
    missing = [column for column in ("frame", "particle", "x", "y") if column not in table]
    if missing:
        need = " (the Lindemann ratio follows each particle)" if missing == ["particle"] else ""
        raise InputError(source, f"has no column {', '.join(missing)}{need}")
    target = output_path(args.output or args.input)
    config = build(MetricsConfig, _configuration(METRICS_DEFAULTS, args), source=args.config or METRICS_DEFAULTS)
    diameter = args.diameter_px or known.get("diameter_px")
    size = args.window_px or known.get("frame_px") or known.get("sensor_px")
    if not diameter:
        raise InputError(source, "needs the sphere diameter: give --diameter-px D")
    if size is None:
        raise InputError(source, "needs the frame size: give --window-px W H")
    phi = args.phi if args.phi is not None else known.get("phi")
    try:
        result = measure(table, float(diameter), Window.of_frame(*size), config, phi=phi)
    except ValueError as error:
        raise InputError(source, str(error)) from None
    tables = {
        "frame_metrics": result.frame_metrics,
        "movie_metrics": result.movie_metrics,
        "gofr": result.gofr,
        "zeta_hist": result.zeta_hist,
        "cells": result.cells,
    }
    attrs = {"metrics_source": label, "diameter_px": float(diameter), "frame_px": [float(v) for v in size]}
    if phi is not None:
        attrs["phi"] = float(phi)
    write_stage(target, "metrics", tables, attrs=attrs, config_toml=to_toml(to_mapping(config)))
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
    return 0


COMMANDS = (
    Command("detect", "find and fit every sphere in every frame of a movie", _add_detect_arguments, _run_detect),
    Command("link", "link detections into trajectories (tracks table)", _add_link_arguments, _run_link),
    Command(
        "metrics",
        "the paper's structure measures per frame and per movie: ψ6, Voronoi ζ classes, g(r), g(D), Lindemann",
        _add_metrics_arguments,
        _run_metrics,
    ),
    Command("info", "show what a run file holds: attributes, stages, tables", _add_info_arguments, _run_info, False),
    Command("export", "write one table of a run file to CSV or Parquet", _add_export_arguments, _run_export, False),
)
