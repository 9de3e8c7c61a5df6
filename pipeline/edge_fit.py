"""The fast detection method: each sphere's ideal-particle model fitted on its own edge, neighbours held fixed.

The ideal particle I(r) = [1 − tanh((r − R)/w)]/2 (the model of the authors' lab, see :mod:`pipeline.detect`) carries
all information about its centre in its edge: the Fisher information density ∝ (∂I/∂r)², 97.6 % of which lies within
|r − R| < 2 px for w = 1.5 px (77.5 % within 1 px). So each sphere is fitted on that annulus alone, a few hundred
pixels instead of the whole frame, and all the work is in compiled loops over them:

1. **Candidates** on the frame shrunk by an integer factor s = ⌊D/10⌋ (area averaging, so D/s ≈ 10 px) and
   thresholded at the fraction ``threshold`` of the way from the plate to the sphere level (the 5th and 99.5th
   percentiles of the shrunk frame): the local maxima of its distance transform, at least ``separation_diameters``
   · D apart. Each disk's maximum is at its centre, also where it touches or overlaps another: two projections
   0.8 D apart keep maxima of R, joined by a saddle of 0.6 R.
2. **Start** by chords: along three rows through the candidate, the two crossings of the half level lie
   symmetric about the centre's x (a chord's midpoint lies on the perpendicular through the centre whatever the row),
   likewise along columns for y; where the frame's edge or a touching neighbour hides one crossing, or an
   overlapping one moves it (the chord is not 2√(R² − d²) long), the crossing nearer the start and the known
   half-length √(R² − d²) give the centre. After two rounds the start lies a median 0.06 px from the centre
   (paper window, φ = 0.72). Where the chords bring two candidates within R of each other, one was pulled onto an
   overlapping neighbour's image: it goes back to its candidate and gets :data:`HELD_STEPS` more steps
   (:func:`keep_apart`). Caps of spheres whose centre lies beyond the frame's edge are added from the runs of
   bright pixels along the edge (:func:`border_caps`).
3. **Fit.** Each pixel is the plate B m(x, y) with the spheres near it composited over it from the farthest to the
   nearest, C ← A_n α_n + (1 − α_n) C, α the pixel-area average of I (the 2-D box of variance 1/12 px² per axis, to
   second order: α = I + (I″ + I′/r)/24), tabulated in r², A_n a sphere's peak and m the plate map of
   :func:`pipeline.detect.estimate_plate` (1 on an even plate). In the plane all spheres lie at one depth; with
   ``fit_size`` (out of the plane), the sphere with the larger image lies nearer the camera and hides the other
   where they overlap. For one sphere with its neighbours held, the pixel is E + T_a [A α + (B P + E_b)(1 − α)]
   (:func:`_gather`): T_a and E the transmittance and light of the neighbours in front, P and E_b the plate seen
   through those behind and their light — for equally bright neighbours in one plane, A − (A − B m) Π (1 − α_n).
   Each Gauss–Newton step gathers every sphere's annulus with its neighbours at their centres, sizes and peaks as
   they stand, those that stepped already in this sweep at their new ones (Gauss–Seidel), then solves the normal
   equations of its centre, its peak A and its local plate level B (which absorbs slow illumination gradients) —
   and, with ``fit_size``, of its apparent radius, about which its annulus is then taken. Steps are clipped to 1 px;
   all but the last use about :data:`COARSE_ROWS` rows, and the last every ``last_stride``-th (the accuracy knob)
   and narrows the annulus to :data:`FINE_HALF_WIDTH_PX` about a centre that is already close. A fit that failed
   from its chord start (in a cluster of overlapping projections a chord may cross other spheres' edges)
   starts again from its candidate.
4. **Hidden spheres.** A sphere whose projection overlaps another's beyond what the candidates separate leaves light
   the fit cannot explain: in the annulus of the sphere that hides it (:func:`overlap_starts`) and in the shrunk
   frame beyond every fitted disk (:func:`uncovered_starts`). Each such place becomes a start, and it and the spheres
   it reaches are fitted again; a start that does not fit as well as the frame's spheres is dropped, and the spheres
   refitted beside it go back to their fits before.
5. **Uncertainty.** ``ep`` = √(σ̂² [(JᵀJ)⁻¹]_xx,yy averaged), σ̂² the residual variance over the annulus.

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
FIT_HALF_WIDTH_PX = 2.0
"""Half width of the annulus |r − R| each sphere is fitted on in the Gauss–Newton steps but the last, and searched
for unexplained light (:func:`overlap_starts`)."""
FINE_HALF_WIDTH_PX = 1.0
FINE_AFTER_STEP_PX = 0.5
"""Half width of the annulus of the last step, for a centre whose step before moved it less than
:data:`FINE_AFTER_STEP_PX`: it holds 79 % of the 2-px annulus's position information (the error grew by 10–13 % on
the validation movies) in half its pixels. A centre still further off (a cap at the frame's edge, a start beside an
overlapping neighbour) would see its edge leave so narrow an annulus, and keeps the full one."""
TRANSMITTANCE_REACH_PX = (4.0, 5.0)
"""A sphere's opacity is taken as 1 inside R − 4 px and 0 beyond R + 5 px (0.995 and 0.0013 for w = 1.5 px)."""
CHORD_TOLERANCE_RADII = 0.5
"""A chord longer or shorter than the circle's by more than this many R runs into an overlapping neighbour (less:
noise, a touching neighbour's glow, or a saturated sphere, whose half-level circle is wider than R)."""
HELD_STEPS = 4
"""Further Gauss–Newton steps for the spheres whose start went back to its candidate (:func:`keep_apart`)."""
COARSE_ROWS = 6
"""Every Gauss–Newton step but the last uses about this many rows of the annulus, evenly spaced (every eighth for
D = 40.65 px, every third for 14 px): it need only bring the centre, peak and plate level close. With the
Gauss–Seidel sweeps, 6 rows rather than 9 gave 0.87 / 0.87 × the CRLB against 0.86 / 0.87 at φ = 0.72 (paper
window, D estimated), 0.92 / 0.92 at 0.80 either way, 1.77 / 1.77 against 1.72 / 1.72 out of the plane, 1.00 /
1.01 against 1.00 / 1.01 on the 14-px spheres of the wide view, and 4 % more frames per second on one thread."""
SIZE_RANGE = (1.0 / 1.1**2, 1.0 / 0.9**2)
"""Bounds of q = (R / R_sphere)²: apparent radii within ±10 % of R."""
MISFIT_FACTOR = 2.0
MISFIT_CONTRAST = 0.1
"""A fit whose annulus residual exceeds :data:`MISFIT_FACTOR` times the frame's median, or :data:`MISFIT_CONTRAST`
times its own contrast, is looked at for a hidden sphere."""
HIDDEN_NOISE_FACTOR = 6.0
HIDDEN_EP_FACTOR = 10.0
"""A sphere found hidden is kept if its annulus residual is at most :data:`HIDDEN_NOISE_FACTOR` times the frame's
median and its ``ep`` at most :data:`HIDDEN_EP_FACTOR` times the median ``ep``: part of its edge is hidden, and in a
cluster of overlapping projections out of the plane its neighbours' fits are still settling (at 4 and 3 times the
out-of-plane movie's recall was 0.986, at these 0.990; a start in a gap between spheres is told by its dark middle,
:func:`disc_mean`)."""
HIDDEN_BETTER_FIT = 0.8
"""A hidden sphere beyond those bounds is kept if, with it, the spheres whose annulus it reaches leave at most this
fraction of the squared residual they left without it: in a cluster its neighbours' fits improve with it (out of
the plane the recall rose from 0.990 to 0.993, the precision fell from 0.99981 to 0.9995)."""
LEVEL_QUANTILES = (0.05, 0.995)
"""The plate and sphere levels of a frame are these quantiles of its pixels (:func:`levels`)."""
NONE = -1.0e30
"""Marks a crossing not found (NaN tests do not survive fastmath)."""


