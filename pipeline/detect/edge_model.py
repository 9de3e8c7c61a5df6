"""The composite model of one sphere's edge annulus with its neighbours held where they are, shared by the fast
method's fit (:mod:`pipeline.detect.edge_fit`) and its search for hidden spheres (:mod:`pipeline.detect.hidden`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.compiled import FASTMATH
from pipeline.detect.frame_ops import TABLE_STEP_PX2, TRANSMITTANCE_REACH_PX

FIT_HALF_WIDTH_PX = 2.0
"""Half width of the annulus |r − R| each sphere is fitted on in the Gauss–Newton steps but the last, and searched
for unexplained light (:func:`overlap_starts`)."""

SIZE_RANGE = (1.0 / 1.1**2, 1.0 / 0.9**2)
"""Bounds of q = (R / R_sphere)²: apparent radii within ±10 % of R."""


def opacity_tables(radius_px: float, edge_width_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Tables in r² (from 0, step :data:`TABLE_STEP_PX2`, up to r = R + 6 px or more) of the transparency 1 − α of the
    pixel-averaged ideal particle, 0 inside R − 4 px and 1 beyond R + 5 px (:data:`TRANSMITTANCE_REACH_PX`), and of
    α′ / r."""
    inner, outer = TRANSMITTANCE_REACH_PX
    # Far enough for a neighbour's reach and for the annulus of a sphere fitted up to 10 % smaller (q ≤ 1/0.81).
    r2_end = max((radius_px + outer + 1.0) ** 2, SIZE_RANGE[1] * (radius_px + FIT_HALF_WIDTH_PX + 1.0) ** 2)
    r2 = np.arange(0.0, r2_end + 2 * TABLE_STEP_PX2, TABLE_STEP_PX2)
    r = np.sqrt(np.maximum(r2, 1e-12))
    scale = 2.0 / edge_width_px

    def pixel_average(r: np.ndarray) -> np.ndarray:
        # I = 1/(1 + e^u), u = 2 (r − R)/w: I′ = −(2/w) I (1 − I), I″ = (2/w)² I (1 − I)(1 − 2I).
        ideal = 1.0 / (1.0 + np.exp(scale * (r - radius_px)))
        first = -scale * ideal * (1.0 - ideal)
        second = scale**2 * ideal * (1.0 - ideal) * (1.0 - 2.0 * ideal)
        return ideal + (second + first / r) / 24.0

    step = 1e-4
    alpha = pixel_average(r)
    slope = (pixel_average(r + step) - pixel_average(r - step)) / (2.0 * step)
    transparency = np.where(r < radius_px - inner, 0.0, np.where(r > radius_px + outer, 1.0, 1.0 - alpha))
    return transparency, slope / r


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def _shade(dx, dy, through, light, first, last, x_offset, y_offset, size, amp, transparency, scale, end):
    # pragma: no cover - compiled
    """Composite a neighbour over buffer pixels ``first`` … ``last`` − 1: ``light`` ← A_n α_n + (1 − α_n) ``light``
    and ``through`` ← (1 − α_n) ``through``; the neighbour sits at (``x_offset``, ``y_offset``) from this sphere
    with size parameter ``size`` and peak ``amp``, the table is 1 from index ``end`` on."""
    for j in range(first, last):
        ex = dx[j] - x_offset
        ey = dy[j] - y_offset
        u = min((ex * ex + ey * ey) * size * scale, end)
        i = int(u)
        t = transparency[i] + (transparency[i + 1] - transparency[i]) * (u - i)
        through[j] *= t
        light[j] = amp * (1.0 - t) + t * light[j]


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def _lens_rows(x_offset, y_offset, here, there):  # pragma: no cover - compiled
    """The y range (relative to this centre) of the intersection of the disc of radius ``here`` about this centre with
    the disc of radius ``there`` about a neighbour at (``x_offset``, ``y_offset``); top > bottom if they miss.

    The lens's extreme y are among the two points where the circles cross and the top and bottom of each disc that
    lies inside the other."""
    d = math.sqrt(x_offset * x_offset + y_offset * y_offset)
    if d >= here + there:
        return 1.0, -1.0
    if d + here <= there:
        return -here, here
    if d + there <= here:
        return y_offset - there, y_offset + there
    along = (d * d + here * here - there * there) / (2.0 * d)
    half = math.sqrt(max(here * here - along * along, 0.0))
    ux = x_offset / d
    uy = y_offset / d
    top = min(along * uy - half * ux, along * uy + half * ux)
    bottom = max(along * uy - half * ux, along * uy + half * ux)
    if x_offset * x_offset + (here + y_offset) ** 2 < there * there:
        top = -here
    if x_offset * x_offset + (here - y_offset) ** 2 < there * there:
        bottom = here
    if x_offset * x_offset + (y_offset - there) ** 2 < here * here:
        top = min(top, y_offset - there)
    if x_offset * x_offset + (y_offset + there) ** 2 < here * here:
        bottom = max(bottom, y_offset + there)
    return top, bottom


