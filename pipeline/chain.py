"""A recorded movie through every analysis stage in one call: detect → link → measure (``grainpipe run``).

The configuration of a whole run is one mapping with a table per stage, ``{"detect": {…}, "link": {…},
"metrics": {…}}``, each over its defaults in ``configs/``; a sweep worker and ``grainpipe run`` read the same.

Two ways through: :func:`run_movie` returns every table in memory, for a movie of a few thousand frames and a
Python session; :func:`run_into` streams each stage into the run file chunk by chunk, its tables read back frame by
frame, so that memory stays the same for a movie of any length (the commands run this way, stage by stage, through
:func:`detect_into`, :func:`link_into` and :func:`measure_into`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.config import build, merge, stage_settings, to_mapping, to_toml
from pipeline.detect import DetectionPlan, Detections, detect_movie, plan_detection
from pipeline.errors import InputError
from pipeline.link import Linking, Tracks, first_spacing, link_detections, plan_linking
from pipeline.metrics import Measurement, MetricsConfig, MovieResult, measure
from pipeline.store import StreamedTable, file_fingerprint, open_run, save, write_stage

Frames = Iterable[tuple[int, dict[str, np.ndarray]]]
"""A table frame by frame, as :meth:`pipeline.store.RunFile.frames` yields it: ``(frame, {column: values})``."""
Progress = Callable[[Iterable, int | None], Iterable]
"""Wraps an iterable of frames, given their number where known (a progress bar)."""

STAGE_SECTIONS = ("detect", "link", "metrics")
"""The tables of a run's configuration, one per analysis stage."""


def run_settings(
    config: Mapping[str, Any] | None, source: str | os.PathLike[str] = "the run's configuration"
) -> dict[str, dict[str, Any]]:
    """Each stage's configuration mapping for a run: its defaults, then its table in ``config``.

    Raises
    ------
    InputError
        For a table that names no stage, naming ``source``.

    Examples
    --------
    >>> run_settings({"link": {"memory": 4}})["link"]["memory"]
    4
    """
    config = dict(config or {})
    unknown = sorted(set(config) - set(STAGE_SECTIONS))
    if unknown:
        raise InputError(
            source, f"unknown table '{unknown[0]}' (a run's configuration has {', '.join(STAGE_SECTIONS)})"
        )
    for name in STAGE_SECTIONS:
        if not isinstance(config.get(name, {}), Mapping):
            raise InputError(source, f"'{name}' must be a table of that stage's keys")
    return {name: merge(stage_settings(name), config.get(name, {})) for name in STAGE_SECTIONS}


