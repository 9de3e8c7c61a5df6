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
from dataclasses import dataclass, field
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
    start[1:] = np.cumsum(count)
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


def track_segments(frame: np.ndarray, particle: np.ndarray, max_gap: int) -> np.ndarray:
    """Segment label of every row: runs of one particle id whose frames are at most ``max_gap`` apart.

    Rows need not be sorted; the labels are integers 0 … segments − 1.
    """
    order = np.lexsort((frame, particle))
    f, p = frame[order], particle[order]
    new = np.r_[True, (p[1:] != p[:-1]) | (np.diff(f) > max_gap)]
    labels = np.empty(len(frame), dtype=np.int64)
    labels[order] = np.cumsum(new) - 1
    return labels


def lindemann(table: pd.DataFrame, bond_length: float, min_frames: int, max_gap: int) -> tuple[float, float, int]:
    """γ_m = sqrt(<(r − <r>)²>) / L over the track segments of a table ``frame, particle, x, y``, lengths in D.

    Rows are cut into segments at gaps longer than ``max_gap`` frames; segments of at least ``min_frames`` rows
    count, each weighted by its rows. Returns (γ_m, its standard error over segments by the delta method, segments
    used).
    """
    if not len(table) or not np.isfinite(bond_length) or bond_length <= 0:
        return float("nan"), float("nan"), 0
    label = track_segments(table.frame.to_numpy(), table.particle.to_numpy(), max_gap)
    size = np.bincount(label)
    long = size[label] >= min_frames
    label, xy = label[long], table[["x", "y"]].to_numpy()[long]
    if not len(label):
        return float("nan"), float("nan"), 0
    _, label = np.unique(label, return_inverse=True)
    size = np.bincount(label)
    mean = np.column_stack([np.bincount(label, weights=xy[:, k]) for k in (0, 1)]) / size[:, None]
    squared = ((xy - mean[label]) ** 2).sum(axis=1)
    per_segment = np.bincount(label, weights=squared) / size
    msd = float(np.average(per_segment, weights=size))
    segments = len(size)
    gamma = np.sqrt(msd) / bond_length
    if segments < 2 or msd <= 0:
        return float(gamma), float("nan"), segments
    weights = size / size.sum()
    spread = np.sqrt(np.sum(weights**2 * (per_segment - msd) ** 2) * segments / (segments - 1))
    return float(gamma), float(gamma * spread / (2.0 * msd)), segments


def cage_lindemann(
    frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    pairs_of: dict[int, np.ndarray],
    lag: int,
    bond_length: float,
) -> tuple[float, float]:
    """Zahn & Maret's γ_L(t) = <(Δu_i(t) − Δu_j(t))²> / (2 L²) over Voronoi bonds at lag ``lag`` frames.

    ``frames`` maps a frame to (particle ids, x, y) in D; ``pairs_of`` maps it to the particle-id pairs of the bonds
    of its kept cells. Returns γ_L and its standard error over the start frames (:func:`correlated_error`).
    """
    values = []
    for start, pairs in pairs_of.items():
        later = frames.get(start + lag)
        if later is None or not len(pairs):
            continue
        ids0, x0, y0 = frames[start]
        ids1, x1, y1 = later
        at0 = pd.Index(ids0).get_indexer(pairs.ravel())
        at1 = pd.Index(ids1).get_indexer(pairs.ravel())
        present = ((at0 >= 0) & (at1 >= 0)).reshape(-1, 2).all(axis=1)
        if not present.any():
            continue
        at0, at1 = at0.reshape(-1, 2)[present], at1.reshape(-1, 2)[present]
        ux, uy = x1[at1] - x0[at0], y1[at1] - y0[at0]
        relative = (ux[:, 0] - ux[:, 1]) ** 2 + (uy[:, 0] - uy[:, 1]) ** 2
        values.append(relative.mean() / (2.0 * bond_length**2))
    if not values:
        return float("nan"), float("nan")
    return float(np.mean(values)), correlated_error(np.asarray(values))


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


