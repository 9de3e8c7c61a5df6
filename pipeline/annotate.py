"""Seeing is believing: a movie's frames with what grainpipe found in them drawn on top — the first thing to do with
one's own footage (``grainpipe annotate MOVIE RUN.h5 -o OUT.png|.mp4|.avi``).

Each sphere detected is drawn as its outline (a circle of the run's D) with its centre; where the run holds tracks,
each track is drawn in its own colour with the path of its last :data:`TAIL_FRAMES` frames. Frames of more than
8 bits are shown between the 0.1st and 99.9th percentiles of the first frame drawn.
"""

from __future__ import annotations

import argparse
import os
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pipeline.command import output_path
from pipeline.errors import InputError
from pipeline.readers import Selection, open_movie, opencv_quiet, parse_frames
from pipeline.store import atomic_file, open_run

TAIL_FRAMES = 10
IMAGE_SUFFIXES = (".png",)
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
"""Track colours (RGB; matplotlib's tab10 without its grey)."""
DETECTION_COLOUR = (0, 230, 0)
SHIFT = 4
"""cv2's fixed-point bits for sub-pixel drawing (1/16 px)."""


def _to_8bit(frame: np.ndarray, low: float, high: float) -> np.ndarray:
    if frame.dtype == np.uint8:
        return frame
    scaled = (frame.astype(np.float32) - low) * (255.0 / max(high - low, 1e-12))
    return np.clip(scaled, 0, 255).astype(np.uint8)


def annotate(
    movie: str | os.PathLike[str],
    run_path: str | os.PathLike[str],
    target: str | os.PathLike[str],
    frames: tuple[int, int | None] | None = None,
    tail_frames: int = TAIL_FRAMES,
) -> list[int]:
    """Draw the detections (or tracks) of the run file ``run_path`` on the frames of ``movie`` into ``target``: a
    PNG of the first frame selected, or an MP4 or AVI (Motion JPEG) of every frame selected (default: the frames
    the run detected). Returns the indices of the frames drawn.

    Raises
    ------
    InputError
        If the movie, the run file or the target cannot be used, or the run holds neither detections nor tracks.
    """
    target = Path(target)
    suffix = target.suffix.lower()
    if suffix not in IMAGE_SUFFIXES and suffix not in VIDEO_CODECS:
        raise InputError(target, "must end in .png, .mp4 or .avi")
    run = open_run(run_path)
    table = "tracks" if run.has_table("tracks") else "detections"
    if not run.has_table(table):
        raise InputError(run.path, "has no detections or tracks to draw (run grainpipe detect first)")
    diameter = float(run.attrs["diameter_px"])
    columns = ["x", "y", "particle"] if table == "tracks" else ["x", "y"]
    if frames is None:
        start = int(run.attrs.get("first_frame_index", 0))
        detected = run.attrs.get("detected_frames")
        frames = (start, start + int(detected) if detected else None)
    start, stop = frames
    if suffix in IMAGE_SUFFIXES:
        stop = start + 1
    drawn: list[int] = []
    with open_movie(movie, Selection(start=start, stop=stop)) as reader:
        first = reader.first_frame()
        low, high = (0.0, 255.0) if first.dtype == np.uint8 else np.percentile(first, [0.1, 99.9])
        height, width = reader.shape
        rows: Iterator[tuple[int, dict[str, np.ndarray]]] = run.frames(table, columns)
        pending = next(rows, None)
        tails: dict[int, deque] = {}
        with atomic_file(target) as temporary:
            writer = None
            # OpenCV picks the container by the name's suffix: the video is written under one that keeps it.
            video = temporary.with_name(temporary.name + suffix)
            if suffix in VIDEO_CODECS:
                fps = float(reader.attrs.get("fps", run.attrs.get("fps", 25.0)))
                with opencv_quiet():
                    writer = cv2.VideoWriter(
                        str(video), cv2.VideoWriter_fourcc(*VIDEO_CODECS[suffix]), fps, (width, height)
                    )
                if not writer.isOpened():
                    raise InputError(target, f"cannot be written: OpenCV has no {suffix} writer here")
            try:
                for index, frame in reader:
                    while pending is not None and pending[0] < index:
                        pending = next(rows, None)
                    found = pending[1] if pending is not None and pending[0] == index else None
                    image = cv2.cvtColor(_to_8bit(frame, low, high), cv2.COLOR_GRAY2BGR)
                    _draw(image, found, diameter, tails, tail_frames)
                    if writer is not None:
                        writer.write(image)
                    else:
                        ok, encoded = cv2.imencode(".png", image)
                        if not ok:
                            raise InputError(target, "the image cannot be encoded")
                        temporary.write_bytes(encoded.tobytes())
                    drawn.append(index)
                if writer is not None:
                    writer.release()
                    os.replace(video, temporary)
            finally:
                video.unlink(missing_ok=True)
    return drawn


def _draw(image: np.ndarray, found, diameter: float, tails: dict[int, deque], tail_frames: int) -> None:
    """Outlines and centres of one frame's spheres, and the tracks' tails, drawn into ``image`` (BGR)."""
    if found is None:
        return
    scale = 2**SHIFT
    radius = round(0.5 * diameter * scale)
    particles = found.get("particle")
    for k, (x, y) in enumerate(zip(found["x"], found["y"], strict=True)):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        centre = (round(x * scale), round(y * scale))
        if particles is None:
            colour = DETECTION_COLOUR[::-1]
        else:
            particle = int(particles[k])
            colour = PALETTE[particle % len(PALETTE)][::-1]
            tail = tails.setdefault(particle, deque(maxlen=tail_frames))
            tail.append(centre)
            if len(tail) > 1:
                cv2.polylines(image, [np.array(tail, np.int32)], False, colour, 1, cv2.LINE_AA, SHIFT)
        cv2.circle(image, centre, radius, colour, 1, cv2.LINE_AA, SHIFT)
        cv2.circle(image, centre, 2 * scale, colour, -1, cv2.LINE_AA, SHIFT)


def run_annotate(args: argparse.Namespace) -> int:
    """``grainpipe annotate`` (its arguments: :mod:`pipeline.commands`)."""
    target = output_path(args.output)
    args.tail = TAIL_FRAMES if args.tail is None else args.tail
    if args.tail < 1:
        raise InputError("--tail", f"must be at least 1, not {args.tail}")
    drawn = annotate(args.movie, args.run, target, parse_frames(args.frames) if args.frames else None, args.tail)
    if not args.quiet:
        what = f"frame {drawn[0]}" if len(drawn) == 1 else f"{len(drawn)} frames ({drawn[0]}–{drawn[-1]})"
        print(f"drew {what} of {args.movie} with the spheres of {args.run}; wrote {target}")
    return 0
