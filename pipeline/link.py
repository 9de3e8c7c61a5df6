"""Linking detections into trajectories: a frame-to-frame tracker built on numpy and scipy alone.

Each new frame is linked to the tracks still active by one globally optimal assignment over the sparse graph of
candidate pairs (a KD-tree gives every track the detections within the search range of its predicted position). The
assignment minimises the summed squared displacement per frame, with a cost for leaving a track unlinked (it may be
re-joined by a later frame, up to ``memory`` frames later) and for starting a new track. That problem is solved
exactly with scipy's sparse LAPJV (:func:`scipy.sparse.csgraph.min_weight_full_bipartite_matching`) on the augmented
cost matrix of Jaqaman et al., Nat. Methods 5, 695 (2008): there is no limit on the size of a subnetwork of competing
candidates, so a search range at which trackpy raises ``SubnetOversizeException`` still links, in time that grows
with the number of candidate pairs.

The tracker holds only the active tracks (those seen within the last ``memory + 1`` frames), so its memory does not
grow with the length of the movie. :class:`Linking` streams a movie's detections through it in chunks, and
:func:`link_detections` links a detections table in one call; ``grainpipe link`` and a sweep worker use the same.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pandas as pd
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

from pipeline.config import bounded, build, merge, stage_settings, to_mapping
from pipeline.errors import InputError

ROWS_PER_CHUNK = 1 << 16
"""Tracks are handed on in chunks of at least this many rows (and one frame's at most more)."""
TRACK_COLUMNS = ("frame", "particle", "x", "y")
CANDIDATES_PER_TRACK = 3
"""Nearest detections asked of the KD-tree per track; a track with this many in range gets all of them instead."""


@dataclass(frozen=True)
class LinkConfig:
    """How detections are linked (defaults in ``configs/link.toml``). The search range in px follows from D and fps
    unless it is given, and is at most :data:`SPACING_SHARE` of the first frame's spacing.

    Attributes
    ----------
    max_speed_diameters_per_s
        The fastest a sphere is expected to move, in diameters per second. The search range is this speed times D over
        fps: 420 D/s gives 0.5 D per frame at 840 Hz, five times the paper's typical 0.1 D per frame.
    search_range_px
        Largest distance in px between a track's predicted position and a detection it may link to; 0 means derive it.
    memory
        Frames a track may go undetected and still be re-joined (0: a gap ends the track).
    predict
        Predict each track's next position from its last velocity, scaled by the velocity persistence measured on the
        movie itself (see :class:`Tracker`); off, the prediction is the last position.
    """

    max_speed_diameters_per_s: float = bounded(gt=0)
    search_range_px: float = bounded(ge=0)
    memory: int = bounded(ge=0, le=1000)
    predict: bool

    def search_range(self, diameter_px: float | None, fps: float | None, spacing_px: float | None = None) -> float:
        """The search range in px: ``search_range_px`` if set, else ``max_speed × D / fps``, and at most
        :data:`SPACING_SHARE` of ``spacing_px`` where it is known (:func:`first_spacing`).

        Raises
        ------
        ValueError
            If neither the range nor both D and fps are known.
        """
        if self.search_range_px > 0:
            return self.search_range_px
        if not diameter_px or not fps:
            raise ValueError("the search range needs D in px and the fps")
        speed_limit = self.max_speed_diameters_per_s * float(diameter_px) / float(fps)
        if spacing_px is not None and np.isfinite(spacing_px) and spacing_px > 0:
            return min(speed_limit, SPACING_SHARE * float(spacing_px))
        return speed_limit


SPACING_SHARE = 0.5
"""A derived search range is at most this share of the median distance between nearest neighbours in the first
frame: a sphere's own next position and its neighbour's are told apart only nearer than half the spacing. In a
layer of spheres at 840 Hz the speed limit (0.5 D a frame) is the smaller; a slow camera on colloids (24 frames/s:
17.5 D a frame) meets this bound instead."""


def first_spacing(frames: Iterable[tuple[int, Mapping[str, np.ndarray]]]) -> tuple[float | None, Iterator]:
    """The median distance (px) between nearest neighbours among the finite positions of the first frame of
    ``frames`` (None with fewer than two), and the frames again, the first one included."""
    iterator = iter(frames)
    try:
        first = next(iterator)
    except StopIteration:
        return None, iter(())
    positions = np.column_stack([first[1]["x"], first[1]["y"]])
    positions = positions[np.all(np.isfinite(positions), axis=1)]
    if len(positions) < 2:
        return None, itertools.chain([first], iterator)
    distance = cKDTree(positions).query(positions, k=2)[0][:, 1]
    return float(np.median(distance)), itertools.chain([first], iterator)


@dataclass
class Tracker:
    """Links one frame at a time; :meth:`link` returns the particle id of every detection of the frame.

    ``search_range`` is a speed limit in px per frame: a track last seen g frames ago may link to a detection within
    g × ``search_range`` of its predicted position (see :func:`assign` for the costs).

    The prediction is the best linear one from the track's last velocity v (px per frame): the next displacement is
    β v, with β = <v_t · v_{t+1}> / <|v_t|²> the lag-one velocity autocorrelation measured on the links made so far
    (clipped to [0, 1]; 0 until 20 pairs are known). Ballistic motion gives β ≈ 1; a layer where collisions and kicks
    decorrelate the velocity within a frame gives β ≈ 0, and the last position is the prediction. Over a gap of g
    frames the predicted displacement is (β + β² + … + β^g) v.

    Ids are given in order of first appearance (and, within a frame, in the order of the detections), so the same
    input always gives the same ids.

    Examples
    --------
    >>> tracker = Tracker(search_range=5.0, memory=1)
    >>> tracker.link(0, np.array([[0.0, 0.0], [10.0, 0.0]])).tolist()
    [0, 1]
    >>> tracker.link(1, np.array([[11.0, 0.5], [1.0, 0.2]])).tolist()
    [1, 0]
    >>> tracker.link(3, np.array([[3.0, 0.6]])).tolist()  # id 0 was missed in frame 2 and is re-joined
    [0]
    """

    search_range: float
    memory: int = 2
    predict: bool = True
    _ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    _position: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    _has_velocity: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)
    _last_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    _correlation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0], repr=False)
    _next_id: int = 0
    _frame: int | None = None

    MIN_PAIRS_FOR_BETA = 20

    def __post_init__(self) -> None:
        if not np.isfinite(self.search_range) or self.search_range <= 0:
            raise ValueError(f"search range must be a positive number of px, not {self.search_range}")
        if self.memory < 0:
            raise ValueError(f"memory must be ≥ 0 frames, not {self.memory}")

    @property
    def started(self) -> int:
        """Number of tracks started so far; the ids given out are 0 … started − 1."""
        return self._next_id

    @property
    def active(self) -> int:
        """Number of tracks that a later frame may still extend."""
        return len(self._ids)

    @property
    def beta(self) -> float:
        """The velocity persistence β used by the predictor (see the class docstring)."""
        product, square, pairs = self._correlation
        if not self.predict or pairs < self.MIN_PAIRS_FOR_BETA or square <= 0:
            return 0.0
        return float(np.clip(product / square, 0.0, 1.0))

    def link(self, frame: int, positions: np.ndarray) -> np.ndarray:
        """Link the detections of ``frame`` (an (n, 2) array of x, y in px) and return their particle ids.

        Frames must come in increasing order; a frame that is skipped counts as one in which nothing was detected.

        Raises
        ------
        ValueError
            If the frames are not increasing or a position is NaN or infinite.
        """
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        if self._frame is not None and frame <= self._frame:
            raise ValueError(f"frame {frame} comes after frame {self._frame}; frames must increase")
        if not np.isfinite(positions).all():
            raise ValueError(f"frame {frame} has a NaN or infinite position")
        self._frame = frame
        alive = frame - self._last_frame <= self.memory + 1
        if not alive.all():
            self._ids, self._position, self._velocity = self._ids[alive], self._position[alive], self._velocity[alive]
            self._has_velocity, self._last_frame = self._has_velocity[alive], self._last_frame[alive]

        elapsed = frame - self._last_frame
        beta = self.beta
        reach = elapsed.astype(np.float64) if beta >= 1.0 else beta * (1.0 - beta**elapsed) / (1.0 - beta)
        predicted = self._position + self._velocity * reach[:, None]
        track_of = assign(predicted, positions, self.search_range, elapsed)

        ids = np.empty(len(positions), dtype=np.int64)
        linked = track_of >= 0
        tracks = track_of[linked]
        ids[linked] = self._ids[tracks]
        velocity = (positions[linked] - self._position[tracks]) / elapsed[tracks, None]
        steady = self._has_velocity[tracks] & (elapsed[tracks] == 1)
        self._correlation[0] += float(np.sum(self._velocity[tracks][steady] * velocity[steady]))
        self._correlation[1] += float(np.sum(self._velocity[tracks][steady] ** 2))
        self._correlation[2] += int(steady.sum())
        self._velocity[tracks] = velocity
        self._has_velocity[tracks] = True
        self._position[tracks] = positions[linked]
        self._last_frame[tracks] = frame

        born = np.flatnonzero(~linked)
        if not len(born):
            return ids
        ids[born] = self._next_id + np.arange(len(born))
        self._next_id += len(born)
        self._ids = np.concatenate([self._ids, ids[born]])
        self._position = np.concatenate([self._position, positions[born]])
        self._velocity = np.concatenate([self._velocity, np.zeros((len(born), 2))])
        self._has_velocity = np.concatenate([self._has_velocity, np.zeros(len(born), bool)])
        self._last_frame = np.concatenate([self._last_frame, np.full(len(born), frame, dtype=np.int64)])
        return ids