@dataclass
class _Frames:
    """The per-frame results of :func:`measure` gathered over a movie: the rows of ``frame_metrics``, the summed
    g(r), and per kept cell its frame, particle, ζ, neighbour count and local ψ6; for the Lindemann ratios each
    frame's positions and bond pairs."""

    contact: np.ndarray
    rows: list[tuple] = field(default_factory=list)
    g_sum: np.ndarray | float = 0.0
    g_frames: int = 0
    cell_parts: list[dict[str, np.ndarray]] = field(default_factory=list)
    bond_sum: float = 0.0
    bond_count: int = 0
    masked: dict[str, int] = field(default_factory=dict)
    positions_of: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    pairs_of: dict[int, np.ndarray] = field(default_factory=dict)

    def add(
        self,
        index: int,
        points: np.ndarray,
        ids: np.ndarray | None,
        window: np.ndarray,
        r_max: float,
        config: MetricsConfig,
    ) -> None:
        """Measure one frame's ``points`` (D, in the analysed window) and keep what the movie's measures need."""
        cells = voronoi_cells(points, window, config.duplicate_diameters)
        if cells.masked:
            self.masked[cells.masked] = self.masked.get(cells.masked, 0) + 1
        kept = cells.kept
        zeta = cells.zeta[kept]
        n_cells = len(zeta)
        if n_cells:
            fractions = np.bincount(classify(zeta, config.class_a_below, config.class_c_from), minlength=3) / n_cells
        else:
            fractions = np.full(3, np.nan)
        g = pair_correlation(points, window, r_max, config.gofr_bin_diameters)[1]
        if len(points) >= 2:
            self.g_sum = self.g_sum + g
            self.g_frames += 1
        psi6 = cells.psi6[kept]
        self.rows.append(
            (
                index,
                len(points),
                n_cells,
                abs(psi6.mean()) if n_cells else np.nan,
                *fractions,
                float(self.contact @ g),
                cells.bonds.mean() if len(cells.bonds) else np.nan,
            )
        )
        self.bond_sum += float(cells.bonds.sum())
        self.bond_count += len(cells.bonds)
        labels = ids if ids is not None else np.arange(len(points))
        self.cell_parts.append(
            {
                "frame": np.full(n_cells, index, dtype=np.int64),
                "particle": labels[kept],
                "zeta": zeta,
                "neighbours": cells.neighbours[kept],
                "psi6": psi6,
            }
        )
        if ids is not None:
            self.positions_of[index] = (ids, points[:, 0], points[:, 1])
            self.pairs_of[index] = ids[cells.pairs]

    def cells(self) -> pd.DataFrame:
        """The per-cell table: frame, particle, ζ, neighbour count, |ψ6| and arg ψ6 of every kept cell."""

        def joined(name: str, empty: np.ndarray) -> np.ndarray:
            return np.concatenate([part[name] for part in self.cell_parts]) if self.cell_parts else empty

        psi6 = joined("psi6", np.zeros(0, complex))
        return pd.DataFrame(
            {
                "frame": joined("frame", np.zeros(0, np.int64)),
                "particle": joined("particle", np.zeros(0, np.int64)).astype(np.int64),
                "zeta": joined("zeta", np.zeros(0)),
                "neighbours": joined("neighbours", np.zeros(0, np.int64)),
                "psi6_abs": np.abs(psi6),
                "psi6_arg": np.angle(psi6),
            }
        )


