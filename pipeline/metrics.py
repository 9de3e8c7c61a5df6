"""The structure measures of Reis, Ingale & Shattuck, PRL 96, 258001 (2006), per frame and per movie.

The same functions run on ground truth and on tracked positions; they meet only at the table ``frame, particle, x, y``
(px). Lengths are converted to units of the sphere diameter D at the start. The camera window is open, not periodic:

* **Voronoi cells** (scipy/Qhull) per frame. A cell is *kept* only if no sphere outside the window could change it:
  every vertex of the cell is closer to its own site than to the window's edge (the empty-circle rule — a site
  outside the window would have to lie inside one of those circles to cut the cell). The common rule "all vertices
  inside the window" keeps cells near the edge that a sphere just outside would change.
* **Shape factor** ζ = C² / (4π S) of each kept cell (perimeter C, area S, in coordinates centred on the site), and
  classes A (ζ < ``class_a_below``), B, C (ζ ≥ ``class_c_from``).
* **Bond order** ψ6: local ψ6_i = (1/N_i) Σ_j exp(6iθ_ij) over the Voronoi neighbours j of a kept cell, and the
  paper's global |(1/M) Σ_i ψ6_i| over the M kept cells of the frame.
* **g(r)** with the translation edge correction of a rectangular a × b window, w_ij = ab / ((a − |Δx|)(b − |Δy|))
  (Ohser & Stoyan; see Illian et al., *Statistical Analysis and Modelling of Spatial Point Patterns*, 2008, §4.3),
  and the contact value g(D) from a straight-line fit of g over [D, D + δ] extrapolated to D. Pairs closer than D
  (overlap in projection) are kept in the low bins.
* The window analysed is the frame shrunk by ``edge_margin_diameters`` (D/2): spheres cut by the frame's edge, which
  detectors find unreliably, are left out of every measure, for truth and tracks alike.
* **Lindemann ratio** γ_m = sqrt(<(r − <r>)²>) / L from tracks, L the mean Voronoi bond length, over track segments
  that stay in the window for ``min_track_frames`` frames; and the cage-relative Lindemann
  parameter of Zahn & Maret, PRL 85, 3656 (2000), γ_L(t) = <(Δu_i(t) − Δu_j(t))²> / (2 L²) over Voronoi neighbours
  i, j at lag t = ``cage_lag_frames``, which stays finite in a 2D crystal where γ_m grows with the observation time.

Per-movie uncertainties of per-frame measures use the integrated autocorrelation time of their series
(:func:`correlated_error`), which accounts for the correlation of consecutive frames.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any, ClassVar

import numba
import numpy as np
import pandas as pd
from scipy.spatial import Delaunay, QhullError, cKDTree

from pipeline.config import bounded, build, stage_settings

DEGENERATE_RIDGE = 1e-7
"""Voronoi ridges shorter than this (in D) join sites that only touch at a vertex (four cocircular sites)."""


@dataclass(frozen=True)
class MetricsConfig:
    """Parameters of the measures (defaults in ``configs/metrics.toml``); lengths in units of D."""

    class_a_below: float = bounded(gt=1)
    class_c_from: float = bounded(gt=1)
    gofr_max_diameters: float = bounded(gt=1, le=50)
    gofr_bin_diameters: float = bounded(gt=0, le=0.5)
    contact_fit_diameters: float = bounded(gt=0, le=1)
    zeta_bin: float = bounded(gt=0, le=0.1)
    zeta_max: float = bounded(gt=1.1, le=10)
    edge_margin_diameters: float = bounded(ge=0, le=2)
    duplicate_diameters: float = bounded(ge=0, le=0.1)
    min_track_frames: int = bounded(ge=2)
    max_gap_frames: int = bounded(ge=1)
    cage_lag_frames: int = bounded(ge=1)

    def problems(self):
        if self.class_c_from <= self.class_a_below:
            yield "class_c_from", f"must exceed class_a_below ({self.class_a_below})"
        if self.zeta_max <= self.class_c_from:
            yield "zeta_max", f"must exceed class_c_from ({self.class_c_from}) so that P(ζ) shows every class"


@dataclass(frozen=True)
class Window:
    """The open observation window in px: [x0, x1] × [y0, y1]."""

    x0: float
    y0: float
    x1: float
    y1: float

    @classmethod
    def of_frame(cls, width: float, height: float) -> Window:
        """The window imaged by a frame of ``width`` × ``height`` pixels (pixel centres at integers)."""
        return cls(-0.5, -0.5, width - 0.5, height - 0.5)

    @property
    def size(self) -> tuple[float, float]:
        return self.x1 - self.x0, self.y1 - self.y0


@dataclass(frozen=True)
class Cells:
    """The Voronoi analysis of one frame; arrays are per input point unless said otherwise.

    ``kept`` marks the cells that no sphere outside the window could change; ``zeta``, ``psi6`` (complex local ψ6)
    and ``neighbours`` (count) are defined for kept cells (NaN / 0 elsewhere). ``bonds`` holds the lengths (D) of the
    Voronoi bonds of kept cells, ``pairs`` the (i, j) index pairs of those bonds. ``masked`` says why a frame has no
    cells at all (too few points, all collinear), or is empty; ``duplicates`` counts points merged into another.
    """

    kept: np.ndarray
    zeta: np.ndarray
    psi6: np.ndarray
    neighbours: np.ndarray
    bonds: np.ndarray
    pairs: np.ndarray
    duplicates: int
    masked: str


def voronoi_cells(points: np.ndarray, window: np.ndarray, duplicate_distance: float = 1e-6) -> Cells:
    """Voronoi cells, shape factors and local ψ6 of one frame.

    Parameters
    ----------
    points
        (n, 2) positions in units of D, relative to any origin.
    window
        (x0, y0, x1, y1) of the open window, in the same units and origin.
    duplicate_distance
        Points closer than this to an earlier point are merged into it (their cells are not kept).

    Examples
    --------
    A triangular lattice: every kept cell is a regular hexagon, ζ = 6 tan(π/6)/π, with |ψ6| = 1.

    >>> rows, cols = np.mgrid[0:12, 0:12]
    >>> lattice = np.column_stack([cols.ravel() + 0.5 * (rows.ravel() % 2), rows.ravel() * np.sqrt(3) / 2])
    >>> cells = voronoi_cells(lattice, np.array([-0.5, -0.5, 12.0, 10.0]))
    >>> bool(np.allclose(cells.zeta[cells.kept], 6 * np.tan(np.pi / 6) / np.pi))
    True
    >>> round(float(abs(cells.psi6[cells.kept].mean())), 12), set(cells.neighbours[cells.kept].tolist())
    (1.0, {6})
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    count = len(points)
    empty = Cells(
        kept=np.zeros(count, bool),
        zeta=np.full(count, np.nan),
        psi6=np.full(count, np.nan + 0j),
        neighbours=np.zeros(count, np.int64),
        bonds=np.zeros(0),
        pairs=np.zeros((0, 2), np.int64),
        duplicates=0,
        masked="",
    )
    if count == 0:
        return _masked(empty, "no points")
    first = _first_of_duplicates(points, duplicate_distance)
    unique = np.flatnonzero(first == np.arange(count))
    duplicates = count - len(unique)
    sites = points[unique]
    if len(sites) < 3:
        return _masked(empty, "fewer than 3 distinct points", duplicates)
    centred = sites - sites.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[-1] <= 1e-9 * max(singular[0], 1e-300):
        return _masked(empty, "all points on one line", duplicates)
    try:
        triangulation = Delaunay(sites)
    except QhullError:
        return _masked(empty, "Qhull could not tessellate the points", duplicates)

    on_hull = np.zeros(len(sites), bool)
    on_hull[triangulation.convex_hull.ravel()] = True  # an unbounded cell
    kept_site, zeta, psi6, neighbours, bond_pairs, bond_lengths = _dual_cells(
        sites,
        triangulation.simplices.astype(np.int64),
        triangulation.neighbors.astype(np.int64),
        on_hull,
        np.asarray(window, dtype=np.float64),
        DEGENERATE_RIDGE,
    )
    result = Cells(
        kept=np.zeros(count, bool),
        zeta=np.full(count, np.nan),
        psi6=np.full(count, np.nan + 0j),
        neighbours=np.zeros(count, np.int64),
        bonds=bond_lengths,
        pairs=unique[bond_pairs],
        duplicates=duplicates,
        masked="",
    )
    result.kept[unique] = kept_site
    result.zeta[unique] = zeta
    result.psi6[unique] = psi6
    result.neighbours[unique] = neighbours
    return result