def shrink_factor(diameter_px: float) -> int:
    """The integer factor by which candidates are searched on a shrunk frame: D/s ≈ 10 px."""
    return max(1, int(diameter_px // 10))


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
    order = np.argsort(-values, kind="mergesort")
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


@numba.njit(nogil=True, cache=True, fastmath=True)
def _crossing(image, start, line, step, half, reach, along_rows):  # pragma: no cover - compiled
    """Where the profile along a row (``along_rows``) or column falls below ``half``, walking from ``start`` in
    direction ``step``; NONE if it leaves the frame, starts below, or does not fall within ``reach`` pixels."""
    length = image.shape[1] if along_rows else image.shape[0]
    p = min(max(round(start), 0), length - 1)
    before = 0.0
    for k in range(reach):
        if p < 0 or p >= length:
            return NONE
        v = (image[line, p] if along_rows else image[p, line]) - half
        if v < 0.0:
            if k == 0:
                return NONE
            return (p - step) + step * before / (before - v)
        before = v
        p += step
    return NONE


@numba.njit(nogil=True, cache=True, fastmath=True)
def chord_starts(image, xs, ys, half, radius, rounds):  # pragma: no cover - compiled
    """Move each (x, y) to the centre given by the half-level crossings along rows and columns near it, for up to
    ``rounds`` rounds. A round in which every chord had both its crossings, a chord's length apart, ends it: their
    midpoints do not depend on the start, only the half-length √(R² − d²) that places a lone crossing does (on the
    paper window at φ = 0.72, half the spheres need no second round)."""
    height, width = image.shape
    reach = int(2.0 * radius) + 4
    offsets = (-0.15 * radius, 0.0, 0.15 * radius)
    for m in range(xs.shape[0]):
        for _ in range(rounds):
            both = True  # every chord so far had both its crossings
            for axis in range(2):
                along = xs[m] if axis == 0 else ys[m]
                across = ys[m] if axis == 0 else xs[m]
                lines = height if axis == 0 else width
                total = 0.0
                count = 0
                for offset in offsets:
                    line = round(across + offset)
                    if line < 0 or line >= lines:
                        both = False
                        continue
                    d = line - across
                    chord = math.sqrt(max(radius * radius - d * d, 0.0))
                    forward = _crossing(image, along, line, 1, half, reach, axis == 0)
                    backward = _crossing(image, along, line, -1, half, reach, axis == 0)
                    if forward > NONE and backward > NONE:
                        if abs(forward - backward - 2.0 * chord) < CHORD_TOLERANCE_RADII * radius:
                            total += 0.5 * (forward + backward)
                        elif abs(forward - chord - along) < abs(backward + chord - along):
                            total += forward - chord  # the far crossing belongs to an overlapping neighbour
                            both = False
                        else:
                            total += backward + chord
                            both = False
                        count += 1
                    elif forward > NONE:
                        total += forward - chord
                        count += 1
                        both = False
                    elif backward > NONE:
                        total += backward + chord
                        count += 1
                        both = False
                    else:
                        both = False
                if count:
                    if axis == 0:
                        xs[m] = total / count
                    else:
                        ys[m] = total / count
            if both:
                break


@numba.njit(nogil=True, cache=True)
def keep_apart(xs, ys, candidate_x, candidate_y, radius):  # pragma: no cover - compiled
    """Where the chords brought two candidates at least R/2 apart within R of each other (closer than any two
    spheres' projections come), one was pulled onto an overlapping neighbour's image: the one moved further goes back
    to its candidate. Returns which went back."""
    held = np.zeros(xs.shape[0], dtype=np.bool_)
    if xs.shape[0] < 2:
        return held
    starts, near = neighbours(xs, ys, radius)
    for a in range(xs.shape[0]):
        for i in range(starts[a], starts[a + 1]):
            b = near[i]
            if b < a or held[a] or held[b]:
                continue
            if (candidate_x[a] - candidate_x[b]) ** 2 + (candidate_y[a] - candidate_y[b]) ** 2 < (0.5 * radius) ** 2:
                continue  # two candidates on one sphere: the duplicate is dropped after the fit
            moved_a = (xs[a] - candidate_x[a]) ** 2 + (ys[a] - candidate_y[a]) ** 2
            moved_b = (xs[b] - candidate_x[b]) ** 2 + (ys[b] - candidate_y[b]) ** 2
            back = a if moved_a > moved_b else b
            xs[back] = candidate_x[back]
            ys[back] = candidate_y[back]
            held[back] = True
    return held


@numba.njit(nogil=True, cache=True)
def _solve(m, v, lower, x, column):  # pragma: no cover - compiled
    """Solve the symmetric positive system m x = v by Cholesky into ``x``; also the diagonal of m⁻¹ for the first two
    unknowns (x and y). ``lower`` (m's shape) and ``column`` (v's) are work space. Returns (ok, inverse_xx,
    inverse_yy)."""
    n = v.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = m[i, j]
            for k in range(j):
                s -= lower[i, k] * lower[j, k]
            if i == j:
                if not s > 1e-12 * abs(m[i, i]) or not s > 0.0:
                    return False, np.inf, np.inf
                lower[i, i] = math.sqrt(s)
            else:
                lower[i, j] = s / lower[j, j]
    for i in range(n):  # L z = v, z kept in x
        s = v[i]
        for k in range(i):
            s -= lower[i, k] * x[k]
        x[i] = s / lower[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ x = z
        s = x[i]
        for k in range(i + 1, n):
            s -= lower[k, i] * x[k]
        x[i] = s / lower[i, i]
    # Diagonal of m⁻¹ = L⁻ᵀ L⁻¹: the squared norm of column j of L⁻¹, by forward substitution of the unit vector.
    inverse_xx = inverse_yy = 0.0
    for j in range(2):
        total = 0.0
        for i in range(j, n):
            s = 1.0 if i == j else 0.0
            for k in range(j, i):
                s -= lower[i, k] * column[k]
            column[i] = s / lower[i, i]
            total += column[i] * column[i]
        if j == 0:
            inverse_xx = total
        else:
            inverse_yy = total
    return True, inverse_xx, inverse_yy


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
    order = np.argsort(cell, kind="mergesort")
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


@numba.njit(nogil=True, cache=True, fastmath=True)
def _normal_equations(
    dx,
    dy,
    value,
    cover,
    glow,
    in_front,
    seen,
    behind,
    pixels,
    peak,
    plate,
    size,
    with_size,
    transparency,
    slope,
    scale,
    sums,
):
    # pragma: no cover - compiled
    """Fill ``sums`` with the normal equations of one sphere's annulus pixels (the first ``pixels`` of the buffers)
    for its (x, y, A, B, q): JᵀJ's upper triangle row by row, then Jᵀr, then Σr²; the terms of q only ``with_size``
    (left at 0 otherwise: in the plane, 21 sums a pixel take a third longer than 15). One flat loop, so that it
    compiles to vector code.

    The model is the composite μ = E + T_a [A α + (B P + E_b)(1 − α)] (:func:`_gather`): α the sphere's opacity, T_a
    and E the transmittance and light of the neighbours in front of it (``cover``, ``glow``), P the plate's relative
    brightness seen through the neighbours behind it and E_b their light (``seen``, ``behind``). The sphere's profile
    is the table's at ρ = √q r (q = (R/R_sphere)² = ``size``), so ∂μ/∂x = −c T_a q (α′/ρ)(ρ) (x − x_c) and
    ∂μ/∂q = c T_a (α′/ρ)(ρ) r² / 2, c = A − B P − E_b; ∂μ/∂A = T_a α, ∂μ/∂B = T_a (1 − α) P."""
    s00 = s01 = s02 = s03 = s04 = s11 = s12 = s13 = s14 = s22 = s23 = s24 = s33 = s34 = s44 = 0.0
    v0 = v1 = v2 = v3 = v4 = squares = 0.0
    for j in range(pixels):
        r2 = dx[j] * dx[j] + dy[j] * dy[j]
        u = r2 * size * scale
        i = int(u)
        f = u - i
        front = cover[j] if in_front else 1.0
        t = transparency[i] + (transparency[i + 1] - transparency[i]) * f
        contrast = peak - plate * seen[j] - behind[j]
        g = contrast * front * (slope[i] + (slope[i + 1] - slope[i]) * f)
        residual = value[j] - (glow[j] if in_front else 0.0) - front * (peak - contrast * t)
        jx = -g * size * dx[j]
        jy = -g * size * dy[j]
        ja = front * (1.0 - t)
        jb = front * t * seen[j]
        s00 += jx * jx
        s01 += jx * jy
        s02 += jx * ja
        s03 += jx * jb
        s11 += jy * jy
        s12 += jy * ja
        s13 += jy * jb
        s22 += ja * ja
        s23 += ja * jb
        s33 += jb * jb
        v0 += jx * residual
        v1 += jy * residual
        v2 += ja * residual
        v3 += jb * residual
        squares += residual * residual
        if with_size:
            jq = 0.5 * g * r2
            s04 += jx * jq
            s14 += jy * jq
            s24 += ja * jq
            s34 += jb * jq
            s44 += jq * jq
            v4 += jq * residual
    sums[0] = s00
    sums[1] = s01
    sums[2] = s02
    sums[3] = s03
    sums[4] = s04
    sums[5] = s11
    sums[6] = s12
    sums[7] = s13
    sums[8] = s14
    sums[9] = s22
    sums[10] = s23
    sums[11] = s24
    sums[12] = s33
    sums[13] = s34
    sums[14] = s44
    sums[15] = v0
    sums[16] = v1
    sums[17] = v2
    sums[18] = v3
    sums[19] = v4
    sums[20] = squares


@numba.njit(nogil=True, cache=True, fastmath=True)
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


@numba.njit(nogil=True, cache=True, fastmath=True)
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
def _buffers(radius):  # pragma: no cover - compiled
    """Work arrays for :func:`_gather`: per annulus pixel its offsets (dx, dy), value, and the composite of its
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
def _gather(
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


@numba.njit(nogil=True, cache=True)
def fit_edges(image, model, xs, ys, peaks_, plates, sizes, steps, active, ep, noise):  # pragma: no cover - compiled
    """``steps`` Gauss–Newton steps of every sphere's (x, y, A, B) on its edge annulus, in place; ``ep`` gets each
    centre's standard error (inf where the normal equations are singular), ``noise`` the RMS residual of its
    annulus. With ``fit_size``, also q = (R / R_sphere)² (``sizes``), so that each sphere's apparent radius may
    differ from R (out of the plane, the nearer spheres look larger; within ±10 %). Only the spheres marked
    ``active`` step; the others stay as they are and serve as neighbours.

    ``transparency`` and ``slope`` tabulate 1 − α and α′/r in r² (:func:`opacity_tables`); each step gathers each
    sphere's annulus with its neighbours as they stand (:func:`_gather`): those that have stepped already in this
    sweep at their new centres and peaks (Gauss–Seidel, in the order of the spheres; the neighbours' order in depth
    is taken at the sweep's start). Against block-Jacobi steps (every neighbour as it stood before the sweep), the
    default two steps (the first then on nine rows) came from 0.99 / 0.97 to 0.92 / 0.92 × the CRLB at φ = 0.80
    (paper window, D estimated), from 1.93 / 1.91 to 1.72 / 1.72 out of the plane with ``fit_size`` and from 1.32
    to 1.00 on the wide view's 14-px spheres, and stayed within 1 % at φ = 0.50–0.72.
    ``plate_map`` is the plate's relative brightness per pixel (:func:`pipeline.detect.estimate_plate`), or a 1 × 1
    array for an even plate; each sphere's B then scales it. ``model`` holds what the frame's spheres share:
    (``plate_map``, ``fit_size``, ``transparency``, ``slope``, R, the last step's row stride, ``clip`` the saturation
    level).
    """
    plate_map, fit_size, transparency, slope, radius, last_stride, clip = model
    count = xs.shape[0]
    scale = 1.0 / TABLE_STEP_PX2
    buffers = _buffers(radius)
    dx, dy, value, cover, glow, seen, behind = buffers[:7]
    sums = np.zeros(21)
    unknowns = 5 if fit_size else 4
    normal = np.zeros((unknowns, unknowns))
    rhs = np.zeros(unknowns)
    lower = np.zeros((unknowns, unknowns))
    step = np.zeros(unknowns)
    column = np.zeros(unknowns)
    moved = np.full(count, np.inf)  # each centre's last step, px
    coarse = max(1, round(2.0 * (radius + FIT_HALF_WIDTH_PX) / COARSE_ROWS))
    for step_index in range(steps):
        # All steps but the last use about COARSE_ROWS rows: they need only bring the centres close.
        stride = coarse if step_index < steps - 1 else last_stride
        largest = radius / math.sqrt(sizes.min())  # the largest apparent radius
        starts, near = neighbours(xs, ys, 2.0 * largest + FIT_HALF_WIDTH_PX + TRANSMITTANCE_REACH_PX[1])
        if fit_size:
            bottom_first(starts, near, sizes)
        for m in range(count):
            if not active[m]:
                continue
            cx = xs[m]
            cy = ys[m]
            pixels, in_front = _gather(
                image,
                plate_map,
                m,
                xs,
                ys,
                sizes,
                peaks_,
                starts,
                near,
                radius,
                FINE_HALF_WIDTH_PX if step_index == steps - 1 and moved[m] < FINE_AFTER_STEP_PX else FIT_HALF_WIDTH_PX,
                transparency,
                stride,
                clip,
                buffers,
            )
            if pixels <= 10:
                ep[m] = np.inf
                continue
            peak = peaks_[m]
            plate = plates[m]
            _normal_equations(
                dx,
                dy,
                value,
                cover,
                glow,
                in_front,
                seen,
                behind,
                pixels,
                peak,
                plate,
                sizes[m],
                fit_size,
                transparency,
                slope,
                scale,
                sums,
            )
            k = 0
            for i in range(5):
                for j in range(i, 5):
                    if j < unknowns:
                        normal[i, j] = normal[j, i] = sums[k]
                    k += 1
            rhs[:] = sums[15 : 15 + unknowns]
            ok, inverse_xx, inverse_yy = _solve(normal, rhs, lower, step, column)
            ok = ok and np.all(np.isfinite(step)) and math.isfinite(inverse_xx + inverse_yy)
            if not ok:
                ep[m] = np.inf
                continue
            xs[m] = cx + min(max(step[0], -1.0), 1.0)
            ys[m] = cy + min(max(step[1], -1.0), 1.0)
            moved[m] = math.hypot(xs[m] - cx, ys[m] - cy)
            peaks_[m] += step[2]
            plates[m] += step[3]
            if fit_size:
                sizes[m] = min(max(sizes[m] + step[4], SIZE_RANGE[0]), SIZE_RANGE[1])
            noise[m] = math.sqrt(sums[20] / (pixels - unknowns))
            ep[m] = noise[m] * math.sqrt(0.5 * (inverse_xx + inverse_yy))


@numba.njit(nogil=True, cache=True, fastmath=True)
def moments(image, xs, ys, plates, radius):  # pragma: no cover - compiled
    """Radius of gyration and eccentricity of the plate-subtracted brightness (clipped at 0) within ``radius``,
    from every other row and column: descriptive columns, which a quarter of the pixels gives closely enough (on the
    paper window at φ = 0.72, the size within 0.5 % of all pixels' and the eccentricity, about 0.004 for these round
    images, within 0.003). Each row is taken between its ends on the circle, so that no pixel is tested."""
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


@numba.njit(nogil=True, cache=True, fastmath=True)
def border_caps(image, xs, ys, half, radius):  # pragma: no cover - compiled
    """Centres of spheres beyond the frame's edge whose caps show on it and that no (x, y) accounts for.

    Along each of the frame's four border lines, a run above ``half`` of half-length L is the chord of a circle of
    radius R at depth √(R² − L²) from the line, inside or outside the frame; a run with no centre near either place is
    a cap of a sphere outside. Runs reaching a corner or longer than a diameter (touching caps) are left out.
    """
    height, width = image.shape
    found_x = []
    found_y = []
    tolerance2 = (0.5 * radius) ** 2
    for side in range(4):
        length = width if side < 2 else height
        start = NONE
        before = 0.0
        for p in range(length):
            if side == 0:
                v = image[0, p] - half
            elif side == 1:
                v = image[height - 1, p] - half
            elif side == 2:
                v = image[p, 0] - half
            else:
                v = image[p, width - 1] - half
            if v >= 0.0 and before < 0.0 and p > 0:
                start = (p - 1) + before / (before - v)
            elif v < 0.0 and before >= 0.0 and p > 0 and start > NONE:
                end = (p - 1) + before / (before - v)
                chord = 0.5 * (end - start)
                if 0.0 < chord <= radius:
                    middle = 0.5 * (start + end)
                    depth = math.sqrt(radius * radius - chord * chord)
                    for inward in (depth, -depth):
                        if side == 0:
                            cx, cy = middle, inward
                        elif side == 1:
                            cx, cy = middle, height - 1 - inward
                        elif side == 2:
                            cx, cy = inward, middle
                        else:
                            cx, cy = width - 1 - inward, middle
                        known = False
                        for m in range(xs.shape[0]):
                            if (xs[m] - cx) ** 2 + (ys[m] - cy) ** 2 < tolerance2:
                                known = True
                                break
                        if known:
                            break
                    else:
                        found_x.append(cx)
                        found_y.append(cy)
                start = NONE
            before = v
    return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)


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
    """:meth:`EdgeFitLocator.search_input` of an unsigned-integer frame, in one compiled call."""
    small = np.empty((frame.shape[0] // factor, frame.shape[1] // factor), dtype=frame.dtype)
    _block_means(frame, factor, small, True)
    plate, top = _histogram_levels(small, LEVEL_QUANTILES[0], LEVEL_QUANTILES[1])
    level = plate + threshold * (top - plate)
    return small, plate, top, level, _above(small, level)


@functools.cache
def _saturation(dtype: np.dtype) -> float:
    """The level at which a sensor of this pixel type saturates: the integer type's maximum (inf for floats)."""
    return float(np.iinfo(dtype).max) if dtype.kind in "ui" else np.inf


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
def _converged(x, y, peak, plates, ep, start_x, start_y, radius):  # pragma: no cover - compiled
    """Fits that are finite, not singular, brighter than their plate and within R/2 of their start."""
    keep = np.empty(x.shape[0], dtype=np.bool_)
    limit2 = (0.5 * radius) ** 2
    for m in range(x.shape[0]):
        finite = np.isfinite(x[m]) and np.isfinite(y[m]) and np.isfinite(ep[m]) and np.isfinite(peak[m])
        keep[m] = finite and np.isfinite(plates[m]) and peak[m] > plates[m]
        keep[m] = keep[m] and (x[m] - start_x[m]) ** 2 + (y[m] - start_y[m]) ** 2 < limit2
    return keep


@numba.njit(nogil=True, cache=True)
def overlap_starts(image, plate_map, x, y, peak, plates, sizes, noise, keep, radius, transparency, clip):
    # pragma: no cover - compiled
    """Starts for spheres hidden in another's blob (overlapping projections, which give one candidate).

    A fit whose annulus residual is large (:data:`MISFIT_FACTOR`, :data:`MISFIT_CONTRAST`) has unmodelled light:
    the pixels of its annulus brighter than the model of it and its neighbours by half its contrast lie towards the
    hidden sphere, whose start is put 0.9 D from the centre in their mean direction (projections overlap down to
    ≈ 0.8 D), unless a known sphere lies within 0.7 D of it or it lies within R/2 of the frame's edge."""
    kept = np.flatnonzero(keep)
    found_x = []
    found_y = []
    if kept.shape[0] == 0:
        return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)
    typical = np.median(noise[kept])
    height, width = image.shape
    hi = radius + FIT_HALF_WIDTH_PX
    outer = radius + TRANSMITTANCE_REACH_PX[1]
    scale = 1.0 / TABLE_STEP_PX2
    buffers = _buffers(radius)
    dx, dy, value, cover, glow, seen, behind = buffers[:7]
    starts = np.zeros(1, dtype=np.int64)
    near = np.zeros(0, dtype=np.int64)
    have_neighbours = False
    for m in kept:
        contrast = peak[m] - plates[m]
        if not (noise[m] > MISFIT_FACTOR * typical or noise[m] > MISFIT_CONTRAST * contrast):
            continue
        if not have_neighbours:  # found once, for the first misfit of the frame
            starts, near = neighbours(x, y, hi + outer)
            bottom_first(starts, near, sizes)
            have_neighbours = True
        pixels, in_front = _gather(
            image,
            plate_map,
            m,
            x,
            y,
            sizes,
            peak,
            starts,
            near,
            radius,
            FIT_HALF_WIDTH_PX,
            transparency,
            1,
            clip,
            buffers,
        )
        sx = sy = 0.0
        count = 0
        for j in range(pixels):
            u = (dx[j] * dx[j] + dy[j] * dy[j]) * sizes[m] * scale
            i = int(u)
            own = transparency[i] + (transparency[i + 1] - transparency[i]) * (u - i)
            model = peak[m] - (peak[m] - plates[m] * seen[j] - behind[j]) * own
            if in_front:
                model = glow[j] + cover[j] * model
            if value[j] - model > 0.5 * contrast:
                sx += dx[j]
                sy += dy[j]
                count += 1
        length = math.sqrt(sx * sx + sy * sy)
        if count < 10 or length <= 0.0:
            continue
        cx = x[m] + 1.8 * radius * sx / length
        cy = y[m] + 1.8 * radius * sy / length
        margin = 0.5 * radius
        if not (margin <= cx <= width - 1 - margin and margin <= cy <= height - 1 - margin):
            continue  # most often light from beyond the frame's edge, a cap rather than a hidden sphere
        # A hidden sphere lies at least ≈ 0.8 D from every other; a start near a known sphere is that sphere's light.
        known = False
        for n in range(x.shape[0]):
            if n != m and (x[n] - cx) ** 2 + (y[n] - cy) ** 2 < (1.4 * radius) ** 2:
                known = True
                break
        for n in range(len(found_x)):
            if (found_x[n] - cx) ** 2 + (found_y[n] - cy) ** 2 < (1.4 * radius) ** 2:
                known = True
                break
        if not known:
            found_x.append(cx)
            found_y.append(cy)
    return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)


@numba.njit(nogil=True, cache=True)
def uncovered_starts(small, level, factor, x, y, keep, taken_x, taken_y, radius):  # pragma: no cover - compiled
    """Starts for spheres whose light no kept fit explains, from the shrunk frame ``small`` (blocks of ``factor``
    px): its pixels above ``level`` farther than R + 1 px from every kept centre are light no fit accounts for. The
    one deepest inside such light (its distance to the nearest pixel that is not, at least R/4) is a start, and so on
    down, none within 0.6 D of another or of a start already ``taken``, nor within R/2 of the frame's edge (caps
    beyond the edge are :func:`border_caps`'). A start within 0.9 D of a kept centre lies on the visible part of a
    sphere that centre's sphere partly hides: it moves out to 0.9 D along the line between them (projections overlap
    down to ≈ 0.8 D), and is dropped if it then lies within 0.7 D of a kept centre.

    In a cluster of overlapping projections a sphere may get no candidate of its own (the distance transform of the
    union of its disks peaks between them); the fits of the others uncover it."""
    height, width = small.shape
    offset = 0.5 * (factor - 1)
    bright = small > level
    cut = (radius + 1.0) / factor
    cut2 = cut * cut
    kept = np.flatnonzero(keep)
    for m in kept:
        cx = (x[m] - offset) / factor
        cy = (y[m] - offset) / factor
        for row in range(max(0, math.ceil(cy - cut)), min(height - 1, math.floor(cy + cut)) + 1):
            for column in range(max(0, math.ceil(cx - cut)), min(width - 1, math.floor(cx + cut)) + 1):
                if (column - cx) ** 2 + (row - cy) ** 2 <= cut2:
                    bright[row, column] = False
    reach = int(radius / factor) + 2
    depth_rows = []
    depth_columns = []
    depths = []
    minimum = 0.25 * radius / factor
    for row in range(height):
        for column in range(width):
            if not bright[row, column]:
                continue
            nearest2 = float(reach * reach)
            for r in range(row - reach, row + reach + 1):
                for c in range(column - reach, column + reach + 1):
                    d2 = float((r - row) ** 2 + (c - column) ** 2)
                    if d2 < nearest2 and (r < 0 or r >= height or c < 0 or c >= width or not bright[r, c]):
                        nearest2 = d2
            depth = math.sqrt(nearest2)
            if depth >= minimum:
                depth_rows.append(row)
                depth_columns.append(column)
                depths.append(depth)
    found_x = []
    found_y = []
    if len(depths) == 0:
        return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)
    order = np.argsort(-np.array(depths))
    apart2 = (1.2 * radius) ** 2
    margin = 0.5 * radius
    full_height, full_width = height * factor, width * factor
    for k in order:
        px = depth_columns[k] * factor + offset
        py = depth_rows[k] * factor + offset
        nearest = -1
        nearest2 = (1.8 * radius) ** 2
        for m in kept:
            d2 = (x[m] - px) ** 2 + (y[m] - py) ** 2
            if d2 < nearest2:
                nearest = m
                nearest2 = d2
        if nearest >= 0:
            length = math.sqrt(nearest2)
            px = x[nearest] + 1.8 * radius * (px - x[nearest]) / length
            py = y[nearest] + 1.8 * radius * (py - y[nearest]) / length
        if not (margin <= px <= full_width - 1 - margin and margin <= py <= full_height - 1 - margin):
            continue
        close = False
        for m in kept:
            if (x[m] - px) ** 2 + (y[m] - py) ** 2 < (1.4 * radius) ** 2:
                close = True
                break
        for n in range(len(found_x)):
            if (found_x[n] - px) ** 2 + (found_y[n] - py) ** 2 < apart2:
                close = True
                break
        for n in range(taken_x.shape[0]):
            if (taken_x[n] - px) ** 2 + (taken_y[n] - py) ** 2 < apart2:
                close = True
                break
        if not close:
            found_x.append(px)
            found_y.append(py)
    return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)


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