def assign(
    predicted: np.ndarray, detected: np.ndarray, search_range: float, elapsed: np.ndarray | None = None
) -> np.ndarray:
    """The optimal links between predicted track positions and detections, both (n, 2) arrays in px.

    A track whose last detection was g = ``elapsed`` frames ago (default 1) may link to a detection at a distance
    d < g R from its prediction (R = ``search_range``), at the cost (d / g)², the squared mean speed over the gap, plus
    R² / 4 if g > 1 (the cost of a displacement of R / 2), so that a track seen in the last frame wins over a stale one
    unless its own displacement is much the larger. The links minimise the summed cost, where every track or
    detection left unlinked costs R² / 2: a track seen in the last frame can link to a detection exactly when d < R,
    a stale one when d < g R √3 / 2.

    Returns
    -------
    numpy.ndarray
        For every detection, the index of the track it links to, or -1.

    Notes
    -----
    The augmented matrix of Jaqaman et al. (2008) has the links in its upper-left block, "track unlinked" and
    "detection unlinked" on two diagonal blocks, and the transposed link pattern in the lower right, so that a full
    matching always exists. All weights are shifted by one, which changes no optimum (every full matching has the same
    number of edges) and keeps zero costs from being read as missing edges.
    """
    tracks, detections = len(predicted), len(detected)
    track_of = np.full(detections, -1, dtype=np.int64)
    if tracks == 0 or detections == 0:
        return track_of
    elapsed = np.ones(tracks, dtype=np.int64) if elapsed is None else np.asarray(elapsed)
    # sliding-midpoint splits without shrinking nodes build faster than median splits, and query as fast here
    tree = cKDTree(detected, balanced_tree=False, compact_nodes=False)
    nearest = min(CANDIDATES_PER_TRACK, detections)
    rows, cols, costs = [], [], []
    for gap in np.unique(elapsed):
        members = np.flatnonzero(elapsed == gap)
        radius = search_range * gap
        missed = search_range**2 / 4.0 if gap > 1 else 0.0
        distance, index = tree.query(predicted[members], k=nearest, distance_upper_bound=radius)
        distance, index = distance.reshape(len(members), nearest), index.reshape(len(members), nearest)
        # a track with all of its k nearest in range may have more: ask the tree for all of them
        crowded = np.isfinite(distance[:, -1])
        near = np.isfinite(distance) & ~crowded[:, None]
        rows.append(members[np.nonzero(near)[0]])
        cols.append(index[near])
        costs.append((distance[near] / gap) ** 2 + missed)
        if crowded.any():
            found = tree.query_ball_point(predicted[members[crowded]], r=radius)
            found_rows = np.repeat(members[crowded], [len(hits) for hits in found])
            found_cols = np.concatenate([np.asarray(hits, dtype=np.int64) for hits in found])
            found_distance = np.hypot(*(detected[found_cols] - predicted[found_rows]).T)
            within = found_distance < radius
            rows.append(found_rows[within])
            cols.append(found_cols[within])
            costs.append((found_distance[within] / gap) ** 2 + missed)
    rows, cols, costs = np.concatenate(rows), np.concatenate(cols), np.concatenate(costs)
    if not len(rows):
        return track_of
    unlinked = search_range**2 / 2.0
    graph = csr_matrix(
        (
            np.concatenate([costs, np.full(tracks, unlinked), np.full(detections, unlinked), np.zeros(len(rows))])
            + 1.0,
            (
                np.concatenate([rows, np.arange(tracks), tracks + np.arange(detections), tracks + cols]),
                np.concatenate([cols, detections + np.arange(tracks), np.arange(detections), detections + rows]),
            ),
        ),
        shape=(tracks + detections, tracks + detections),
    )
    row_index, col_index = min_weight_full_bipartite_matching(graph)
    link = (row_index < tracks) & (col_index < detections)
    track_of[col_index[link]] = row_index[link]
    return track_of