def _masked(empty: Cells, reason: str, duplicates: int = 0) -> Cells:
    return Cells(**{**empty.__dict__, "masked": reason, "duplicates": duplicates})


def _first_of_duplicates(points: np.ndarray, distance: float) -> np.ndarray:
    """For each point, the index of the first point within ``distance`` of it (itself if none is earlier)."""
    first = np.arange(len(points))
    if distance <= 0 or len(points) < 2:
        return first
    pairs = cKDTree(points).query_pairs(distance, output_type="ndarray")
    if len(pairs):
        for low, high in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]:
            first[high] = min(first[high], first[low])
    return first


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _dual_cells(sites, triangles, across, on_hull, window, degenerate):  # pragma: no cover
    """Voronoi cells from their dual Delaunay triangulation: kept flags, ζ, local ψ6, neighbour counts, and the bonds
    (index pairs and lengths) of kept cells.

    A cell's vertices are the circumcentres of the triangles around its site, and the ridge between two neighbours
    joins the circumcentres of the two triangles that share their edge (a ridge shorter than ``degenerate`` joins
    four cocircular sites and makes no bond). A cell is kept if its site is not on the convex hull and each vertex is
    closer to the site than to the window's edge. ζ uses the vertices ordered by angle about the site, in coordinates
    centred on it. e^{6iθ} is the same for a bond seen from either end.
    """
    n, m = sites.shape[0], triangles.shape[0]
    centres = np.empty((m, 2))
    for t in range(m):
        px, py = sites[triangles[t, 0], 0], sites[triangles[t, 0], 1]
        ax, ay = sites[triangles[t, 1], 0] - px, sites[triangles[t, 1], 1] - py
        bx, by = sites[triangles[t, 2], 0] - px, sites[triangles[t, 2], 1] - py
        aa, bb = ax * ax + ay * ay, bx * bx + by * by
        twice = 2.0 * (ax * by - ay * bx)
        centres[t, 0] = px + (by * aa - ay * bb) / twice
        centres[t, 1] = py + (ax * bb - bx * aa) / twice
    kept = ~on_hull
    count = np.zeros(n, np.int64)
    for t in range(m):
        cx, cy = centres[t, 0], centres[t, 1]
        edge = min(cx - window[0], window[2] - cx, cy - window[1], window[3] - cy)
        for k in range(3):
            site = triangles[t, k]
            count[site] += 1
            if not (math.hypot(cx - sites[site, 0], cy - sites[site, 1]) < edge):
                kept[site] = False
    start = np.zeros(n + 1, np.int64)
    # Element by element: for an array assigned to a slice, numba compiles an error message, about 3 s
    # for each set of compiler flags among the kernels.
    for site in range(n):
        start[site + 1] = start[site] + count[site]
    fill = start[:-1].copy()
    around = np.empty(3 * m, np.int64)
    for t in range(m):
        for k in range(3):
            site = triangles[t, k]
            around[fill[site]] = t
            fill[site] += 1
    zeta = np.full(n, np.nan)
    for site in range(n):
        if not kept[site] or count[site] < 3:
            kept[site] = False
            continue
        members = around[start[site] : start[site + 1]]
        dx = centres[members, 0] - sites[site, 0]
        dy = centres[members, 1] - sites[site, 1]
        order = np.argsort(np.arctan2(dy, dx))
        area, perimeter = 0.0, 0.0
        size = order.shape[0]
        for k in range(size):
            i, j = order[k], order[(k + 1) % size]
            area += dx[i] * dy[j] - dx[j] * dy[i]
            perimeter += math.hypot(dx[j] - dx[i], dy[j] - dy[i])
        if area != 0.0:
            zeta[site] = perimeter * perimeter / (4.0 * math.pi * 0.5 * abs(area))
        else:
            kept[site] = False
    total = np.zeros(n, np.complex128)
    neighbours = np.zeros(n, np.int64)
    pairs = np.empty((3 * m, 2), np.int64)
    lengths = np.empty(3 * m)
    bonds = 0
    for t in range(m):
        for k in range(3):
            other = across[t, k]
            if other >= 0 and other < t:
                continue  # an inner edge is met from both of its triangles: take it once
            a, b = triangles[t, (k + 1) % 3], triangles[t, (k + 2) % 3]
            if (
                other >= 0
                and math.hypot(centres[t, 0] - centres[other, 0], centres[t, 1] - centres[other, 1]) <= degenerate
            ):
                continue
            if not (kept[a] or kept[b]):
                continue
            dx, dy = sites[b, 0] - sites[a, 0], sites[b, 1] - sites[a, 1]
            phase = np.exp(6j * math.atan2(dy, dx))
            if kept[a]:
                total[a] += phase
                neighbours[a] += 1
            if kept[b]:
                total[b] += phase
                neighbours[b] += 1
            pairs[bonds, 0], pairs[bonds, 1] = a, b
            lengths[bonds] = math.hypot(dx, dy)
            bonds += 1
    psi6 = np.full(n, np.nan + 0j)
    for site in range(n):
        if kept[site] and neighbours[site] > 0:
            psi6[site] = total[site] / neighbours[site]
    return kept, zeta, psi6, neighbours, pairs[:bonds].copy(), lengths[:bonds].copy()