@numba.njit(nogil=True, cache=True)
def _reached_by(x, y, m, h, radius):  # pragma: no cover - compiled
    """Whether sphere ``h`` reaches sphere ``m``'s annulus (with its neighbours' reach)."""
    return (x[m] - x[h]) ** 2 + (y[m] - y[h]) ** 2 < (2.0 * radius + FIT_HALF_WIDTH_PX + TRANSMITTANCE_REACH_PX[1]) ** 2


@numba.njit(nogil=True, cache=True)
def _reached(x, y, chosen, radius):  # pragma: no cover - compiled
    """The ``chosen`` spheres and those whose annulus one of them reaches (:func:`_reached_by`)."""
    reached = chosen.copy()
    picked = np.flatnonzero(chosen)
    for m in range(x.shape[0]):
        for h in picked:
            if _reached_by(x, y, m, h, radius):
                reached[m] = True
                break
    return reached


@numba.njit(nogil=True, cache=True)
def refine(
    image,
    small,
    level,
    factor,
    plate_map,
    search,
    plate,
    top,
    radius,
    transparency,
    slope,
    steps,
    last_stride,
    fit_size,
    area,
    clip,
):
    # pragma: no cover - compiled
    """From the candidate map to the table of one frame: the candidates (:func:`peaks` of ``search``, the tuple of
    its arguments but ``factor``), chord starts, caps at the frame's edge, the edge fit, the
    failed fits again from their candidates, a second fit with the spheres found hidden (:func:`overlap_starts`,
    :func:`uncovered_starts` on ``small``, the frame shrunk by ``factor``, above ``level``) if any, and the rows
    (x, y, mass, size, ecc, signal, ep) of the spheres that converged, all finite.

    A fit is dropped if it is not finite, its normal equations were singular, its peak is not above its plate, or
    it moved more than R/2 from its start; of two fits closer than R (two starts on one sphere), the one with the
    larger ``ep`` is dropped."""
    field, dilated, peak_level, separation = search
    xs, ys = peaks(field, dilated, peak_level, separation, factor)
    half = 0.5 * (plate + top)
    model = (plate_map, fit_size, transparency, slope, radius, last_stride, clip)
    candidate_x, candidate_y = xs.copy(), ys.copy()
    chord_starts(image, xs, ys, half, radius, 2)
    held = keep_apart(xs, ys, candidate_x, candidate_y, radius)
    cap_x, cap_y = border_caps(image, xs, ys, half, radius)
    count = xs.shape[0] + cap_x.shape[0]
    if count == 0:
        return np.zeros((0, 7))
    x = np.concatenate((xs, cap_x))
    y = np.concatenate((ys, cap_y))
    start_x = x.copy()
    start_y = y.copy()
    peak = np.full(count, top)
    plates = np.full(count, plate)
    ep = np.full(count, np.inf)
    noise = np.full(count, np.inf)
    sizes = np.ones(count)
    everyone = np.ones(count, dtype=np.bool_)
    fit_edges(image, model, x, y, peak, plates, sizes, steps, everyone, ep, noise)
    if held.any():
        # Those starts may lie a few pixels off, and steps are clipped to 1 px.
        slow = np.concatenate((held, np.zeros(cap_x.shape[0], dtype=np.bool_)))
        fit_edges(image, model, x, y, peak, plates, sizes, HELD_STEPS, slow, ep, noise)
    keep = _converged(x, y, peak, plates, ep, start_x, start_y, radius)
    # In a cluster of overlapping projections the chords may cross other spheres' edges and start a fit on no
    # sphere: such a fit that failed starts again from its candidate, with the spheres around it.
    retry = np.zeros(count, dtype=np.bool_)
    for m in range(xs.shape[0]):
        if not keep[m] and not held[m] and (x[m] - candidate_x[m]) ** 2 + (y[m] - candidate_y[m]) ** 2 > 1.0:
            retry[m] = True
            x[m] = start_x[m] = candidate_x[m]
            y[m] = start_y[m] = candidate_y[m]
            peak[m] = top
            plates[m] = plate
            sizes[m] = 1.0
    if retry.any():
        fit_edges(image, model, x, y, peak, plates, sizes, steps + HELD_STEPS, _reached(x, y, retry, radius), ep, noise)
        keep = _converged(x, y, peak, plates, ep, start_x, start_y, radius)
    # Only the fits kept serve as neighbours from here on (so all of them are kept, until the hidden spheres join).
    kept = np.flatnonzero(keep)
    x, y, start_x, start_y = x[kept], y[kept], start_x[kept], start_y[kept]
    peak, plates, sizes, ep, noise, keep = peak[kept], plates[kept], sizes[kept], ep[kept], noise[kept], keep[kept]
    count = kept.shape[0]
    hidden_x, hidden_y = overlap_starts(
        image, plate_map, x, y, peak, plates, sizes, noise, keep, radius, transparency, clip
    )
    chord_starts(image, hidden_x, hidden_y, half, radius, 2)
    uncovered_x, uncovered_y = uncovered_starts(small, level, factor, x, y, keep, hidden_x, hidden_y, radius)
    hidden_x = np.concatenate((hidden_x, uncovered_x))
    hidden_y = np.concatenate((hidden_y, uncovered_y))
    if hidden_x.shape[0]:
        extra = hidden_x.shape[0]
        settled = (x.copy(), y.copy(), peak.copy(), plates.copy(), sizes.copy(), ep.copy(), noise.copy())
        x = np.concatenate((x, hidden_x))
        y = np.concatenate((y, hidden_y))
        start_x = np.concatenate((start_x, hidden_x))
        start_y = np.concatenate((start_y, hidden_y))
        peak = np.concatenate((peak, np.full(extra, top)))
        plates = np.concatenate((plates, np.full(extra, plate)))
        typical_noise = np.median(noise)
        typical_ep = np.median(ep)
        sizes = np.concatenate((sizes, np.ones(extra)))
        ep = np.concatenate((ep, np.full(extra, np.inf)))
        noise = np.concatenate((noise, np.full(extra, np.inf)))
        # Refit the hidden spheres and those whose annulus they reach; the others are settled.
        new = np.concatenate((np.zeros(count, dtype=np.bool_), np.ones(extra, dtype=np.bool_)))
        near = _reached(x, y, new, radius)
        fit_edges(image, model, x, y, peak, plates, sizes, steps + HELD_STEPS, near, ep, noise)
        keep = _converged(x, y, peak, plates, ep, start_x, start_y, radius)
        # A hidden sphere must fit about as well as the frame's others (its ep is larger, part of its edge being
        # hidden); a start sent into a gap by light from elsewhere (a cap at the frame's edge, say) does not.
        # Its middle must be bright, too: a fit that settles in a gap between spheres can match their edges.
        # Or, in a cluster, it must make the spheres around it fit better than they did without it.
        for m in range(count, count + extra):
            if not (keep[m] and disc_mean(image, x[m], y[m], 0.5 * radius) > plates[m] + 0.75 * (peak[m] - plates[m])):
                keep[m] = False
                continue
            if noise[m] <= HIDDEN_NOISE_FACTOR * typical_noise and ep[m] <= HIDDEN_EP_FACTOR * typical_ep:
                continue
            before = after = 0.0
            for n in range(count):
                if _reached_by(x, y, n, m, radius) and np.isfinite(noise[n]):
                    before += settled[6][n] ** 2
                    after += noise[n] ** 2
            keep[m] = after < HIDDEN_BETTER_FIT * before
        # The spheres refitted beside a start found wanting were fitted against a sphere that is not there.
        rejected = new & ~keep
        if rejected.any():
            spoiled = _reached(x, y, rejected, radius)
            for m in range(count):
                if spoiled[m]:
                    x[m], y[m], peak[m], plates[m] = settled[0][m], settled[1][m], settled[2][m], settled[3][m]
                    sizes[m], ep[m], noise[m], keep[m] = settled[4][m], settled[5][m], settled[6][m], True
    drop_duplicates(x, y, ep, keep, radius)
    kept = np.flatnonzero(keep)
    size, ecc = moments(image, x[kept], y[kept], plates[kept], radius)
    table = np.empty((kept.shape[0], 7))
    rows = 0
    for j in range(kept.shape[0]):
        m = kept[j]
        signal = peak[m] - plates[m]
        row = (x[m], y[m], signal * area, size[j], ecc[j], signal, ep[m])
        if np.isfinite(size[j]) and np.isfinite(ecc[j]):
            for k in range(7):
                table[rows, k] = row[k]
            rows += 1
    return table[:rows]


