"""Detection of a whole movie: every decision ``grainpipe detect`` makes, as one Python call.

:func:`plan_detection` looks at the movie's first frame and decides what the frames are fitted with — D (given, the
movie's own, or estimated), the method (the default follows the spheres' look), the illumination divided out and
the plate's texture fitted against — and says each decision as a :class:`Note`. :meth:`DetectionPlan.chunks` then
detects every frame on threads, in order, as chunks of the detections table, so that a movie of any length streams
into a run file; :func:`detect_movie` gathers them into one table. The CLI and a sweep worker call the same two.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from pipeline.config import build, merge, stage_settings, to_mapping
from pipeline.detect.appearance import Appearance, decide_appearance, decide_polarity, full_scale, inverted
from pipeline.detect.background import FlatFielded, estimate_illumination, estimate_plate
from pipeline.detect.config import DetectConfig
from pipeline.detect.diameter import estimated_diameter, refined_estimate
from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.frame_ops import LEVEL_MEAN_PX, saturation
from pipeline.detect.locator import COLUMNS, Locator
from pipeline.detect.look import look_note, method_for_look
from pipeline.detect.methods import make_locator
from pipeline.detect.quality import (
    MAX_SATURATED_ESTIMATE,
    SATURATED_NOTE,
    Quality,
    assess,
    saturated_share,
    too_dim,
    too_saturated,
    unsaturated,
)
from pipeline.detect.spot import SpotLocator, clipped_step_noise, mask_radius, measure_spots
from pipeline.errors import InputError
from pipeline.parallel import ordered_map
from pipeline.readers import MappedMovie, MovieBroken, MovieReader, Selection, movie_of

SPOT_EDGE_WIDTHS = 4.0
"""An ideal particle narrower than this many edge widths w (D/2 < 2w) has no plateau: its image is its edge's blur,
a spot, and the default finds it as one (the fast method's candidates miss most such disks)."""
ROWS_PER_CHUNK = 1 << 16
"""Detections are handed on in chunks of at least this many rows (and one frame's at most more)."""
PLATE_FRAMES = 100
"""Frames, spread evenly over the selection, in which the plate's texture is looked for."""


@dataclass(frozen=True)
class Note:
    """A decision detection made, or something it saw, in words: ``topic`` is one of ``colour``, ``polarity``,
    ``diameter``, ``method``, ``threshold``, ``light``, ``plate``, ``look``, ``saturation`` and ``quality``."""

    topic: str
    text: str


@dataclass
class DetectionPlan:
    """What detection decided for a movie before detecting its frames (:func:`plan_detection`).

    Attributes
    ----------
    movie
        The movie, its frames and region selected.
    config
        The detection parameters as used: D in px and the method decided.
    locator
        What fits each frame (divided by the illumination first, where it is uneven).
    notes
        The decisions, in the order they were made.
    attrs
        What the run file records of them.
    offset
        The region's corner (px), added to every position so that positions are in the whole frame's pixels.
    first_frame
        The first frame detected, as read (the region only): the run file keeps it to show what was seen.
    """

    movie: MovieReader
    config: DetectConfig
    locator: Locator
    notes: list[Note]
    attrs: dict[str, Any]
    offset: np.ndarray
    first_frame: np.ndarray = field(repr=False)
    detected_frames: int = 0
    detected_rows: int = 0
    broken: MovieBroken | None = field(default=None, repr=False)

    def chunks(
        self,
        workers: int | None = None,
        progress: Callable[[Iterable, int], Iterable] | None = None,
        rows_per_chunk: int | None = None,
        skip: int = 0,
    ) -> Iterator[pd.DataFrame]:
        """The detections table in chunks of about ``rows_per_chunk`` rows, frames in order, detected on
        ``workers`` threads (default one per core); the last chunk may be empty. ``progress`` wraps the iterator
        of detected frames (``progress(iterable, total)``, a progress bar). The first ``skip`` frames of the
        selection are left out (detected already, by a run that was interrupted: they count in
        :attr:`detected_frames` only if the caller adds them). A movie that breaks part-way ends the table at the
        last good frame and is kept in :attr:`broken`."""
        offset = self.offset
        rows_per_chunk = rows_per_chunk or ROWS_PER_CHUNK

        def locate(item: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
            index, frame = item
            return index, self.locator.locate_array(frame) + offset

        found: list[np.ndarray] = []
        indices: list[np.ndarray] = []
        pending = 0
        first = self.movie.selection.start + skip
        frames = ordered_map(locate, self.movie.read(first, first + len(self.movie) - skip), workers)
        try:
            for index, rows in progress(frames, len(self.movie) - skip) if progress else frames:
                found.append(rows)
                indices.append(np.full(len(rows), index, dtype=np.int64))
                self.detected_frames += 1
                self.detected_rows += len(rows)
                pending += len(rows)
                if pending >= rows_per_chunk:
                    yield _detections_chunk(indices, found)
                    found, indices, pending = [], [], 0
        except MovieBroken as error:
            self.broken = error
        yield _detections_chunk(indices, found)


@dataclass(frozen=True)
class Detections:
    """What :func:`detect_movie` found and decided.

    Attributes
    ----------
    table
        One row per sphere and frame: ``frame`` and the columns of :data:`pipeline.detect.locator.COLUMNS`.
    config
        The detection parameters as used (``diameter_px``, ``method``).
    notes
        The decisions made and what was seen, as :class:`Note`.
    attrs
        What a run file records of them (:func:`pipeline.store.write_stage`).
    first_frame
        The first frame detected, as read (the region only; positions in ``table`` are the whole frame's).
    broken
        Where and why the movie broke part-way (the table then ends before that frame), or None.
    """

    table: pd.DataFrame
    config: DetectConfig
    notes: tuple[Note, ...]
    attrs: Mapping[str, Any]
    first_frame: np.ndarray = field(repr=False)
    broken: str | None = None
    stage: ClassVar[str] = "detections"

    def tables(self) -> dict[str, pd.DataFrame]:
        """The run file's tables of this stage, by name (:func:`pipeline.store.save`)."""
        return {"detections": self.table}

    def images(self) -> dict[str, np.ndarray]:
        """The run file's images of this stage, by name (:func:`pipeline.store.save`)."""
        return {"first_frame": self.first_frame}

    @property
    def diameter_px(self) -> float:
        return self.config.diameter_px

    @property
    def method(self) -> str:
        return self.config.method


def detect_movie(
    movie: Any,
    config: DetectConfig | Mapping[str, Any] | None = None,
    *,
    method: str | None = None,
    diameter_px: float | None = None,
    frames: tuple[int, int | None] | None = None,
    region: tuple[tuple[int, int], tuple[int, int]] | None = None,
    workers: int | None = None,
    fps: float | None = None,
    **settings: Any,
) -> Detections:
    """Find and fit every sphere in every frame of a movie, deciding what ``grainpipe detect`` decides.

    Parameters
    ----------
    movie
        A movie file or folder of images (:func:`pipeline.readers.open_movie`), a reader, or the frames themselves
        (a 3-D array, frames × height × width, or a sequence of 2-D arrays).
    config
        Detection parameters: a :class:`DetectConfig`, or a mapping of some of its keys over the defaults of
        ``configs/detect.toml``.
    method
        A method by name, kept whatever the spheres look like; without one the configuration's is used, and the
        fast default becomes the profile method where the spheres are not bright disks, or the spot method where
        the first frame shows small spots and no layer of disks.
    diameter_px
        D in px; default the movie's own (an HDF5 stack may record it), else the configuration's (0: estimated).
    frames, region
        The frames (start, stop) and the region ((x0, x1), (y0, y1)) in px to detect in; default all.
    workers
        Threads detecting frames, and reading the first frame's two polarities (default one per core).
    fps
        The frame rate, where the movie does not record it (TIFF stacks, folders of images) or records it wrong;
        linking takes its search range from it.
    **settings
        Single keys of the configuration, e.g. ``fit_size=True``.

    Returns
    -------
    Detections
        The table, the parameters as used, and the notes of each decision.

    Examples
    --------
    Twelve bright disks on a dark plate, D = 20 px (a movie needs at least ten wholly inside its frame to be taken
    for a layer of spheres, :mod:`pipeline.detect.quality`):

    >>> yy, xx = np.mgrid[0:120, 0:160]
    >>> disk = lambda x, y: 1 / (1 + np.exp(2 * (np.hypot(xx - x, yy - y) - 10) / 1.5))
    >>> frame = (20 + 200 * sum(disk(25.3 + 36 * i, 24.6 + 35 * j) for i in range(4) for j in range(3)))
    >>> found = detect_movie(np.stack([frame, frame]).astype(np.uint8), diameter_px=20.0, workers=1)
    >>> found.method, found.table.frame.value_counts().sort_index().tolist(), found.attrs["quality_usable"]
    ('fast', [12, 12], True)
    >>> found.table[["x", "y"]].round(1).values.tolist()[:2]
    [[25.3, 24.6], [61.3, 24.6]]
    """
    plan = plan_detection(
        movie,
        config,
        method=method,
        diameter_px=diameter_px,
        frames=frames,
        region=region,
        fps=fps,
        workers=workers,
        **settings,
    )
    with plan.movie:
        table = pd.concat(list(plan.chunks(workers)), ignore_index=True)
    return Detections(
        table=table,
        config=plan.config,
        notes=tuple(plan.notes),
        attrs={**plan.attrs, "detected_frames": plan.detected_frames},
        first_frame=plan.first_frame,
        broken=str(plan.broken) if plan.broken else None,
    )


def plan_detection(
    movie: Any,
    config: DetectConfig | Mapping[str, Any] | None = None,
    *,
    method: str | None = None,
    diameter_px: float | None = None,
    frames: tuple[int, int | None] | None = None,
    region: tuple[tuple[int, int], tuple[int, int]] | None = None,
    source: str = "detect.toml",
    look_check: bool = True,
    fps: float | None = None,
    workers: int | None = None,
    **settings: Any,
) -> DetectionPlan:
    """Open the movie and decide what its frames are fitted with (module docstring); the arguments are those of
    :func:`detect_movie`, ``source`` names the configuration in errors. ``look_check`` asks whether the spheres look
    like the fits' bright disks (:func:`pipeline.detect.look.look_note`, which changes no decision:
    ``grainpipe detect --quiet`` leaves it out). Whether the first frame shows a layer of spheres at all is always
    judged (:mod:`pipeline.detect.quality`). ``workers`` threads (default one per core) read the first frame's two
    polarities; :meth:`DetectionPlan.chunks` takes the threads that detect the frames.

    Raises
    ------
    InputError
        For a movie that cannot be read, a configuration that is not valid, a D that cannot be estimated, or a
        method that cannot work on the movie.
    """
    data = to_mapping(config) if isinstance(config, DetectConfig) else merge(stage_settings("detect"), config or {})
    data.update(settings)
    if method is not None:
        data["method"] = method
    start, stop = frames or (0, None)
    columns, rows = region or (None, None)
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError("--fps", f"must be a positive number of frames per second, not {fps}")
    reader = movie_of(movie, Selection(start=start, stop=stop, rows=rows, columns=columns))
    if fps is not None:
        reader.attrs["fps"] = float(fps)
    try:
        return _decide(reader, data, method is not None, diameter_px, source, look_check, workers)
    except BaseException:
        reader.close()
        raise


def _decide(
    reader: MovieReader,
    data: dict,
    method_given: bool,
    diameter_px: float | None,
    source: str,
    look_check: bool,
    workers: int | None,
) -> DetectionPlan:
    """The decisions of :func:`plan_detection` on an open reader."""
    start = reader.selection.start
    diameter = diameter_px or reader.attrs.get("diameter_px")
    if diameter is not None:
        data["diameter_px"] = float(diameter)
    config = build(DetectConfig, data, source=source)
    notes = []
    if reader.colour:
        notes.append(Note("colour", f"{reader.path} is in colour; frames are converted to grey"))
    as_read = reader.first_frame()
    dim = too_dim(as_read)
    if dim is not None and method_given and config.method != "accurate":
        if config.refuse_unusable:
            raise InputError(
                reader.path,
                f"frame {start}: {dim}: --method {config.method} cannot find them; leave --method out, or give "
                "--method accurate, which fits the model of the whole frame; or expose longer, open the aperture or "
                "raise the light",
            )
        notes.append(Note("quality", f"frame {start}: {dim}"))
    elif dim is not None:
        # Only the whole frame's model, its levels read on the frame averaged over a few pixels, finds such spheres.
        config = dataclasses.replace(config, method="accurate", averaged_levels=True)
        notes.append(
            Note(
                "method",
                f"frame {start}: {dim}: they are fitted with the model of the whole frame, its levels read on the "
                f"frame averaged over {LEVEL_MEAN_PX} × {LEVEL_MEAN_PX} pixels (--method accurate); expose longer, "
                "open the aperture or raise the light for more precise positions",
            )
        )
    clipped = too_saturated(as_read) if config.diameter_px == 0 else None
    if clipped is not None:
        raise InputError(reader.path, f"frame {start}: {clipped}")
    if config.method == "spot":
        return _finish(reader, config.diameter_px == 0, *_spots(reader, config, as_read, notes), as_read, look_check)
    asked, noted = config, list(notes)
    saturated = saturated_share(as_read)
    appearance, estimate = _appearance(reader, config, as_read, notes, saturated > MAX_SATURATED_ESTIMATE, workers)
    first = appearance.prepare(as_read)
    estimated = config.diameter_px == 0
    if estimated:
        diameter, how = estimate
        config = dataclasses.replace(config, diameter_px=diameter)
        notes.append(
            Note(
                "diameter",
                f"D = {diameter:.2f} px, estimated from frame {start} by {how} (give --diameter-px to set it)",
            )
        )
    if not method_given and config.diameter_px < SPOT_EDGE_WIDTHS * config.edge_width_px:
        spotted = _spots_instead(
            reader,
            asked,
            as_read,
            noted,
            f"the disks fitted to frame {start} would be {config.diameter_px:.2f} px across, under the "
            f"{SPOT_EDGE_WIDTHS:g} w = {SPOT_EDGE_WIDTHS * config.edge_width_px:g} px of an ideal particle without "
            "a plateau",
        )
        if spotted is not None:
            return _finish(reader, asked.diameter_px == 0, *spotted, as_read, look_check)
    # Bright spheres clipped flat, detected as read (:func:`_appearance`): only the whole frame's model censors them.
    clipped_flat = not appearance.dark and saturated > MAX_SATURATED_ESTIMATE
    if clipped_flat and not method_given:
        config = dataclasses.replace(config, method="accurate")
        notes.append(
            Note(
                "method",
                f"{saturated:.0%} of frame {start}'s pixels are saturated: the spheres are fitted with "
                "the model of the whole frame, which censors the clipped pixels and fits the unclipped edges "
                "(--method accurate)",
            )
        )
    kept = method_given or clipped_flat or dim is not None
    chosen, share = (config.method, math.nan) if kept else method_for_look(first, config)
    if chosen != config.method:
        config = dataclasses.replace(config, method=chosen)
        notes.append(
            Note(
                "method",
                f"the spheres of frame {start} are not bright disks ({share:.0%} of the disks the fast method finds is "
                f"bright, over 90 % for such disks); they are fitted with their own radial profile, measured on that "
                f"frame (--method {chosen})",
            )
        )
    # The illumination is read from the spheres' signals, which clipping flattens.
    locator, light = _flat_fielded(reader, config, first, notes, read_light=not clipped_flat)
    valid = unsaturated(as_read)
    quality = assess(first, locator.locate_array(first), config, judge_model=not method_given, valid=valid)
    if not quality.usable and not method_given:
        spotted = _spots_instead(
            reader, asked, as_read, noted, f"frame {start} shows no layer of disks ({' and '.join(quality.problems)})"
        )
        if spotted is not None:
            return _finish(reader, asked.diameter_px == 0, *spotted, as_read, look_check)
    return _finish(reader, estimated, notes, appearance, config, locator, light, quality, as_read, look_check)


def _spots_instead(
    reader: MovieReader, config: DetectConfig, as_read: np.ndarray, notes: list[Note], why: str
) -> tuple[list[Note], Appearance, DetectConfig, Locator, None, Quality] | None:
    """The spot method's decisions (:func:`_spots`) where the default turns to it for the reason ``why``; None where
    the first frame shows no spots either, or spots that are no usable layer."""
    try:
        spotted = _spots(reader, config, as_read, notes, why)
    except InputError:
        return None
    return spotted if spotted[-1].usable else None


def _spots(
    reader: MovieReader, config: DetectConfig, as_read: np.ndarray, notes: list[Note], instead: str | None = None
) -> tuple[list[Note], Appearance, DetectConfig, Locator, None, Quality]:
    """The spot method's decisions (:func:`pipeline.detect.spot.measure_spots` on the first frame as read): the
    spots' polarity (as configured, or decided), the centroid mask (from D where given, else measured) and the mass
    threshold; dark spots are inverted. ``instead`` says why the default turns to spots, where it does.

    Raises
    ------
    InputError
        If the first frame shows no spots.
    """
    start = reader.selection.start
    dark = None if config.polarity == "auto" else config.polarity == "dark"
    radius = mask_radius(config.diameter_px) if config.diameter_px else None
    try:
        look = measure_spots(as_read, radius, dark)
    except ValueError as error:
        raise InputError(reader.path, f"frame {start}: the spot method: {error}") from None
    notes = list(notes)
    appearance = (
        Appearance(True, np.ones(as_read.shape, np.float32), full_scale(as_read)) if look.dark else Appearance(False)
    )
    if not config.diameter_px:
        config = dataclasses.replace(config, diameter_px=look.diameter_px)
    config = dataclasses.replace(config, method="spot")
    first = appearance.prepare(as_read)
    locator = SpotLocator(config, look.min_mass, clipped_step_noise(first))
    quality = assess(first, locator.locate_array(first), config, judge_model=False, valid=unsaturated(as_read))
    if instead is not None:
        notes.append(
            Note(
                "method",
                f"{instead}; it shows {quality.spheres_inside} small spots, whose masses stand "
                f"{look.class_ratio:.1f} times apart from the plate's texture: they are found as spots (--method spot)",
            )
        )
    if look.dark:
        why = "polarity = dark" if dark else "the inverted frame's spots stand further apart from its texture"
        notes.append(
            Note("polarity", f"the spots of frame {start} are darker than the plate ({why}); frames are inverted")
        )
    if radius is None:
        notes.append(
            Note(
                "diameter",
                f"D = {config.diameter_px:.0f} px, the centroid mask's diameter (its radius twice the spots' radius of "
                f"gyration, measured on frame {start}; give --diameter-px to set it)",
            )
        )
    notes.append(Note("threshold", f"spots are those of a mass above {look.min_mass:.3g}, measured on frame {start}"))
    return notes, appearance, config, locator, None, quality


def _finish(
    reader: MovieReader,
    estimated: bool,
    notes: list[Note],
    appearance: Appearance,
    config: DetectConfig,
    locator: Locator,
    light: np.ndarray | None,
    quality: Quality,
    as_read: np.ndarray,
    look_check: bool,
) -> DetectionPlan:
    """The plan of the frames prepared by ``appearance`` (``reader`` as read) fitted by ``locator``, whose first
    frame's quality is ``quality``: its notes of saturation, quality and look, the plate's texture for the fast
    method, and the run file's attributes."""
    start = reader.selection.start
    if appearance.changes_frames:
        reader = MappedMovie(reader, appearance.prepare)
    first = appearance.prepare(as_read)
    if quality.saturated > SATURATED_NOTE:
        notes.append(
            Note(
                "saturation",
                f"{quality.saturated:.0%} of frame {start}'s pixels are saturated (at {saturation(as_read.dtype):g}); "
                "positions come from the spheres' unclipped edges, several times less precise than an exposure "
                "that clips none would give (shorten the exposure or lower the gain)",
            )
        )
    if not quality.usable:
        seen = " and ".join(quality.problems)
        if config.refuse_unusable:
            raise InputError(
                reader.path,
                f"frame {start}: no layer of spheres is seen: {seen}; give --diameter-px or --method, or "
                "--set refuse_unusable=false to keep the detections, marked unusable, and look at them with "
                "grainpipe annotate",
            )
        notes.append(Note("quality", f"frame {start} shows no layer of spheres: {seen}; the run is marked unusable"))
    elif look_check and config.method in ("fast", "accurate"):
        seen = look_note(first, locator, config, quality.unexplained)
        if seen is not None:
            notes.append(Note("look", f"the spheres of frame {start} {seen}"))
    plate = None
    if config.plate_map and config.method == "fast":
        plate, sampled = _plate_map(reader, locator)
        if plate is not None:
            locator = FastLocator(config, plate)
            locator = FlatFielded(locator, light) if light is not None else locator
            low, high = np.percentile(plate, [1, 99])
            notes.append(
                Note(
                    "plate",
                    f"the plate is textured (brightness {low:.3f}–{high:.3f} of its median, 1st–99th percentile, "
                    f"seen between the spheres of {sampled} frames); spheres are fitted against it "
                    "(--set plate_map=false to ignore it)",
                )
            )
    selection = reader.selection
    height, width = reader.full_shape
    attrs: dict[str, Any] = {
        "input_path": str(reader.path),
        "diameter_px": config.diameter_px,
        "diameter_estimated": estimated,
        "detect_method": config.method,
        "frame_px": [int(width), int(height)],
        "flat_field": light is not None,
        "plate_map": plate is not None,
        "first_frame_index": int(start),
        "polarity": "dark" if appearance.dark else "bright",
        "plate_subtracted": bool(appearance.level is not None and not appearance.dark),
        **quality.attrs(),
    }
    if selection.rows or selection.columns:
        columns = selection.columns or (0, width)
        rows = selection.rows or (0, height)
        attrs["region_px"] = [*columns, *rows]
    if "fps" in reader.attrs:
        attrs["fps"] = reader.attrs["fps"]
    x0 = selection.columns[0] if selection.columns else 0
    y0 = selection.rows[0] if selection.rows else 0
    offset = np.array([x0, y0, 0, 0, 0, 0, 0], dtype=float)
    return DetectionPlan(reader, config, locator, notes, attrs, offset, as_read)


def _appearance(
    reader: MovieReader,
    config: DetectConfig,
    frame: np.ndarray,
    notes: list[Note],
    clipped_flat: bool,
    workers: int | None,
) -> tuple[Appearance, tuple[float, str] | None]:
    """How the frames are prepared (:mod:`pipeline.detect.appearance`): the polarity as configured or decided from
    ``frame`` (the first frame as read), and the back-light or uneven plate taken out; and D as estimated on the
    frame of that polarity, where D is not known: on the frame prepared, refined there
    (:func:`pipeline.detect.diameter.refined_estimate`), the back-light or plate taken again for the refined D (taken
    for a D 0.5 % off, the back-lit φ = 0.80 layer's light cost its y axis 5 % of σ). Bright spheres
    ``clipped_flat`` (more than :data:`~pipeline.detect.quality.MAX_SATURATED_ESTIMATE` of the pixels saturated) are
    left as read. ``workers`` threads read the two polarities (:func:`pipeline.detect.appearance.decide_polarity`)."""
    start = reader.selection.start
    estimate = None
    try:
        if config.polarity == "auto":
            polarity = decide_polarity(frame, config, workers)
            dark, estimate = polarity.dark, polarity.diameter
        else:
            dark = config.polarity == "dark"
            if not config.diameter_px:
                estimate = estimated_diameter(inverted(frame) if dark else frame, config)
        if not dark and clipped_flat:
            # The plate's level is read between the spheres, where clipped neighbours' edges now meet.
            appearance = Appearance(False, None)
        else:
            appearance = decide_appearance(frame, config, dark, estimate[0] if estimate else config.diameter_px)
        if estimate is not None:
            # D again on the frame prepared, unless it is the one the polarity was told on; refined there, and the
            # back-light or plate then taken for that D.
            first = appearance.prepare(frame)
            found = estimated_diameter(first, config) if appearance.changes_frames else estimate
            estimate = refined_estimate(first, config, found)
            if appearance.changes_frames and estimate[0] != found[0]:
                appearance = decide_appearance(frame, config, dark, estimate[0])
    except ValueError as error:
        raise InputError(reader.path, f"frame {start}: cannot estimate D ({error}); give --diameter-px") from None
    if appearance.dark:
        low, high = np.percentile(appearance.level, [1, 99])
        if config.polarity != "auto":
            why = "polarity = dark"
        elif polarity.share_as_is < 0:
            why = "D can be estimated on the inverted frame only"
        else:
            why = (
                f"{polarity.share_inverted:.0%} of the disks found in the inverted frame is bright, "
                f"{polarity.share_as_is:.0%} as it is"
            )
        notes.append(
            Note(
                "polarity",
                f"the spheres of frame {start} are darker than the plate, back-lit ({why}); frames are divided by the "
                f"back-light ({low:.3f}–{high:.3f} of its mean, 1st–99th percentile) and inverted "
                "(--set polarity=bright to keep them)",
            )
        )
    elif appearance.level is not None:
        low, high = np.percentile(appearance.level, [1, 99])
        notes.append(
            Note(
                "plate",
                f"the plate's level varies across frame {start} ({low:.1f}–{high:.1f}, 1st–99th percentile); it is "
                "subtracted from every frame",
            )
        )
    return appearance, estimate


def _flat_fielded(
    reader: MovieReader, config: DetectConfig, first: np.ndarray, notes: list[Note], read_light: bool
) -> tuple[Locator, np.ndarray | None]:
    """The locator of the method decided, dividing every frame by the illumination where the first frame's spheres
    show it uneven (``flat_field``, and ``read_light``), and that illumination (None where it is even)."""
    start = reader.selection.start
    try:
        locator = make_locator(config, first)
    except ValueError as error:
        raise InputError(reader.path, f"frame {start}: {error}") from None
    light = estimate_illumination(first, locator) if config.flat_field and read_light else None
    if light is None:
        return locator, None
    if config.method == "profile":
        # The mean profile of spheres lit alike: measured again on the first frame divided by the light.
        locator = make_locator(config, (first / light).astype(np.float32))
    notes.append(
        Note(
            "light",
            f"illumination {light.min():.3f}–{light.max():.3f} of its mean, fitted to the spheres of frame {start}; "
            "frames are divided by it (--set flat_field=false to keep them)",
        )
    )
    return FlatFielded(locator, light), light


def _plate_map(reader: MovieReader, locator: Locator) -> tuple[np.ndarray | None, int]:
    """The plate's relative brightness from up to :data:`PLATE_FRAMES` frames spread over the selection
    (:func:`pipeline.detect.background.estimate_plate`), on frames divided by the illumination first if ``locator``
    does, and the number of frames used. The sampled frames are read once and held as read (the estimate looks at
    them up to three times). A movie that breaks stops the sampling there (detection reports the break)."""
    start, frames = reader.selection.start, len(reader)
    step = max(1, frames // PLATE_FRAMES)
    prepare, inner = (locator.flat, locator.locator) if isinstance(locator, FlatFielded) else (np.asarray, locator)
    stop = min(start + step * PLATE_FRAMES, start + frames)
    kept = []
    try:
        for index, frame in reader.read(start, stop):
            if (index - start) % step == 0:
                kept.append(frame)
    except MovieBroken:
        pass
    return estimate_plate(lambda: (prepare(frame) for frame in kept), inner), len(kept)


def _detections_chunk(indices: list[np.ndarray], found: list[np.ndarray]) -> pd.DataFrame:
    """One chunk of the detections table from per-frame index and row arrays."""
    rows = np.concatenate(found) if found else np.zeros((0, len(COLUMNS)))
    chunk = pd.DataFrame(rows, columns=list(COLUMNS))
    chunk.insert(0, "frame", np.concatenate(indices) if indices else np.zeros(0, dtype=np.int64))
    return chunk