@numba.njit(nogil=True, cache=True)
def annulus_buffers(radius):  # pragma: no cover - compiled
    """Work arrays for :func:`gather`: per annulus pixel its offsets (dx, dy), value, and the composite of its
    neighbours (cover, glow, seen, behind); per row its offset and first pixel."""
    lo = radius / math.sqrt(SIZE_RANGE[1]) - FIT_HALF_WIDTH_PX
    hi = radius / math.sqrt(SIZE_RANGE[0]) + FIT_HALF_WIDTH_PX
    rows = int(2 * hi) + 3
    capacity = int(math.pi * ((hi + 1.5) ** 2 - max(lo - 1.5, 0.0) ** 2)) + 4 * rows
    return (
        np.empty(capacity),
        np.empty(capacity),
        np.empty(capacity),
        np.empty(capacity),
        np.empty(capacity),
        np.empty(capacity),
        np.empty(capacity),
        np.empty(rows),
        np.empty(rows + 1, dtype=np.int64),
    )


@numba.njit(nogil=True, cache=True)
def bottom_first(starts, near, sizes):  # pragma: no cover - compiled
    """Order each centre's neighbours (the CSR lists of :func:`neighbours`) from the farthest from the camera (the
    largest size parameter q, the smallest image) to the nearest, in place: the order in which they composite."""
    for m in range(starts.shape[0] - 1):
        for i in range(starts[m] + 1, starts[m + 1]):
            n = near[i]
            k = i
            while k > starts[m] and sizes[near[k - 1]] < sizes[n]:
                near[k] = near[k - 1]
                k -= 1
            near[k] = n


@numba.njit(nogil=True, cache=True)
def gather(
    image, plate_map, m, xs, ys, sizes, amps, starts, near, radius, half_width, transparency, stride, clip, buffers
):
    # pragma: no cover - compiled
    """Copy sphere ``m``'s annulus |r − R_m| ≤ ``half_width`` (R_m = R/√q its apparent radius; every ``stride``-th
    row; no pixel at or above ``clip``, the sensor's saturation, whose true value is unknown) into ``buffers``, with
    its neighbours (centres, size parameters q and peaks ``amps``) composited over the rows each can reach, in the
    order of ``near`` (:func:`bottom_first`). A neighbour with a larger image than this sphere's (a smaller q) lies
    nearer the camera and in front of it: their transmittance T_a and light E, composited over nothing, go to
    ``cover`` and ``glow``. The others lie behind it (all of them, in the plane): the plate's relative brightness from
    ``plate_map`` (1 where the map is 1 × 1) seen through them, P, goes to ``seen`` and their light E_b to
    ``behind`` — the pixel is E + T_a [A α + (B P + E_b)(1 − α)] with this sphere's opacity α. Returns the number of
    pixels and whether any neighbour lies in front (if none, ``cover`` and ``glow`` are left unset: T_a = 1 and
    E = 0)."""
    dx, dy, value, cover, glow, seen, behind, row_y, row_first = buffers
    textured = plate_map.shape[0] == image.shape[0] and plate_map.shape[1] == image.shape[1]
    height, width = image.shape
    own = radius / math.sqrt(sizes[m])
    lo = own - half_width
    hi = own + half_width
    lo2 = lo * lo
    hi2 = hi * hi
    scale = 1.0 / TABLE_STEP_PX2
    end = float(transparency.shape[0] - 2)
    cx = xs[m]
    cy = ys[m]
    pixels = 0
    row_count = 0
    for y in range(max(0, math.ceil(cy - hi)), min(height - 1, math.floor(cy + hi)) + 1, stride):
        yy = y - cy
        half = math.sqrt(max(hi2 - yy * yy, 0.0))
        x0 = max(0, math.ceil(cx - half))
        x1 = min(width - 1, math.floor(cx + half))
        if yy * yy < lo2:
            core = math.sqrt(lo2 - yy * yy)
            c0 = math.ceil(cx - core)
            c1 = math.floor(cx + core)
        else:
            c0 = x1 + 1
            c1 = x1
        row_y[row_count] = yy
        row_first[row_count] = pixels
        row_count += 1
        for segment in range(2):
            first = x0 if segment == 0 else max(c1 + 1, x0)
            last = min(c0 - 1, x1) if segment == 0 else x1
            for x in range(first, last + 1):
                if image[y, x] >= clip:
                    continue
                dx[pixels] = x - cx
                dy[pixels] = yy
                value[pixels] = image[y, x]
                seen[pixels] = plate_map[y, x] if textured else 1.0
                behind[pixels] = 0.0
                pixels += 1
    row_first[row_count] = pixels
    in_front = False
    for i in range(starts[m], starts[m + 1]):
        n = near[i]
        x_offset = xs[n] - cx
        y_offset = ys[n] - cy
        top, bottom = _lens_rows(x_offset, y_offset, hi, radius / math.sqrt(sizes[n]) + TRANSMITTANCE_REACH_PX[1])
        if top > bottom:
            continue
        k = 0
        while k < row_count and row_y[k] < top:
            k += 1
        first = row_first[k]
        while k < row_count and row_y[k] <= bottom:
            k += 1
        if sizes[n] < sizes[m]:
            if not in_front:
                cover[:pixels] = 1.0
                glow[:pixels] = 0.0
                in_front = True
            _shade(
                dx,
                dy,
                cover,
                glow,
                first,
                row_first[k],
                x_offset,
                y_offset,
                sizes[n],
                amps[n],
                transparency,
                scale,
                end,
            )
        else:
            _shade(
                dx,
                dy,
                seen,
                behind,
                first,
                row_first[k],
                x_offset,
                y_offset,
                sizes[n],
                amps[n],
                transparency,
                scale,
                end,
            )
    return pixels, in_front