Frames = Iterable[tuple[int, Mapping[str, np.ndarray]]]
"""Detections frame by frame, in increasing frame order: ``(frame, {"x": …, "y": …})`` (px), as
:meth:`pipeline.store.RunFile.frames` streams them from a run file and :func:`frames_of` from a table."""


def frames_of(table: pd.DataFrame, source: str | os.PathLike[str] = "the table") -> Iterator[tuple[int, dict]]:
    """The detections of a table with columns ``frame, x, y`` (px), frame by frame in increasing order (the table
    is checked at once, before any frame is asked for).

    Raises
    ------
    InputError
        If a column is missing or ``frame`` holds anything but whole numbers, naming ``source``.
    """
    missing = [column for column in ("frame", "x", "y") if column not in table]
    if missing:
        raise InputError(source, f"has no column {', '.join(missing)} (a table of detections needs frame, x, y)")
    if not np.issubdtype(table.frame.dtype, np.number) or not np.all(np.mod(table.frame.dropna(), 1) == 0):
        raise InputError(source, "column frame must hold whole numbers")
    if table.frame.isna().any():
        raise InputError(source, f"column frame is empty in row {int(np.flatnonzero(table.frame.isna())[0])}")
    table = table.sort_values("frame", kind="stable")
    return (
        (int(frame), {"x": part.x.to_numpy(float), "y": part.y.to_numpy(float)})
        for frame, part in table.groupby("frame", sort=True)
    )