def classify(zeta: np.ndarray, class_a_below: float, class_c_from: float) -> np.ndarray:
    """Class of each shape factor: 0 (A, ζ < ``class_a_below``), 1 (B), 2 (C, ζ ≥ ``class_c_from``); -1 if NaN."""
    classes = np.where(zeta < class_a_below, 0, np.where(zeta < class_c_from, 1, 2))
    return np.where(np.isnan(zeta), -1, classes)


@numba.njit(cache=True, nogil=True)
def _pair_histogram(x, y, r_max, bin_width, bins, width, height, corrected):  # pragma: no cover
    """Edge-weighted counts of unordered pairs per distance bin; x must be sorted."""
    counts = np.zeros(bins)
    n = x.shape[0]
    limit = r_max * r_max
    for a in range(n):
        for b in range(a + 1, n):
            dx = x[b] - x[a]
            if dx >= r_max:
                break
            dy = y[b] - y[a]
            squared = dx * dx + dy * dy
            if squared >= limit:
                continue
            k = int(math.sqrt(squared) / bin_width)
            if k >= bins:
                continue
            if corrected:
                counts[k] += width * height / ((width - abs(dx)) * (height - abs(dy)))
            else:
                counts[k] += 1.0
    return counts


def pair_correlation(
    points: np.ndarray, window: np.ndarray, r_max: float, bin_width: float, corrected: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """g(r) of one frame in an open rectangular window, with the translation edge correction.

    ĝ(r_k) = A / (N (N − 1)) · 2 Σ_{i<j} w_ij 1[r_ij ∈ bin k] / (π (r_{k+1}² − r_k²)), with A the window's area and
    w_ij = ab / ((a − |Δx|)(b − |Δy|)) (1 without ``corrected``). Unbiased for a Poisson process at every r < min(a, b).

    Returns
    -------
    (edges, g)
        Bin edges from 0 to ``r_max`` (same units as the points) and g per bin (NaN with fewer than two points).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    bins = round(r_max / bin_width)
    edges = np.arange(bins + 1) * bin_width
    width, height = float(window[2] - window[0]), float(window[3] - window[1])
    if len(points) < 2:
        return edges, np.full(bins, np.nan)
    order = np.argsort(points[:, 0], kind="stable")
    counts = _pair_histogram(
        np.ascontiguousarray(points[order, 0]),
        np.ascontiguousarray(points[order, 1]),
        bins * bin_width,
        bin_width,
        bins,
        width,
        height,
        corrected,
    )
    shell = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    count = len(points)
    return edges, width * height * 2.0 * counts / (count * (count - 1) * shell)


def contact_weights(edges: np.ndarray, fit_width: float) -> np.ndarray:
    """Weights c with g(D) = c · g: the intercept at r = 1 (contact, r in D) of the straight-line least-squares fit of
    g over the bins centred in [1, 1 + δ]. The fit is linear in g, so the g(D) of an average of g(r) curves is the
    average of their g(D).

    Raises
    ------
    ValueError
        If fewer than two bins lie in the fit range.
    """
    centres = 0.5 * (edges[1:] + edges[:-1])
    use = (centres >= 1.0) & (centres <= 1.0 + fit_width)
    if use.sum() < 2:
        raise ValueError(f"the contact fit over [D, D + {fit_width:g} D] needs at least two bins of g(r)")
    design = np.column_stack([np.ones(use.sum()), centres[use] - 1.0])
    weights = np.zeros(len(centres))
    weights[use] = np.linalg.pinv(design)[0]
    return weights


def henderson_contact(phi: float) -> float:
    """Henderson's contact value of hard disks, (16 − 7φ) / (16 (1 − φ)²) (Mol. Phys. 30, 971, 1975)."""
    return (16.0 - 7.0 * phi) / (16.0 * (1.0 - phi) ** 2)


def correlated_error(series: np.ndarray, window_factor: float = 5.0) -> float:
    """Standard error of the mean of a correlated series: sqrt(2 τ_int var / n).

    τ_int = 1/2 + Σ_{t=1}^{W} ρ(t) is the integrated autocorrelation time, summed up to the first window W with
    W ≥ ``window_factor`` · τ_int(W) (the automatic windowing of Madras & Sokal, J. Stat. Phys. 50, 109 (1988)).
    τ_int is at least 1/2, the value of uncorrelated data. NaN entries are dropped; NaN for fewer than two values.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> white = rng.normal(size=4096)
    >>> bool(0.9 < correlated_error(white) * np.sqrt(4096) < 1.1)
    True
    >>> held = np.repeat(white[:256], 16)  # each value held for 16 frames: 256 independent values
    >>> bool(0.8 < correlated_error(held) * np.sqrt(256) < 1.2)
    True
    """
    values = np.asarray(series, dtype=np.float64)
    values = values[np.isfinite(values)]
    count = len(values)
    if count < 2:
        return float("nan")
    centred = values - values.mean()
    variance = float(np.mean(centred**2))
    if variance == 0.0:
        return 0.0
    spectrum = np.fft.rfft(centred, 2 * count)
    autocorrelation = np.fft.irfft(spectrum * np.conj(spectrum))[:count]
    rho = autocorrelation / autocorrelation[0]
    tau = 0.5 + np.cumsum(rho[1:])
    windows = np.arange(1, count)
    reached = np.flatnonzero(windows >= window_factor * tau)
    tau_int = float(tau[reached[0]]) if len(reached) else float(tau[-1])
    tau_int = max(tau_int, 0.5)
    return float(np.sqrt(2.0 * tau_int * variance * count / (count - 1) / count))


def inside(x: np.ndarray, y: np.ndarray, window: np.ndarray, margin: float) -> np.ndarray:
    """Points at least ``margin`` inside the window."""
    x0, y0, x1, y1 = window
    return (x >= x0 + margin) & (x <= x1 - margin) & (y >= y0 + margin) & (y <= y1 - margin)


class SegmentSpread:
    """The Lindemann ratio's mean squared displacement about each track segment's mean, accumulated frame by frame.

    A segment is a run of one particle's rows whose frames are at most ``max_gap`` apart; a segment of at least
    ``min_frames`` rows counts, weighted by its rows. Each open segment keeps its rows, mean and sum of squared
    deviations, updated one row at a time (Welford, Technometrics 4, 419 (1962)): no cancellation however far the
    positions lie from the origin. A closed segment leaves five sums behind, so memory holds only the segments still
    open, whatever the movie's length. Frames must come in increasing order.
    """

    def __init__(self, min_frames: int, max_gap: int) -> None:
        self.min_frames, self.max_gap = min_frames, max_gap
        self.slot_of: dict[int, int] = {}
        self.free: list[int] = []
        self.last = np.zeros(0, np.int64)
        self.rows = np.zeros(0, np.int64)
        self.mean = np.zeros((0, 2))
        self.squares = np.zeros(0)
        self.sums = np.zeros(5)  # Σn, Σn·s, Σn²·s², Σn²·s, Σn² over counted segments, s = a segment's mean square
        self.segments = 0
        self.frame = -1

    def _slots(self, ids: np.ndarray) -> np.ndarray:
        slots = np.empty(len(ids), np.int64)
        for k, particle in enumerate(ids.tolist()):
            slot = self.slot_of.get(particle)
            if slot is None:
                if not self.free:
                    self._grow()
                slot = self.free.pop()
                self.slot_of[particle] = slot
                self.rows[slot] = 0
            slots[k] = slot
        return slots

    def _grow(self) -> None:
        size = len(self.last)
        grown = max(64, 2 * size)
        self.last = np.concatenate([self.last, np.zeros(grown - size, np.int64)])
        self.rows = np.concatenate([self.rows, np.zeros(grown - size, np.int64)])
        self.mean = np.concatenate([self.mean, np.zeros((grown - size, 2))])
        self.squares = np.concatenate([self.squares, np.zeros(grown - size)])
        self.free.extend(range(grown - 1, size - 1, -1))

    def _close(self, slots: np.ndarray) -> None:
        """Fold the segments in ``slots`` into the sums and empty them."""
        n = self.rows[slots]
        counted = n >= self.min_frames
        n, spread = n[counted].astype(np.float64), self.squares[slots][counted] / np.maximum(n[counted], 1)
        self.sums += [
            n.sum(),
            (n * spread).sum(),
            (n * n * spread * spread).sum(),
            (n * n * spread).sum(),
            (n * n).sum(),
        ]
        self.segments += int(counted.sum())
        self.rows[slots] = 0
        self.squares[slots] = 0.0
        self.mean[slots] = 0.0

    def add(self, frame: int, ids: np.ndarray, xy: np.ndarray) -> None:
        """One frame's rows: particle ids and positions (D), shape (n, 2)."""
        self.frame = frame
        slots = self._slots(ids)
        broken = (self.rows[slots] > 0) & (frame - self.last[slots] > self.max_gap)
        if broken.any():
            self._close(slots[broken])
        self.last[slots] = frame
        self.rows[slots] += 1
        delta = xy - self.mean[slots]
        self.mean[slots] += delta / self.rows[slots][:, None]
        self.squares[slots] += np.einsum("ij,ij->i", delta, xy - self.mean[slots])
        if frame % 256 == 0:
            self._release(frame)

    def _release(self, frame: int) -> None:
        """Close the segments that no later frame can continue, and free their slots."""
        stale = [(particle, slot) for particle, slot in self.slot_of.items() if frame - self.last[slot] > self.max_gap]
        if stale:
            slots = np.array([slot for _, slot in stale], np.int64)
            self._close(slots)
            for particle, slot in stale:
                del self.slot_of[particle]
                self.free.append(slot)

    def result(self, bond_length: float) -> tuple[float, float, int]:
        """(γ_m, its standard error over segments by the delta method, segments used), once every frame is in."""
        self._close(np.array(list(self.slot_of.values()), np.int64))
        self.slot_of.clear()
        total, weighted, fourth, second, weight_squares = self.sums
        segments = self.segments
        if not segments or not np.isfinite(bond_length) or bond_length <= 0:
            return float("nan"), float("nan"), segments
        msd = weighted / total
        gamma = np.sqrt(msd) / bond_length
        if segments < 2 or msd <= 0:
            return float(gamma), float("nan"), segments
        deviations = max(fourth - 2.0 * msd * second + msd * msd * weight_squares, 0.0) / total**2
        spread = np.sqrt(deviations * segments / (segments - 1))
        return float(gamma), float(gamma * spread / (2.0 * msd)), segments


def _positions_of(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Where each of ``wanted`` is in ``ids`` (unique), −1 where it is not."""
    if not len(ids):
        return np.full(len(wanted), -1, np.int64)
    order = np.argsort(ids, kind="stable")
    at = order[np.minimum(np.searchsorted(ids, wanted, sorter=order), len(ids) - 1)]
    return np.where(ids[at] == wanted, at, -1)


class CageSpread:
    """Zahn & Maret's γ_L(t) = <(Δu_i(t) − Δu_j(t))²> / (2 L²) over Voronoi bonds at lag ``lag`` frames, accumulated
    frame by frame: only the last ``lag`` frames' positions and bonds are held. Frames must come in increasing
    order."""

    def __init__(self, lag: int) -> None:
        self.lag = lag
        self.held: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.values = array("d")

    def add(self, frame: int, ids: np.ndarray, xy: np.ndarray, pairs: np.ndarray) -> None:
        """One frame's particle ids, positions (D) and the particle-id pairs of its kept cells' bonds."""
        start = self.held.pop(frame - self.lag, None)
        for old in [key for key in self.held if key < frame - self.lag]:
            del self.held[old]
        if start is not None:
            start_ids, start_xy, start_pairs = start
            at0 = _positions_of(start_ids, start_pairs.ravel())
            at1 = _positions_of(ids, start_pairs.ravel())
            present = ((at0 >= 0) & (at1 >= 0)).reshape(-1, 2).all(axis=1)
            if present.any():
                at0, at1 = at0.reshape(-1, 2)[present], at1.reshape(-1, 2)[present]
                moved = xy[at1] - start_xy[at0]
                relative = moved[:, 0] - moved[:, 1]
                self.values.append(float(np.mean(np.einsum("ij,ij->i", relative, relative))))
        if len(pairs):
            self.held[frame] = (ids, xy, pairs)

    def result(self, bond_length: float) -> tuple[float, float]:
        """γ_L and its standard error over the start frames (:func:`correlated_error`)."""
        if not self.values:
            return float("nan"), float("nan")
        values = np.frombuffer(self.values, np.float64) / (2.0 * bond_length**2)
        return float(np.mean(values)), correlated_error(values)


FRAME_COLUMNS = ("frame", "n_particles", "n_cells", "psi6", "frac_a", "frac_b", "frac_c", "g_contact", "bond_length")


MOVIE_COLUMNS = (
    "phi",
    "psi6",
    "psi6_err",
    "gamma_m",
    "gamma_m_err",
    "g_contact",
    "g_contact_err",
    "frac_a",
    "frac_a_err",
    "frac_b",
    "frac_b_err",
    "frac_c",
    "frac_c_err",
)
"""The leading columns of ``movie_metrics`` (the data contract); the others follow in alphabetical order."""


@dataclass(frozen=True)
class MovieResult:
    """What :func:`measure` returns: the four tables of the data contract, the per-cell table, the frames masked
    (and why), the parameters used and what a run file records of the measurement."""

    frame_metrics: pd.DataFrame
    movie_metrics: pd.DataFrame
    gofr: pd.DataFrame
    zeta_hist: pd.DataFrame
    cells: pd.DataFrame
    masked: dict[str, int]
    config: MetricsConfig
    attrs: dict[str, Any]
    stage: ClassVar[str] = "metrics"
    MEASURE_TABLES: ClassVar[tuple[str, ...]] = ("frame_metrics", "movie_metrics", "gofr", "zeta_hist")
    """The tables of the movie's measures, settled once every frame is measured (all but the per-cell table)."""

    def images(self) -> dict[str, np.ndarray]:
        """The run file's images of this stage: none (:func:`pipeline.store.save`)."""
        return {}

    def tables(self) -> dict[str, pd.DataFrame]:
        """The tables a run file's ``metrics`` group holds, by name."""
        return {
            "frame_metrics": self.frame_metrics,
            "movie_metrics": self.movie_metrics,
            "gofr": self.gofr,
            "zeta_hist": self.zeta_hist,
            "cells": self.cells,
        }


class Measurement:
    """One movie's measures accumulated frame by frame (:func:`measure` feeds it a table; ``grainpipe metrics``
    streams a run file's tracks through it), in memory that does not grow with the movie's length beyond a few
    numbers per frame: each frame's Voronoi cells are handed back as they are measured, g(r) and P(ζ) are running
    sums, the Lindemann ratios keep only their open segments (:class:`SegmentSpread`) and the last
    ``cage_lag_frames`` frames (:class:`CageSpread`).

    The window analysed is ``window_px`` (a :class:`Window`, or the frame's (width, height) in px) shrunk by
    ``edge_margin_diameters`` on every side, and only the spheres whose centres lie in it are used: a sphere cut by
    the frame's edge is found by some detectors and not others, and an estimator that assumed the whole frame while
    missing those spheres would be biased (g(r) by up to the ratio of the two areas). Positions are shifted to the
    analysed window's corner and divided by D before anything is computed, so the results do not depend on where
    the window lies in the camera's coordinates. ``config`` defaults to ``configs/metrics.toml``; ``phi`` is kept
    beside the measures (and gives Henderson's contact value).

    Raises
    ------
    ValueError
        For D that is not positive or a window smaller than 3 D.
    """

    def __init__(
        self,
        diameter_px: float,
        window_px: Window | tuple[float, float],
        config: MetricsConfig | None = None,
        phi: float | None = None,
    ) -> None:
        if config is None:
            config = build(MetricsConfig, stage_settings("metrics"), source="metrics.toml")
        if not isinstance(window_px, Window):
            window_px = Window.of_frame(*window_px)
        if not diameter_px or not diameter_px > 0:
            raise ValueError(f"D must be a positive number of px, not {diameter_px}")
        width, height = window_px.size
        if min(width, height) < 3 * diameter_px:
            raise ValueError(f"the window ({width:g} × {height:g} px) is smaller than 3 D ({3 * diameter_px:g} px)")
        self.config, self.phi, self.diameter_px = config, phi, float(diameter_px)
        self.window_px = window_px
        margin = config.edge_margin_diameters
        self.corner_px = np.array([window_px.x0, window_px.y0])
        self.window = np.array([0.0, 0.0, width / diameter_px - 2 * margin, height / diameter_px - 2 * margin])
        self.r_max = min(config.gofr_max_diameters, 0.99 * min(self.window[2], self.window[3]))
        self.edges = np.arange(round(self.r_max / config.gofr_bin_diameters) + 1) * config.gofr_bin_diameters
        self.contact = contact_weights(self.edges, config.contact_fit_diameters)
        self.zeta_edges = np.arange(1.0, config.zeta_max + 0.5 * config.zeta_bin, config.zeta_bin)
        # Eight bytes a number, a frame's row at a time: the one part of a movie's measurement that grows with it.
        self.row_counts = array("q")
        self.row_values = array("d")
        self.g_sum = np.zeros(len(self.edges) - 1)
        self.g_frames = 0
        self.zeta_counts = np.zeros(len(self.zeta_edges) - 1)
        self.cell_count = 0
        self.bond_sum = 0.0
        self.bond_count = 0
        self.masked: dict[str, int] = {}
        self.tracked: bool | None = None
        self.segments = SegmentSpread(config.min_track_frames, config.max_gap_frames)
        self.cage = CageSpread(config.cage_lag_frames)
        self.last_frame: int | None = None

    def add(
        self, frame: int, x_px: np.ndarray, y_px: np.ndarray, particle: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Measure one frame, its positions in px (and, for the Lindemann ratios, its particle ids); frames in
        increasing order. Returns the frame's rows of the per-cell table, column by column (:meth:`cells_table`
        joins them).

        Raises
        ------
        ValueError
            For a NaN or infinite position, a frame that does not come after the last, or a frame with particle ids
            in a movie without (or the other way round).
        """
        if self.last_frame is not None and frame <= self.last_frame:
            raise ValueError(f"frame {frame} comes after frame {self.last_frame}: frames must come in increasing order")
        if self.tracked is None:
            self.tracked = particle is not None
        elif self.tracked != (particle is not None):
            raise ValueError(
                f"frame {frame} {'lacks' if self.tracked else 'has'} particle ids, unlike the frames before"
            )
        self.last_frame = frame
        points = np.column_stack([np.asarray(x_px, np.float64), np.asarray(y_px, np.float64)])
        points = (points - self.corner_px) / self.diameter_px - self.config.edge_margin_diameters
        if not np.isfinite(points).all():
            raise ValueError(f"frame {frame} has a NaN or infinite position")
        within = inside(points[:, 0], points[:, 1], self.window, 0.0)
        points = points[within]
        ids = np.asarray(particle)[within] if particle is not None else None
        if not len(points):
            return self.cells_columns()
        config = self.config
        cells = voronoi_cells(points, self.window, config.duplicate_diameters)
        if cells.masked:
            self.masked[cells.masked] = self.masked.get(cells.masked, 0) + 1
        kept = cells.kept
        zeta = cells.zeta[kept]
        n_cells = len(zeta)
        if n_cells:
            fractions = np.bincount(classify(zeta, config.class_a_below, config.class_c_from), minlength=3) / n_cells
        else:
            fractions = np.full(3, np.nan)
        g = pair_correlation(points, self.window, self.r_max, config.gofr_bin_diameters)[1]
        if len(points) >= 2:
            self.g_sum += g
            self.g_frames += 1
        self.zeta_counts += np.histogram(zeta, bins=self.zeta_edges)[0]
        self.cell_count += n_cells
        psi6 = cells.psi6[kept]
        self.row_counts.extend((frame, len(points), n_cells))
        self.row_values.extend(
            (
                abs(psi6.mean()) if n_cells else np.nan,
                *fractions,
                float(self.contact @ g),
                cells.bonds.mean() if len(cells.bonds) else np.nan,
            )
        )
        self.bond_sum += float(cells.bonds.sum())
        self.bond_count += len(cells.bonds)
        if ids is not None:
            ids = ids.astype(np.int64)
            self.segments.add(frame, ids, points)
            self.cage.add(frame, ids, points, ids[cells.pairs])
        labels = ids if ids is not None else np.arange(len(points))
        return self.cells_columns(
            np.full(n_cells, frame, dtype=np.int64), labels[kept], zeta, cells.neighbours[kept], psi6
        )

    @staticmethod
    def cells_columns(
        frame: np.ndarray | None = None,
        particle: np.ndarray | None = None,
        zeta: np.ndarray | None = None,
        neighbours: np.ndarray | None = None,
        psi6: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Rows of the per-cell table by column: frame, particle, ζ, neighbour count, |ψ6| and arg ψ6 of each kept
        cell (none without arguments)."""
        psi6 = np.zeros(0, complex) if psi6 is None else psi6
        return {
            "frame": np.zeros(0, np.int64) if frame is None else frame,
            "particle": np.zeros(0, np.int64) if particle is None else particle.astype(np.int64),
            "zeta": np.zeros(0) if zeta is None else zeta,
            "neighbours": np.zeros(0, np.int64) if neighbours is None else neighbours.astype(np.int64),
            "psi6_abs": np.abs(psi6),
            "psi6_arg": np.angle(psi6),
        }

    @classmethod
    def cells_table(cls, parts: list[dict[str, np.ndarray]]) -> pd.DataFrame:
        """The per-cell table of the frames' rows that :meth:`add` returned."""
        parts = [cls.cells_columns(), *parts]
        return pd.DataFrame({name: np.concatenate([part[name] for part in parts]) for name in parts[0]})

    def result(self, cells: pd.DataFrame | None = None) -> MovieResult:
        """The movie's measures once every frame is in; ``cells`` is the per-cell table if it was gathered (a
        streamed one was written as it came, and the result holds none)."""
        counts = (
            np.frombuffer(self.row_counts, np.int64).reshape(-1, 3) if self.row_counts else np.zeros((0, 3), np.int64)
        )
        values = np.frombuffer(self.row_values, np.float64).reshape(-1, 6) if self.row_values else np.zeros((0, 6))
        columns = [*counts.T, *values.T]
        frame_metrics = pd.DataFrame(dict(zip(FRAME_COLUMNS, columns, strict=True)))
        g_mean = self.g_sum / self.g_frames if self.g_frames else np.full(len(self.edges) - 1, np.nan)
        gofr = pd.DataFrame({"r": 0.5 * (self.edges[1:] + self.edges[:-1]), "g": g_mean})
        density = self.zeta_counts / (self.cell_count * self.config.zeta_bin) if self.cell_count else self.zeta_counts
        zeta_hist = pd.DataFrame({"zeta": 0.5 * (self.zeta_edges[1:] + self.zeta_edges[:-1]), "p": density})
        bond_length = self.bond_sum / self.bond_count if self.bond_count else float("nan")
        movie = _movie_row(frame_metrics, self.contact, g_mean, self.phi)
        if self.tracked:
            gamma, gamma_err, segments = self.segments.result(bond_length)
            cage, cage_err = self.cage.result(bond_length)
        else:
            gamma = gamma_err = cage = cage_err = np.nan
            segments = 0
        movie.update(
            gamma_m=gamma,
            gamma_m_err=gamma_err,
            gamma_cage=cage,
            gamma_cage_err=cage_err,
            bond_length=bond_length,
            frames=float(len(frame_metrics)),
            cells=float(frame_metrics.n_cells.sum()),
            segments=float(segments),
            masked_frames=float(sum(self.masked.values())),
        )
        movie_metrics = pd.DataFrame([movie])[list(MOVIE_COLUMNS) + sorted(set(movie) - set(MOVIE_COLUMNS))]
        cells = self.cells_table([]) if cells is None else cells
        return MovieResult(frame_metrics, movie_metrics, gofr, zeta_hist, cells, self.masked, self.config, self.attrs)

    @property
    def attrs(self) -> dict[str, Any]:
        """What a run file records of the measurement: D (px), the frame's size (px) and φ where given."""
        width, height = self.window_px.size
        attrs = {"diameter_px": self.diameter_px, "frame_px": [float(width), float(height)]}
        if self.phi is not None:
            attrs["phi"] = float(self.phi)
        return attrs


def measure(
    table: pd.DataFrame,
    diameter_px: float,
    window_px: Window | tuple[float, float],
    config: MetricsConfig | None = None,
    phi: float | None = None,
) -> MovieResult:
    """Every measure of one movie from a table ``frame, x, y`` (px) and, for the Lindemann ratios, ``particle``
    (:class:`Measurement` says which spheres and window are measured).

    Raises
    ------
    ValueError
        For D that is not positive, a window smaller than 3 D, or a NaN or infinite position.

    Examples
    --------
    A perfect triangular lattice: every kept cell a regular hexagon (class A), |ψ6| = 1.

    >>> rows, cols = np.mgrid[0:14, 0:14]
    >>> x, y = 20.0 * (cols + 0.5 * (rows % 2)) + 10, 20.0 * np.sqrt(3) / 2 * rows + 10
    >>> table = pd.DataFrame({"frame": 0, "x": x.ravel(), "y": y.ravel()})
    >>> result = measure(table, diameter_px=20.0, window_px=(300, 250))
    >>> movie = result.movie_metrics.iloc[0]
    >>> round(float(movie.psi6), 6), float(movie.frac_a)
    (1.0, 1.0)
    """
    measurement = Measurement(diameter_px, window_px, config, phi)
    x = table.x.to_numpy(np.float64)
    y = table.y.to_numpy(np.float64)
    frame = table.frame.to_numpy()
    particle = table.particle.to_numpy() if "particle" in table else None
    order = np.argsort(frame, kind="stable")
    bounds = np.flatnonzero(np.diff(frame[order])) + 1
    parts = []
    for part in np.split(order, bounds) if len(order) else []:
        ids = particle[part] if particle is not None else None
        parts.append(measurement.add(int(frame[part[0]]), x[part], y[part], ids))
    return measurement.result(measurement.cells_table(parts))


def _movie_row(
    frame_metrics: pd.DataFrame, contact: np.ndarray, g_mean: np.ndarray, phi: float | None
) -> dict[str, float]:
    """The per-frame measures' means and correlated errors (:func:`correlated_error`), g(D) of the mean g(r) (the
    straight-line fit's ``contact`` weights), and Henderson's contact value at ``phi``."""
    movie = {"phi": float(phi) if phi is not None else np.nan}
    for name in ("psi6", "frac_a", "frac_b", "frac_c"):
        movie[name] = float(np.nanmean(frame_metrics[name])) if frame_metrics[name].notna().any() else np.nan
        movie[f"{name}_err"] = correlated_error(frame_metrics[name].to_numpy())
    movie["g_contact"] = float(contact @ g_mean)
    movie["g_contact_err"] = correlated_error(frame_metrics.g_contact.to_numpy())
    movie["g_contact_henderson"] = henderson_contact(phi) if phi is not None else np.nan
    return movie