def measure(
    table: pd.DataFrame,
    diameter_px: float,
    window_px: Window | tuple[float, float],
    config: MetricsConfig | None = None,
    phi: float | None = None,
) -> MovieResult:
    """Every measure of one movie from a table ``frame, x, y`` (px) and, for the Lindemann ratios, ``particle``.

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
    if config is None:
        config = build(MetricsConfig, stage_settings("metrics"), source="metrics.toml")
    if not isinstance(window_px, Window):
        window_px = Window.of_frame(*window_px)
    if not diameter_px or diameter_px <= 0:
        raise ValueError(f"D must be a positive number of px, not {diameter_px}")
    width, height = window_px.size
    if min(width, height) < 3 * diameter_px:
        raise ValueError(f"the window ({width:g} × {height:g} px) is smaller than 3 D ({3 * diameter_px:g} px)")
    x = (table.x.to_numpy(np.float64) - window_px.x0) / diameter_px
    y = (table.y.to_numpy(np.float64) - window_px.y0) / diameter_px
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        bad = int(np.flatnonzero(~(np.isfinite(x) & np.isfinite(y)))[0])
        raise ValueError(f"frame {int(table.frame.iloc[bad])} has a NaN or infinite position")
    margin = config.edge_margin_diameters
    window = np.array([0.0, 0.0, width / diameter_px - 2 * margin, height / diameter_px - 2 * margin])
    x, y = x - margin, y - margin
    within = inside(x, y, window, 0.0)
    table, x, y = table[within], x[within], y[within]
    r_max = min(config.gofr_max_diameters, 0.99 * min(window[2], window[3]))
    frame = table.frame.to_numpy()
    particle = table.particle.to_numpy() if "particle" in table else None
    order = np.argsort(frame, kind="stable")
    bounds = np.flatnonzero(np.diff(frame[order])) + 1
    edges = np.arange(round(r_max / config.gofr_bin_diameters) + 1) * config.gofr_bin_diameters
    frames = _Frames(contact=contact_weights(edges, config.contact_fit_diameters), g_sum=np.zeros(len(edges) - 1))
    for part in np.split(order, bounds) if len(order) else []:
        points = np.column_stack([x[part], y[part]])
        frames.add(int(frame[part[0]]), points, particle[part] if particle is not None else None, window, r_max, config)
    frame_metrics = pd.DataFrame(frames.rows, columns=list(FRAME_COLUMNS))
    g_mean = frames.g_sum / frames.g_frames if frames.g_frames else np.full(len(edges) - 1, np.nan)
    gofr = pd.DataFrame({"r": 0.5 * (edges[1:] + edges[:-1]), "g": g_mean})
    cells = frames.cells()
    zeta_hist = _zeta_histogram(cells.zeta.to_numpy(), config)
    bond_length = frames.bond_sum / frames.bond_count if frames.bond_count else float("nan")
    movie = _movie_row(frame_metrics, frames, g_mean, bond_length, phi)
    if particle is not None:
        positions = pd.DataFrame({"frame": frame, "particle": particle, "x": x, "y": y})
        gamma, gamma_err, segments = lindemann(positions, bond_length, config.min_track_frames, config.max_gap_frames)
        cage, cage_err = cage_lindemann(frames.positions_of, frames.pairs_of, config.cage_lag_frames, bond_length)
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
        masked_frames=float(sum(frames.masked.values())),
    )
    movie_metrics = pd.DataFrame([movie])[list(MOVIE_COLUMNS) + sorted(set(movie) - set(MOVIE_COLUMNS))]
    attrs = {"diameter_px": float(diameter_px), "frame_px": [float(width), float(height)]}
    if phi is not None:
        attrs["phi"] = float(phi)
    return MovieResult(frame_metrics, movie_metrics, gofr, zeta_hist, cells, frames.masked, config, attrs)


def _zeta_histogram(zetas: np.ndarray, config: MetricsConfig) -> pd.DataFrame:
    """P(ζ) of every kept cell, normalized over all of them (those beyond ``zeta_max`` included)."""
    zeta_edges = np.arange(1.0, config.zeta_max + 0.5 * config.zeta_bin, config.zeta_bin)
    density = np.histogram(zetas, bins=zeta_edges, density=False)[0].astype(np.float64)
    if density.sum() > 0:
        density /= len(zetas) * config.zeta_bin
    return pd.DataFrame({"zeta": 0.5 * (zeta_edges[1:] + zeta_edges[:-1]), "p": density})


def _movie_row(
    frame_metrics: pd.DataFrame, frames: _Frames, g_mean: np.ndarray, bond_length: float, phi: float | None
) -> dict[str, float]:
    """The per-frame measures' means and correlated errors (:func:`correlated_error`), g(D) of the mean g(r), and
    Henderson's contact value at ``phi``."""
    movie = {"phi": float(phi) if phi is not None else np.nan}
    for name in ("psi6", "frac_a", "frac_b", "frac_c"):
        movie[name] = float(np.nanmean(frame_metrics[name])) if frame_metrics[name].notna().any() else np.nan
        movie[f"{name}_err"] = correlated_error(frame_metrics[name].to_numpy())
    movie["g_contact"] = float(frames.contact @ g_mean)
    movie["g_contact_err"] = correlated_error(frame_metrics.g_contact.to_numpy())
    movie["g_contact_henderson"] = henderson_contact(phi) if phi is not None else np.nan
    return movie