@dataclass
class Linking:
    """A movie's linking as it streams: the tracker, how long each track is so far, and what was linked.

    ``source`` names the detections in errors.
    """

    tracker: Tracker
    config: LinkConfig
    source: str
    lengths: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    rows: int = 0
    frames: int = 0

    @property
    def attrs(self) -> dict[str, Any]:
        """What the run file records of the linking."""
        return {"search_range_px": self.tracker.search_range, "memory": self.tracker.memory}

    @property
    def tracks(self) -> int:
        """Tracks that hold at least one detection."""
        return int(np.count_nonzero(self.lengths))

    def chunks(
        self,
        frames: Frames,
        rows_per_chunk: int | None = None,
        progress: Callable[[Iterable, int | None], Iterable] | None = None,
    ) -> Iterator[pd.DataFrame]:
        """The tracks table (``frame, particle, x, y``) in chunks of about ``rows_per_chunk`` rows; the last may be
        empty. ``progress`` wraps the frames (a progress bar).

        Raises
        ------
        InputError
            At a NaN or infinite position, naming the frame and the row.
        """
        rows_per_chunk = rows_per_chunk or ROWS_PER_CHUNK
        pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        held = 0
        for frame, columns in progress(frames, None) if progress else frames:
            positions = np.column_stack([columns["x"], columns["y"]])
            if not np.isfinite(positions).all():
                row = int(np.flatnonzero(~np.isfinite(positions).all(axis=1))[0])
                raise InputError(self.source, f"frame {frame}: position {row} of the frame is NaN or infinite")
            ids = self.tracker.link(frame, positions)
            if self.tracker.started > len(self.lengths):  # grow geometrically: one resize per doubling
                grown = max(self.tracker.started, 2 * len(self.lengths))
                self.lengths = np.concatenate([self.lengths, np.zeros(grown - len(self.lengths), np.int64)])
            np.add.at(self.lengths, ids, 1)
            pending.append((np.full(len(ids), frame, np.int64), ids, positions))
            held += len(ids)
            self.rows += len(ids)
            self.frames += 1
            if held >= rows_per_chunk:
                yield _tracks_chunk(pending)
                pending, held = [], 0
        yield _tracks_chunk(pending)

    def lengths_of(self, chunk: pd.DataFrame) -> np.ndarray:
        """Each row's track length in frames, once every frame is linked (the ``length`` column of the tracks)."""
        return self.lengths[chunk.particle.to_numpy()]


