"""Frame operations every detection method shares: shrinking, levels, maxima, neighbour lists, moments,
the plate's transmittance through the spheres found, and the pair check of two fits on one sphere.

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import functools
import math

import cv2
import numba
import numpy as np

TABLE_STEP_PX2 = 0.25
"""Spacing of the r² tables (px²): r changes by ≤ 0.007 px between entries at R ≈ 20 px."""

TRANSMITTANCE_REACH_PX = (4.0, 5.0)
"""A sphere's opacity is taken as 1 inside R − 4 px and 0 beyond R + 5 px (0.995 and 0.0013 for w = 1.5 px)."""

LEVEL_QUANTILES = (0.05, 0.995)
"""The plate and sphere levels of a frame are these quantiles of its pixels (:func:`levels`)."""

LEVEL_MEAN_PX = 5
""":func:`mean_levels` takes the quantiles of the frame averaged over this many pixels square: five times less noise,
and little change to a plateau many pixels wide."""

NOT_FOUND = -1.0e30
"""Marks a crossing not found (NaN tests do not survive fastmath)."""


def shrink_factor(diameter_px: float) -> int:
    """The integer factor by which candidates are searched on a shrunk frame: D/s ≈ 10 px."""
    return max(1, int(diameter_px // 10))


@numba.njit(nogil=True, cache=True)
def median(values):  # pragma: no cover - compiled
    """``np.median`` of a 1-d float64 array, for every kernel that needs one. Numba compiles its median anew (about
    2 s) for each set of compiler flags among the kernels that call it directly; through this kernel it is compiled
    once."""
    return np.median(values)


@numba.njit(nogil=True, cache=True)
def stable_order(keys):  # pragma: no cover - compiled
    """``np.argsort(keys, kind="mergesort")`` of 1-d float64 keys, for every kernel that sorts: numba compiles its
    merge sort (about 2 s) for each key type and each set of compiler flags among its callers; through this kernel,
    once."""
    return np.argsort(keys, kind="mergesort")


@numba.njit(nogil=True, cache=True)
def peaks(field, dilated, level, separation, factor):  # pragma: no cover - compiled
    """Full-frame (x, y) of the local maxima of a map of the shrunk frame above ``level`` (``dilated`` is the map's
    running maximum over the separation disk), highest first, none closer than ``separation`` (shrunk px) to a
    higher one, with a parabola's sub-pixel vertex."""
    height, width = field.shape
    count = 0
    for y in range(height):
        for x in range(width):
            if field[y, x] >= dilated[y, x] and field[y, x] > level:
                count += 1
    values = np.empty(count)
    xs = np.empty(count)
    ys = np.empty(count)
    k = 0
    for y in range(height):
        for x in range(width):
            v = field[y, x]
            if v >= dilated[y, x] and v > level:
                values[k] = v
                left = field[y, max(x - 1, 0)]
                right = field[y, min(x + 1, width - 1)]
                up = field[max(y - 1, 0), x]
                down = field[min(y + 1, height - 1), x]
                cx = left - 2.0 * v + right
                cy = up - 2.0 * v + down
                ox = min(max(0.5 * (left - right) / cx, -0.5), 0.5) if cx < 0 else 0.0
                oy = min(max(0.5 * (up - down) / cy, -0.5), 0.5) if cy < 0 else 0.0
                xs[k] = x + ox
                ys[k] = y + oy
                k += 1
    order = stable_order(-values)
    keep = np.ones(count, dtype=np.bool_)
    if count > 1:
        starts, near = neighbours(xs, ys, separation)
        for a in order:
            if keep[a]:
                for i in range(starts[a], starts[a + 1]):
                    keep[near[i]] = False
    kept = order[keep[order]]
    # Centre of shrunk pixel i is full-frame pixel (i + 1/2) s − 1/2.
    return (xs[kept] + 0.5) * factor - 0.5, (ys[kept] + 0.5) * factor - 0.5


@numba.njit(nogil=True, cache=True)
def neighbours(xs, ys, reach):  # pragma: no cover - compiled
    """For each centre, the others within ``reach`` (a cell list), as (start, index) in CSR form. The lists are
    counted first and then filled, so that the output is allocated once (an array grown inside the loop made it
    three times slower)."""
    count = xs.shape[0]
    x0 = xs.min()
    y0 = ys.min()
    columns = int((xs.max() - x0) / reach) + 1
    rows = int((ys.max() - y0) / reach) + 1
    cell_row = np.empty(count, dtype=np.int64)
    cell_column = np.empty(count, dtype=np.int64)
    cell = np.empty(count, dtype=np.int64)
    for m in range(count):
        cell_row[m] = int((ys[m] - y0) / reach)
        cell_column[m] = int((xs[m] - x0) / reach)
        cell[m] = cell_row[m] * columns + cell_column[m]
    order = stable_order(cell.astype(np.float64))  # exact: cell indices lie far below 2**53
    first = np.zeros(rows * columns + 1, dtype=np.int64)
    for m in range(count):
        first[cell[m] + 1] += 1
    for k in range(rows * columns):
        first[k + 1] += first[k]
    sorted_x = xs[order]
    sorted_y = ys[order]
    reach2 = reach * reach
    starts = np.zeros(count + 1, dtype=np.int64)
    found = np.empty(0, dtype=np.int64)
    for fill in range(2):
        if fill:
            found = np.empty(starts[count], dtype=np.int64)
        for m in range(count):
            total = starts[m] if fill else 0
            # The cells of one row of the 3 × 3 block around the centre's are contiguous in the sorted order.
            for r in range(max(cell_row[m] - 1, 0), min(cell_row[m] + 2, rows)):
                lo = first[r * columns + max(cell_column[m] - 1, 0)]
                hi = first[r * columns + min(cell_column[m] + 2, columns)]
                for i in range(lo, hi):
                    ex = sorted_x[i] - xs[m]
                    ey = sorted_y[i] - ys[m]
                    if ex * ex + ey * ey < reach2 and order[i] != m:
                        if fill:
                            found[total] = order[i]
                        total += 1
            if not fill:
                starts[m + 1] = starts[m] + total
    return starts, found


@numba.njit(nogil=True, cache=True)
def moments(image, xs, ys, plates, radius):  # pragma: no cover - compiled
    """Radius of gyration and eccentricity of the plate-subtracted brightness (clipped at 0) within ``radius``,
    from every other row and column: descriptive columns, which a quarter of the pixels gives closely enough for a
    disk of tens of pixels. Each row is taken between its ends on the circle, so that no pixel is tested.

    Without fastmath: a vectorized sum's order follows the frame buffer's alignment, and the eccentricity, a
    difference of two such sums, then differed by an ulp between processes (a Dask worker and the client)."""
    height, width = image.shape
    count = xs.shape[0]
    size = np.full(count, np.nan)
    ecc = np.full(count, np.nan)
    r2 = radius * radius
    for m in range(count):
        total = mxx = myy = mxy = 0.0
        left = max(0, math.ceil(xs[m] - radius))  # the columns taken are left, left + 2, …
        for y in range(max(0, math.ceil(ys[m] - radius)), min(height - 1, math.floor(ys[m] + radius)) + 1, 2):
            dy = y - ys[m]
            half = math.sqrt(max(r2 - dy * dy, 0.0))
            first = max(math.ceil(xs[m] - half), left)
            first += (first - left) % 2
            last = min(math.floor(xs[m] + half), width - 1)
            row_total = row_x = row_xx = 0.0
            for x in range(first, last + 1, 2):
                dx = x - xs[m]
                w = max(image[y, x] - plates[m], 0.0)
                row_total += w
                row_x += w * dx
                row_xx += w * dx * dx
            total += row_total
            mxx += row_xx
            myy += row_total * dy * dy
            mxy += row_x * dy
        if total > 0.0:
            mxx /= total
            myy /= total
            mxy /= total
            size[m] = math.sqrt(mxx + myy)
            if mxx + myy > 0.0:
                ecc[m] = math.sqrt((mxx - myy) ** 2 + 4.0 * mxy * mxy) / (mxx + myy)
    return size, ecc


@numba.njit(nogil=True, cache=True)
def transmittance(shape, xs, ys, transparency, radius):  # pragma: no cover - compiled
    """The plate's transmittance Π (1 − α_m) through spheres at (``xs``, ``ys``) over a frame of ``shape``, from
    the table of :func:`opacity_tables` (0 inside R − 4 px, 1 beyond R + 5 px)."""
    height, width = shape
    out = np.ones((height, width))
    reach = radius + TRANSMITTANCE_REACH_PX[1]
    scale = 1.0 / TABLE_STEP_PX2
    end = float(transparency.shape[0] - 2)
    for m in range(xs.shape[0]):
        for y in range(max(0, math.ceil(ys[m] - reach)), min(height - 1, math.floor(ys[m] + reach)) + 1):
            for x in range(max(0, math.ceil(xs[m] - reach)), min(width - 1, math.floor(xs[m] + reach)) + 1):
                u = min(((x - xs[m]) ** 2 + (y - ys[m]) ** 2) * scale, end)
                i = int(u)
                out[y, x] *= transparency[i] + (transparency[i + 1] - transparency[i]) * (u - i)
    return out


def percentiles(image: np.ndarray, q: tuple[float, ...]) -> list[float]:
    """``np.percentile(image, q)`` (linear interpolation) from one sort, which numpy's vectorized sort does several
    times faster than the selection behind ``np.percentile`` on a shrunk frame."""
    ordered = np.sort(image, axis=None)
    last = ordered.size - 1
    out = []
    for fraction in q:
        position = 0.01 * fraction * last
        below = math.floor(position)
        above = min(below + 1, last)
        out.append(float(ordered[below]) + (position - below) * (float(ordered[above]) - float(ordered[below])))
    return out


@numba.njit(nogil=True, cache=True)
def _histogram_levels(image, low, high):  # pragma: no cover - compiled
    """The ``low`` and ``high`` quantiles (fractions) of an integer image, the lowest values whose cumulative count
    reaches them, from one pass of counting; (0, 0) for an empty image."""
    if image.size == 0:
        return 0.0, 0.0
    counts = np.zeros(int(image.max()) + 1, dtype=np.int64)
    for value in image.ravel():
        counts[value] += 1
    wanted_low = low * image.size
    wanted_high = high * image.size
    found_low = -1
    total = 0
    value = 0
    while total < wanted_high and value < counts.shape[0]:
        total += counts[value]
        if found_low < 0 and total >= wanted_low:
            found_low = value
        value += 1
    return float(found_low), float(value - 1)


def levels(image: np.ndarray) -> tuple[float, float]:
    """Plate and sphere levels of a frame: its 5th and 99.5th percentiles, :data:`LEVEL_QUANTILES` (from a
    histogram for integer pixels)."""
    if image.dtype.kind == "u":
        return _histogram_levels(image, *LEVEL_QUANTILES)
    low, high = percentiles(image, (100.0 * LEVEL_QUANTILES[0], 100.0 * LEVEL_QUANTILES[1]))
    return low, high


def disk_mask(shape: tuple[int, int], xs: np.ndarray, ys: np.ndarray, radius_px: float) -> np.ndarray:
    """The pixels of a frame of ``shape`` (height, width) within ``radius_px`` of any centre (x, y in px), as a
    boolean mask, drawn by :func:`cv2.circle` with centres and radius to 1/16 px."""
    mask = np.zeros(shape, np.uint8)
    shift = 4  # cv2.circle's fixed-point bits
    radius = round(radius_px * 2**shift)
    for x, y in zip(xs, ys, strict=True):
        cv2.circle(mask, (round(x * 2**shift), round(y * 2**shift)), radius, 1, thickness=-1, shift=shift)
    return mask > 0


def mean_levels(image: np.ndarray) -> tuple[float, float]:
    """:func:`levels` of the frame averaged over :data:`LEVEL_MEAN_PX` × :data:`LEVEL_MEAN_PX` pixels. A single
    pixel's quantiles are the noise's where the spheres stand a few times the noise out of the plate (the 5th–99.5th
    percentile range of the dim hard scene is 4–9 DN for a contrast of two): averaging keeps the noise from widening
    the range."""
    return levels(cv2.blur(np.asarray(image, dtype=np.float32), (LEVEL_MEAN_PX, LEVEL_MEAN_PX)))


@numba.njit(nogil=True, cache=True)
def _block_means(frame, factor, out, rounded):  # pragma: no cover - compiled
    """Means over ``factor`` × ``factor`` blocks into ``out`` (a partial block at the far edges is dropped), rounded
    to the nearest integer if ``rounded``: each block row's lines added first (a loop the compiler vectorizes), then
    each line's groups of ``factor``."""
    rows, columns = out.shape
    line = np.empty(columns * factor, dtype=np.float32)
    inverse = np.float32(1.0 / (factor * factor))
    for r in range(rows):
        line[:] = 0.0
        for k in range(factor):
            source = frame[r * factor + k]
            for x in range(columns * factor):
                line[x] += source[x]
        for c in range(columns):
            total = np.float32(0.0)
            for j in range(factor):
                total += line[c * factor + j]
            mean = total * inverse
            out[r, c] = np.rint(mean) if rounded else mean


def shrink(frame: np.ndarray, factor: int) -> np.ndarray:
    """The frame averaged over ``factor`` × ``factor`` blocks (a partial block at the far edges is dropped), rounded
    back to the frame's integer type (float32 for float frames)."""
    if factor == 1:
        return frame
    integer = frame.dtype.kind in "ui"
    out = np.empty((frame.shape[0] // factor, frame.shape[1] // factor), frame.dtype if integer else np.float32)
    _block_means(frame, factor, out, integer)
    return out


@numba.njit(nogil=True, cache=True)
def _above(image, level):  # pragma: no cover - compiled
    """1 where the image exceeds ``level``, else 0 (uint8, the distance transform's input)."""
    out = np.empty(image.shape, dtype=np.uint8)
    for r in range(image.shape[0]):
        for c in range(image.shape[1]):
            out[r, c] = image[r, c] > level
    return out


@numba.njit(nogil=True, cache=True)
def _integer_search_input(frame, factor, threshold):  # pragma: no cover - compiled
    """:func:`search_input` of an unsigned-integer frame, in one compiled call."""
    small = np.empty((frame.shape[0] // factor, frame.shape[1] // factor), dtype=frame.dtype)
    _block_means(frame, factor, small, True)
    plate, top = _histogram_levels(small, LEVEL_QUANTILES[0], LEVEL_QUANTILES[1])
    level = plate + threshold * (top - plate)
    return small, plate, top, level, _above(small, level)


def search_input(
    frame: np.ndarray, factor: int, threshold: float
) -> tuple[np.ndarray, float, float, float, np.ndarray]:
    """The frame shrunk by ``factor`` (:func:`shrink`), its plate and sphere levels (:func:`levels`), the level the
    fraction ``threshold`` of the way between them, and the mask (uint8) of the shrunk pixels above it: the input of
    the fast method's candidate search. For a camera's integer frames all of them come from one compiled call, which
    takes the GIL once instead of three times (numba's dispatch holds it)."""
    if frame.dtype.kind == "u":
        return _integer_search_input(frame, factor, threshold)
    small = shrink(frame, factor)
    plate, top = levels(small)
    level = plate + threshold * (top - plate)
    return small, plate, top, level, _above(small, level)


@functools.cache
def saturation(dtype: np.dtype) -> float:
    """The level at which a sensor of this pixel type saturates: the integer type's maximum (inf for floats)."""
    return float(np.iinfo(dtype).max) if dtype.kind in "ui" else np.inf


TOP_PERCENTILE = 99.9
"""A response map's level taken as the spheres' peak (:func:`response_peaks`): a high percentile rather than the
maximum, which a cap at the frame's edge mirrored by a smoothing, or a glint, would set far above the spheres'
peaks; 0.1 % of a frame lies within the peak of one sphere."""


def response_peaks(
    response: np.ndarray, kernel: np.ndarray, threshold: float, separation: float, factor: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Full-frame (x, y) of the local maxima of a map of the frame shrunk by ``factor`` (a smoothed frame, a matched
    filter's response), at least ``separation`` (shrunk px) apart and above the fraction ``threshold`` of the way
    from its median to its :data:`TOP_PERCENTILE` th percentile (:func:`peaks`); None for a flat map.
    ``kernel`` is the separation disk (:func:`separation_kernel`)."""
    middle, top = percentiles(response, (50.0, TOP_PERCENTILE))
    if not top > middle:
        return None
    dilated = cv2.dilate(response, kernel)
    return peaks(response, dilated, middle + threshold * (top - middle), separation, factor)


def separation_kernel(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


@numba.njit(nogil=True, cache=True)
def drop_duplicates(x, y, ep, keep, radius):  # pragma: no cover - compiled
    """Of two kept centres closer than ``radius`` (two starts on one sphere), unmark the one with the larger ``ep``
    in ``keep``."""
    kept = np.flatnonzero(keep)
    if kept.shape[0] < 2:
        return
    starts, near = neighbours(x[kept], y[kept], radius)
    for a in range(kept.shape[0]):
        for i in range(starts[a], starts[a + 1]):
            b = near[i]
            if keep[kept[a]] and keep[kept[b]]:
                keep[kept[b] if ep[kept[b]] >= ep[kept[a]] else kept[a]] = False


@numba.njit(nogil=True, cache=True)
def disc_mean(image, cx, cy, reach):  # pragma: no cover - compiled
    """Mean of the pixels within ``reach`` of (cx, cy); −inf if none is in the frame."""
    height, width = image.shape
    total = 0.0
    count = 0
    for y in range(max(0, math.ceil(cy - reach)), min(height - 1, math.floor(cy + reach)) + 1):
        for x in range(max(0, math.ceil(cx - reach)), min(width - 1, math.floor(cx + reach)) + 1):
            if (x - cx) ** 2 + (y - cy) ** 2 <= reach * reach:
                total += image[y, x]
                count += 1
    return total / count if count else -np.inf