class EdgeFitLocator:
    """The fast method (module docstring) for frames of one movie: tables and kernels are built once.

    Parameters
    ----------
    diameter_px, edge_width_px
        D and w of the ideal particle, px.
    separation_diameters, threshold
        Candidate search: closest allowed pair / D, fraction of the way from plate to sphere level.
    steps
        Gauss–Newton steps (2 reach ≈ 0.8 × the Cramér–Rao bound on the paper window with ``last_stride`` 1).
    last_stride
        The last step fits every this-many-th row of its annulus, the accuracy knob. On the paper window (D given)
        every second row gives 1.22 / 1.24 × the CRLB at φ = 0.72 and 1.33 / 1.33 at 0.80, every row 0.87 / 0.88 and
        0.98 / 0.97; every second row is 10–25 % faster on frames in memory.
    fit_size
        Fit each sphere's apparent radius too (for layers whose spheres move out of the focal plane).
    plate_map
        The plate's relative brightness per pixel of the frames to come (:func:`pipeline.detect.estimate_plate`), or
        None for an even plate.
    """

    def __init__(
        self,
        diameter_px: float,
        edge_width_px: float,
        separation_diameters: float,
        threshold: float,
        steps: int,
        last_stride: int,
        fit_size: bool,
        plate_map: np.ndarray | None = None,
    ) -> None:
        self.radius = 0.5 * diameter_px
        self.plate_map = np.ones((1, 1)) if plate_map is None else np.ascontiguousarray(plate_map, dtype=np.float64)
        self.factor = shrink_factor(diameter_px)
        shrunk = diameter_px / self.factor
        self.shrunk_radius = 0.5 * shrunk
        self.separation = separation_diameters * shrunk
        self.kernel = separation_kernel(max(1, round(0.5 * self.separation)))
        self.threshold = threshold
        self.steps = steps
        self.last_stride = last_stride
        self.fit_size = fit_size
        self.transparency, self.slope = opacity_tables(self.radius, edge_width_px)
        # ∫ I 2πr dr = π R² + π³ w² / 12 (Sommerfeld's expansion of the tanh edge).
        self.area = math.pi * self.radius**2 + math.pi**3 * edge_width_px**2 / 12.0

    def search_input(self, frame: np.ndarray) -> tuple[np.ndarray, float, float, float, np.ndarray]:
        """The frame shrunk by :attr:`factor` (:func:`shrink`), its plate and sphere levels (:func:`levels`), the
        threshold between them and the mask (uint8) of its pixels above it (module docstring, step 1). For the
        integer frames of a camera all of them come from one compiled call, which holds the GIL once instead of three
        times (numba's dispatch holds it): a frame on two threads then held it for 3.2 % of its time, against 5.0 %
        (py-spy)."""
        if frame.dtype.kind == "u":
            return _integer_search_input(frame, self.factor, self.threshold)
        small = shrink(frame, self.factor)
        plate, top = levels(small)
        level = plate + self.threshold * (top - plate)
        return small, plate, top, level, _above(small, level)

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one grey frame as rows (x, y, mass, size, ecc, signal, ep); all finite.

        The candidates are searched on the shrunk frame's distance transform (module docstring, step 1), whose
        peaks are taken in :func:`refine`, in the same compiled call as the fit."""
        small, plate, top, level, inside = self.search_input(frame)
        if not top > plate:
            return np.zeros((0, 7))
        if self.plate_map.shape[0] > 1 and self.plate_map.shape != frame.shape:
            raise ValueError(f"a frame of {frame.shape} against a plate map of {self.plate_map.shape}")
        distance = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_5)
        dilated = cv2.dilate(distance, self.kernel)
        return refine(
            frame,
            small,
            level,
            self.factor,
            self.plate_map,
            (distance, dilated, 0.25 * self.shrunk_radius, self.separation),
            plate,
            top,
            self.radius,
            self.transparency,
            self.slope,
            self.steps,
            self.last_stride,
            self.fit_size,
            self.area,
            _saturation(frame.dtype),
        )


__all__ = [
    "EdgeFitLocator",
    "border_caps",
    "chord_starts",
    "disc_mean",
    "drop_duplicates",
    "fit_edges",
    "levels",
    "moments",
    "neighbours",
    "opacity_tables",
    "overlap_starts",
    "peaks",
    "refine",
    "separation_kernel",
    "shrink",
    "shrink_factor",
    "transmittance",
]