def _tracks_chunk(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> pd.DataFrame:
    """The tracks table (``frame, particle, x, y``) of frames' (frames, ids, positions), one DataFrame at once."""
    parts = [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))), *parts]
    positions = np.concatenate([part[2] for part in parts])
    return pd.DataFrame(
        {
            "frame": np.concatenate([part[0] for part in parts]),
            "particle": np.concatenate([part[1] for part in parts]).astype(np.int64),
            "x": positions[:, 0],
            "y": positions[:, 1],
        }
    )


def plan_linking(
    settings: Mapping[str, Any],
    diameter_px: float | None,
    fps: float | None,
    source: str | os.PathLike[str],
    spacing_px: float | None = None,
) -> Linking:
    """A :class:`Linking` for the configuration ``settings`` (a mapping of :class:`LinkConfig`'s keys), its search
    range from them or from D (px), the fps and the first frame's spacing (:meth:`LinkConfig.search_range`).

    Raises
    ------
    InputError
        If the configuration is not valid, or the search range is neither given nor follows from D and the fps.
    """
    config = build(LinkConfig, settings, source="link.toml")
    try:
        search_range = config.search_range(diameter_px, fps, spacing_px)
    except ValueError as error:
        raise InputError(source, f"{error}: give --search-range PX, or --diameter-px and --fps") from None
    return Linking(
        Tracker(search_range=search_range, memory=config.memory, predict=config.predict), config, str(source)
    )


@dataclass(frozen=True)
class Tracks:
    """What :func:`link_detections` linked.

    Attributes
    ----------
    table
        ``frame, particle, x, y`` (px) and each track's ``length`` in frames.
    config
        The linking parameters as used.
    attrs
        What a run file records of them (the search range in px, the memory).
    """

    table: pd.DataFrame
    config: LinkConfig
    attrs: Mapping[str, Any]
    stage: ClassVar[str] = "tracks"

    def tables(self) -> dict[str, pd.DataFrame]:
        """The run file's tables of this stage, by name (:func:`pipeline.store.save`)."""
        return {"tracks": self.table}

    def images(self) -> dict[str, np.ndarray]:
        """The run file's images of this stage: none (:func:`pipeline.store.save`)."""
        return {}

    @property
    def search_range_px(self) -> float:
        return float(self.attrs["search_range_px"])


def link_detections(
    detections: Any,
    config: LinkConfig | Mapping[str, Any] | None = None,
    *,
    diameter_px: float | None = None,
    fps: float | None = None,
    **settings: Any,
) -> Tracks:
    """Link a movie's detections into trajectories, as ``grainpipe link`` does.

    Parameters
    ----------
    detections
        A table with columns ``frame, x, y`` (px), or what :func:`pipeline.detect.detect_movie` returns (its D and
        fps are then used).
    config
        Linking parameters: a :class:`LinkConfig`, or a mapping of some of its keys over the defaults of
        ``configs/link.toml``.
    diameter_px, fps
        D in px and the frame rate, from which the search range follows unless it is given.
    **settings
        Single keys of the configuration, e.g. ``search_range_px=5.0`` or ``memory=0``.

    Examples
    --------
    >>> table = pd.DataFrame({"frame": [0, 0, 1, 1], "x": [0.0, 10.0, 10.5, 0.4], "y": [0.0, 0.0, 0.2, 0.1]})
    >>> link_detections(table, search_range_px=3.0).table.particle.tolist()
    [0, 1, 1, 0]
    """
    table = getattr(detections, "table", detections)
    known = getattr(detections, "attrs", {})
    data = to_mapping(config) if isinstance(config, LinkConfig) else merge(stage_settings("link"), config or {})
    data.update(settings)
    diameter_px, fps = diameter_px or known.get("diameter_px"), fps or known.get("fps")
    spacing, frames = first_spacing(frames_of(table, "the detections"))
    linking = plan_linking(data, diameter_px, fps, "the detections", spacing)
    tracks = pd.concat(list(linking.chunks(frames)), ignore_index=True)
    tracks["length"] = linking.lengths_of(tracks)
    attrs = {**linking.attrs, **({"diameter_px": float(diameter_px)} if diameter_px else {})}
    attrs.update({"fps": float(fps)} if fps else {})
    return Tracks(tracks, linking.config, attrs)
