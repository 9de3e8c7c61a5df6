"""A recorded movie through every analysis stage in one call: detect → link → measure (``grainpipe run``).

The configuration of a whole run is one mapping with a table per stage, ``{"detect": {…}, "link": {…},
"metrics": {…}}``, each over its defaults in ``configs/``; a sweep worker and ``grainpipe run`` read the same.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pipeline.config import build, merge, stage_settings
from pipeline.detect import Detections, detect_movie
from pipeline.errors import InputError
from pipeline.link import Tracks, link_detections
from pipeline.metrics import MetricsConfig, MovieResult, measure
from pipeline.store import save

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
    method, diameter_px, frames, region, workers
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
        movie, settings["detect"], method=method, diameter_px=diameter_px, frames=frames, region=region, workers=workers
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