@dataclass(frozen=True)
class MovieRun:
    """What :func:`run_movie` found: each stage's result."""

    detections: Detections
    tracks: Tracks
    metrics: MovieResult

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the three stages into a run file, as ``grainpipe run`` does (:func:`pipeline.store.save`)."""
        for stage in (self.detections, self.tracks, self.metrics):
            save(path, stage)


def run_movie(
    movie: Any,
    config: Mapping[str, Any] | None = None,
    *,
    phi: float | None = None,
    method: str | None = None,
    diameter_px: float | None = None,
    frames: tuple[int, int | None] | None = None,
    region: tuple[tuple[int, int], tuple[int, int]] | None = None,
    workers: int | None = None,
    fps: float | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> MovieRun:
    """Detect, link and measure one movie, as ``grainpipe run`` does.

    Parameters
    ----------
    movie
        A movie file or folder, a reader, or frames in memory (:func:`pipeline.detect.detect_movie`).
    config
        A table per stage (:data:`STAGE_SECTIONS`) over the defaults (:func:`run_settings`).
    phi
        The movie's filling fraction, kept beside its measures.
    method, diameter_px, frames, region, workers, fps
        As :func:`pipeline.detect.detect_movie` takes them.
    on_stage
        Called with each stage's name (``detect``, ``link``, ``metrics``) as it starts: a sweep's progress.

    Raises
    ------
    InputError
        For a movie that cannot be read, a bad configuration, or detections that cannot be linked or measured.
    """
    settings = run_settings(config)
    say = on_stage or (lambda stage: None)
    say("detect")
    found = detect_movie(
        movie,
        settings["detect"],
        method=method,
        diameter_px=diameter_px,
        frames=frames,
        region=region,
        workers=workers,
        fps=fps,
    )
    if found.broken:
        raise InputError(str(found.attrs.get("input_path", "the movie")), found.broken)
    say("link")
    tracks = link_detections(found, settings["link"])
    say("metrics")
    metrics_config = build(MetricsConfig, settings["metrics"], source="metrics.toml")
    try:
        result = measure(tracks.table, found.diameter_px, tuple(found.attrs["frame_px"]), metrics_config, phi=phi)
    except ValueError as error:
        raise InputError(str(found.attrs.get("input_path", "the movie")), str(error)) from None
    return MovieRun(found, tracks, result)


def detect_into(
    plan: DetectionPlan,
    target: str | os.PathLike[str],
    chunks: Iterable[pd.DataFrame] | None = None,
    attrs: Mapping[str, Any] | None = None,
) -> None:
    """Write a planned detection into the run file ``target``, chunk by chunk as it is detected.

    ``chunks`` is the detections table in chunks (default: ``plan.chunks()``, every frame on one thread per core);
    ``attrs`` adds root attributes (the movie file's fingerprint). A movie that breaks part-way keeps the frames
    before it and leaves the break in ``plan.broken`` (the caller says so).
    """
    write_stage(
        target,
        "detections",
        {"detections": StreamedTable(plan.chunks() if chunks is None else chunks)},
        attrs={**plan.attrs, **(attrs or {})},
        config_toml=to_toml(to_mapping(plan.config)),
        late_attrs=lambda: {"detected_frames": plan.detected_frames},
        images={"first_frame": plan.first_frame},
    )


def link_into(
    target: str | os.PathLike[str],
    frames: Frames,
    diameter_px: float | None,
    fps: float | None,
    settings: Mapping[str, Any],
    source: str | os.PathLike[str],
    attrs: Mapping[str, Any] | None = None,
    progress: Progress | None = None,
) -> Linking:
    """Link detections (``frames`` with columns ``x, y``) into the run file ``target``'s ``tracks``, chunk by chunk;
    the search range from ``settings`` or from D (px), the fps and the first frame's spacing
    (:func:`pipeline.link.plan_linking`). Returns the linking, which counts what it linked.

    Raises
    ------
    InputError
        For a configuration that is not valid, no search range, or a NaN position, naming ``source``.
    """
    spacing, frames = first_spacing(frames)
    linking = plan_linking(settings, diameter_px, fps, source, spacing)
    table = StreamedTable(linking.chunks(frames, progress=progress), {"length": linking.lengths_of})
    attrs = {**(attrs or {}), **linking.attrs}
    attrs.update({"diameter_px": float(diameter_px)} if diameter_px else {})
    attrs.update({"fps": float(fps)} if fps else {})
    write_stage(target, "tracks", {"tracks": table}, attrs=attrs, config_toml=to_toml(to_mapping(linking.config)))
    return linking


def measure_into(
    target: str | os.PathLike[str],
    frames: Frames,
    diameter_px: float,
    window_px: tuple[float, float],
    config: MetricsConfig,
    *,
    phi: float | None = None,
    label: str = "tracks",
    source: str | os.PathLike[str] | None = None,
    rows_per_chunk: int = 1 << 16,
) -> MovieResult:
    """Measure a table streamed frame by frame (``frames`` with columns ``x, y`` and, for the Lindemann ratios,
    ``particle``) into the run file ``target``'s ``metrics``: the per-cell table is written as it is measured and
    the movie's tables once every frame is in (:class:`pipeline.metrics.Measurement`). ``label`` says which table
    was measured. Returns the measures, without the per-cell table (it is in the file).

    Raises
    ------
    InputError
        For D or a window that cannot be measured, or a NaN position, naming ``source`` (default ``target``).
    """
    source = source or target
    try:
        measurement = Measurement(diameter_px, window_px, config, phi)
    except ValueError as error:
        raise InputError(source, str(error)) from None
    results: list[MovieResult] = []

    def cells() -> Iterator[pd.DataFrame]:
        pending: list[dict[str, np.ndarray]] = []
        held = 0
        try:
            for frame, columns in frames:
                part = measurement.add(frame, columns["x"], columns["y"], columns.get("particle"))
                pending.append(part)
                held += len(part["frame"])
                if held >= rows_per_chunk:
                    yield Measurement.cells_table(pending)
                    pending, held = [], 0
        except ValueError as error:
            raise InputError(source, str(error)) from None
        yield Measurement.cells_table(pending)
        results.append(measurement.result())

    def table(name: str) -> Callable[[], pd.DataFrame]:
        return lambda: results[0].tables()[name]

    tables = {"cells": StreamedTable(cells()), **{name: table(name) for name in MovieResult.MEASURE_TABLES}}
    attrs = {"metrics_source": label, **measurement.attrs}
    write_stage(target, "metrics", tables, attrs=attrs, config_toml=to_toml(to_mapping(config)))
    return results[0]


def run_into(
    movie: Any,
    target: str | os.PathLike[str],
    config: Mapping[str, Any] | None = None,
    *,
    phi: float | None = None,
    method: str | None = None,
    diameter_px: float | None = None,
    frames: tuple[int, int | None] | None = None,
    region: tuple[tuple[int, int], tuple[int, int]] | None = None,
    workers: int | None = None,
    fps: float | None = None,
) -> MovieResult:
    """Detect, link and measure one movie into the run file ``target``, each stage streamed through the file, in
    memory that does not grow with the movie's length; the arguments are those of :func:`run_movie`. Returns the
    movie's measures (the tables are in the file: :func:`pipeline.store.open_run`).

    Raises
    ------
    InputError
        As :func:`run_movie`; a movie that breaks part-way ends in an error after its good frames are detected.
    """
    settings = run_settings(config)
    target = Path(target)
    plan = plan_detection(
        movie,
        settings["detect"],
        method=method,
        diameter_px=diameter_px,
        frames=frames,
        region=region,
        fps=fps,
        workers=workers,
    )
    with plan.movie:
        fingerprint = file_fingerprint(movie) if isinstance(movie, (str, os.PathLike)) and Path(movie).is_file() else {}
        detect_into(plan, target, plan.chunks(workers), fingerprint)
    if plan.broken:
        raise InputError(plan.broken.source, plan.broken.problem)
    detected = open_run(target)
    frames_found = detected.frames("detections", ["x", "y"])
    link_into(
        target, frames_found, detected.attrs.get("diameter_px"), detected.attrs.get("fps"), settings["link"], target
    )
    linked = open_run(target)
    metrics_config = build(MetricsConfig, settings["metrics"], source="metrics.toml")
    tracked = linked.frames("tracks", ["particle", "x", "y"])
    diameter, size = linked.attrs["diameter_px"], tuple(linked.attrs["frame_px"])
    return measure_into(target, tracked, diameter, size, metrics_config, phi=phi)
