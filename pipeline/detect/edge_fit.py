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
   half-length √(R² − d²) give the centre; two rounds bring the start within a small fraction of a pixel, where
   the Gauss–Newton steps converge. Where the chords bring two candidates within R of each other, one was pulled onto an
   overlapping neighbour's image: it goes back to its candidate and gets :data:`HELD_STEPS` more steps
   (:func:`keep_apart`). Caps of spheres whose centre lies beyond the frame's edge are added from the runs of
   bright pixels along the edge (:func:`border_caps`).
3. **Fit.** Each pixel is the plate B m(x, y) with the spheres near it composited over it from the farthest to the
   nearest, C ← A_n α_n + (1 − α_n) C, α the pixel-area average of I (the 2-D box of variance 1/12 px² per axis, to
   second order: α = I + (I″ + I′/r)/24), tabulated in r², A_n a sphere's peak and m the plate map of
   :func:`pipeline.detect.background.estimate_plate` (1 on an even plate). In the plane all spheres lie at one
   depth; with ``fit_size`` (out of the plane), the sphere with the larger image lies nearer the camera and hides
   the other where they overlap. For one sphere with its neighbours held, the pixel is
   E + T_a [A α + (B P + E_b)(1 − α)] (:func:`gather`): T_a and E the transmittance and light of the neighbours in
   front, P and E_b the plate seen through those behind and their light — for equally bright neighbours in one
   plane, A − (A − B m) Π (1 − α_n).
   Each Gauss–Newton step gathers every sphere's annulus with its neighbours at their centres, sizes and peaks as
   they stand, those that stepped already in this sweep at their new ones (Gauss–Seidel), then solves the normal
   equations of its centre, its peak A and its local plate level B (which absorbs slow illumination gradients) —
   and, with ``fit_size``, of its apparent radius, about which its annulus is then taken. Steps are clipped to 1 px;
   all but the last two use about :data:`COARSE_ROWS` rows, and the last two every ``fast_last_stride``-th (the
   accuracy knob; two, because a single step from the centre that a subset of rows gave keeps that subset's
   preference for one axis: the detections of a transposed frame were not the transposed detections), and the last
   narrows the annulus to :data:`FINE_HALF_WIDTH_PX` about a centre that is already close. Every step after the
   first weighs each pixel by Huber's weight, so that light the model lacks pulls little (:data:`HUBER_NOISES`).
   A cap, a sphere whose
   centre lies beyond the frame's edge, shows too little of itself to tell its peak and plate level from its
   centre: it takes those of the nearest sphere wholly inside and fits its centre alone. A fit that failed
   from its chord start (in a cluster of overlapping projections a chord may cross other spheres' edges)
   starts again from its candidate.
4. **Hidden spheres.** A sphere whose projection overlaps another's beyond what the candidates separate leaves light
   the fit cannot explain: in the annulus of the sphere that hides it (:func:`overlap_starts`) and in the shrunk
   frame beyond every fitted disk (:func:`uncovered_starts`). A cap whose edge shows a pixel or two beside a sphere
   that reaches the frame's edge leaves light along the border line (:func:`edge_light_starts`). Each such place
   becomes a start, and it and the spheres it reaches are fitted again; a start that does not fit as well as the
   frame's spheres (a cap: that does not make the spheres it reaches fit better) is dropped, and the spheres
   refitted beside it go back to their fits before.
5. **Uncertainty.** ``ep`` = √(σ̂² [(JᵀJ)⁻¹]_xx,yy averaged), σ̂² the residual variance over the annulus.

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import math
from collections import namedtuple

import cv2
import numba
import numpy as np

from pipeline.compiled import FASTMATH
from pipeline.detect.config import DetectConfig
from pipeline.detect.edge_model import (
    FIT_HALF_WIDTH_PX,
    SIZE_RANGE,
    annulus_buffers,
    bottom_first,
    gather,
    opacity_tables,
)
from pipeline.detect.frame_ops import (
    NOT_FOUND,
    TABLE_STEP_PX2,
    TRANSMITTANCE_REACH_PX,
    disc_mean,
    drop_duplicates,
    median,
    moments,
    neighbours,
    peaks,
    saturation,
    search_input,
    separation_kernel,
    shrink_factor,
)
from pipeline.detect.hidden import (
    HIDDEN_BETTER_FIT,
    HIDDEN_EP_FACTOR,
    HIDDEN_NOISE_FACTOR,
    border_caps,
    edge_light_starts,
    overlap_starts,
    reached,
    reached_by,
    uncovered_starts,
)
from pipeline.detect.locator import DETECTION_COLUMNS, Locator

FINE_HALF_WIDTH_PX = 1.5
"""Half width of the annulus of the last step, for a centre whose step before moved it less than
:data:`FINE_AFTER_STEP_PX`: it holds 94 % of the 2-px annulus's position information (for w = 1.5 px) in three
quarters of its pixels. The last step's annulus gives the estimate, so its σ is 1/√(that share) of the whole
annulus's: 1.03 × here, 1.12 × for a half width of 1 px (back-lit, φ = 0.80, 40 frames, D given: robust σ / CRLB
1.40 at 1 px, 1.28 at 1.5 px, 1.25 at 2 px, for 7 % and 21 % more time than at 1 px). A centre still further off (a
cap at the frame's edge, a start beside an overlapping neighbour) would see its edge leave so narrow an annulus, and
keeps the full one."""

FINE_AFTER_STEP_PX = 0.5

CHORD_TOLERANCE_RADII = 0.5
"""A chord longer or shorter than the circle's by more than this many R runs into an overlapping neighbour (less:
noise, a touching neighbour's glow, or a saturated sphere, whose half-level circle is wider than R)."""

MIN_ANNULUS_PIXELS = 10
"""A sphere with no more pixels of its annulus in the frame than this is not fitted (its normal equations hold
five unknowns at most)."""
CANDIDATE_DEPTH_RADII = 0.25
"""A candidate is a maximum of the distance transform at least this many R deep inside the thresholded light (a
quarter of a touching pair's saddle depth of 0.6 R)."""
HIDDEN_BRIGHT_MIDDLE = 0.75
"""A sphere found hidden must be brighter in its middle (within R/2) than its plate by this fraction of its
contrast: a fit that settles in a gap between spheres can match their edges, not their light."""
HELD_STEPS = np.int64(4)
"""Further Gauss–Newton steps for the spheres whose start went back to its candidate (:func:`keep_apart`); a numpy
integer (:mod:`pipeline.compiled`)."""

CAP_LEVELS_REACH_DIAMETERS = 2.0
"""A cap takes the peak and plate of the nearest sphere wholly inside the frame within this many D (none: it fits
its own)."""

COARSE_ROWS = 6
"""Every Gauss–Newton step but the last two uses about this many rows of the annulus, evenly spaced (every eighth
for D = 40.65 px, every third for 14 px): it need only bring the centre, peak and plate level close for the last
steps, which set the accuracy (the bench report's fast-method rows show what each choice costs)."""


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def _crossing(image, start, line, step, half, reach, along_rows):  # pragma: no cover - compiled
    """Where the profile along a row (``along_rows``) or column falls below ``half``, walking from ``start`` in
    direction ``step``; NOT_FOUND if it leaves the frame, starts below, or does not fall within ``reach`` pixels."""
    length = image.shape[1] if along_rows else image.shape[0]
    p = min(max(round(start), 0), length - 1)
    before = 0.0
    for k in range(reach):
        if p < 0 or p >= length:
            return NOT_FOUND
        v = (image[line, p] if along_rows else image[p, line]) - half
        if v < 0.0:
            if k == 0:
                return NOT_FOUND
            return (p - step) + step * before / (before - v)
        before = v
        p += step
    return NOT_FOUND


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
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
                    if forward > NOT_FOUND and backward > NOT_FOUND:
                        if abs(forward - backward - 2.0 * chord) < CHORD_TOLERANCE_RADII * radius:
                            total += 0.5 * (forward + backward)
                        elif abs(forward - chord - along) < abs(backward + chord - along):
                            total += forward - chord  # the far crossing belongs to an overlapping neighbour
                            both = False
                        else:
                            total += backward + chord
                            both = False
                        count += 1
                    elif forward > NOT_FOUND:
                        total += forward - chord
                        count += 1
                        both = False
                    elif backward > NOT_FOUND:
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


HUBER_NOISES = 1.5
"""In every Gauss–Newton step after the first, a pixel whose residual exceeds this many times the frame's typical
annulus noise (the median over the spheres of their RMS residual in the step before) pulls on the fit as one at
that limit would (Huber's M-estimator: P. J. Huber, Ann. Math. Statist. 35, 73 (1964)). Light the model lacks — a
cap beyond the frame's edge that was not found, a glint — then moves a sphere's centre far less; the typical
sphere, whose residuals are noise, keeps nearly all its weight (bench detect_noise: the RMS error over the CRLB at
φ = 0.80 falls from 1.77 to 1.38, the robust one stays at 1.3)."""


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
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
    limit,
    sums,
):
    # pragma: no cover - compiled
    """Fill ``sums`` with the normal equations of one sphere's annulus pixels (the first ``pixels`` of the buffers)
    for its (x, y, A, B, q), each pixel weighted by Huber's min(1, ``limit`` / |r|) (every pixel 1 for a ``limit`` of
    0): JᵀWJ's upper triangle row by row, then JᵀWr, then Σr² unweighted; the terms of q only ``with_size``
    (left at 0 otherwise: in the plane, 21 sums a pixel take a third longer than 15). One flat loop, its sums in the
    order of the pixels (:data:`pipeline.compiled.FASTMATH`).

    The model is the composite μ = E + T_a [A α + (B P + E_b)(1 − α)] (:func:`gather`): α the sphere's opacity, T_a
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
        squares += residual * residual
        # Huber's weight min(1, limit / |r|), as its square root on the residual and on the Jacobian.
        w = math.sqrt(limit / abs(residual)) if limit > 0.0 and abs(residual) > limit else 1.0
        residual *= w
        jx = -g * size * dx[j] * w
        jy = -g * size * dy[j] * w
        ja = front * (1.0 - t) * w
        jb = front * t * seen[j] * w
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
        if with_size:
            jq = 0.5 * g * r2 * w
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


@numba.njit(nogil=True, cache=True)
def fit_edges(image, model, fits, steps, active):  # pragma: no cover - compiled
    """``steps`` Gauss–Newton steps of every sphere's (x, y, A, B) on its edge annulus, in place in ``fits``
    (:data:`Fits`): ``ep`` gets each centre's standard error (inf where the normal equations are singular), ``noise``
    the RMS residual of its annulus. With ``model.fit_size`` (:data:`EdgeModel`), also q = (R / R_sphere)², so that
    each sphere's apparent radius may differ from R (out of the plane, the nearer spheres look larger; within
    ±10 %). Only the spheres marked ``active`` step; the others stay as they are and serve as neighbours. Every step
    after the first weighs the pixels by Huber's weight (:data:`HUBER_NOISES`).

    Each step gathers each sphere's annulus with its neighbours as they stand (:func:`gather`): those that have
    stepped already in this sweep at their new centres and peaks (Gauss–Seidel, in the order of the spheres; the
    neighbours' order in depth is taken at the sweep's start). A sweep that uses its neighbours' updates converges
    in fewer steps than block-Jacobi steps where touching neighbours pull on each other's edges. Each sphere's B
    scales the plate map, so a plate level varying slowly over the frame is absorbed too.
    """
    plate_map, fit_size, transparency, slope, radius, last_stride, clip = model
    xs, ys, peaks_, plates, sizes, ep, noise = fits
    count = xs.shape[0]
    scale = 1.0 / TABLE_STEP_PX2
    buffers = annulus_buffers(radius)
    dx, dy, value, cover, glow, seen, behind = buffers[:7]
    sums = np.zeros(21)
    unknowns = 5 if fit_size else 4
    normal = np.zeros((unknowns, unknowns))
    rhs = np.zeros(unknowns)
    lower = np.zeros((unknowns, unknowns))
    step = np.zeros(unknowns)
    column = np.zeros(unknowns)
    moved = np.full(count, np.inf)  # each centre's last step, px
    cap_count = 3 if fit_size else 2
    normal_cap = np.zeros((cap_count, cap_count))
    rhs_cap = np.zeros(cap_count)
    lower_cap = np.zeros((cap_count, cap_count))
    step_cap = np.zeros(cap_count)
    column_cap = np.zeros(cap_count)
    cap_unknowns = np.array([0, 1, 4])  # x, y and (with fit_size) the size
    coarse = max(1, round(2.0 * (radius + FIT_HALF_WIDTH_PX) / COARSE_ROWS))
    height, width = image.shape
    for step_index in range(steps):
        # All steps but the last two use about COARSE_ROWS rows: they need only bring the centres close.
        stride = coarse if step_index < steps - 2 else last_stride
        # A cap (a sphere whose centre lies beyond the frame's edge) shows too little of itself to tell its peak and
        # plate from its position: they are held at those of the nearest sphere wholly inside (the light may vary
        # over the frame).
        whole = (xs >= radius) & (xs <= width - 1 - radius) & (ys >= radius) & (ys <= height - 1 - radius)
        whole &= np.isfinite(peaks_) & np.isfinite(plates)
        largest = radius / math.sqrt(sizes.min())  # the largest apparent radius
        starts, near = neighbours(xs, ys, 2.0 * largest + FIT_HALF_WIDTH_PX + TRANSMITTANCE_REACH_PX[1])
        if fit_size:
            bottom_first(starts, near, sizes)
        limit = 0.0
        if step_index > 0:
            fitted = noise[np.isfinite(noise) & (noise > 0.0)]
            if fitted.shape[0]:
                limit = HUBER_NOISES * median(fitted)
        for m in range(count):
            if not active[m]:
                continue
            cx = xs[m]
            cy = ys[m]
            pixels, in_front = gather(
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
            if pixels <= MIN_ANNULUS_PIXELS:
                ep[m] = np.inf
                continue
            cap = cx < 0.0 or cx > width - 1 or cy < 0.0 or cy > height - 1
            if cap:
                nearest, closest = -1, CAP_LEVELS_REACH_DIAMETERS * 2.0 * radius
                for n in range(count):
                    if whole[n]:
                        distance = math.hypot(xs[n] - cx, ys[n] - cy)
                        if distance < closest:
                            nearest, closest = n, distance
                cap = nearest >= 0
                if cap:
                    peaks_[m] = peaks_[nearest]
                    plates[m] = plates[nearest]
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
                limit,
                sums,
            )
            k = 0
            for i in range(5):
                for j in range(i, 5):
                    if j < unknowns:
                        normal[i, j] = normal[j, i] = sums[k]
                    k += 1
            # Element by element: for an array assigned to a slice, numba compiles an error message, about 3 s
            # for each set of compiler flags among the kernels.
            for i in range(unknowns):
                rhs[i] = sums[15 + i]
            if cap:  # the centre alone (and the size): rows and columns of A and B taken out
                kept = cap_unknowns
                for i in range(cap_count):
                    rhs_cap[i] = rhs[kept[i]]
                    for j in range(cap_count):
                        normal_cap[i, j] = normal[kept[i], kept[j]]
                ok, inverse_xx, inverse_yy = _solve(normal_cap, rhs_cap, lower_cap, step_cap, column_cap)
                step[:] = 0.0
                for i in range(cap_count):
                    step[kept[i]] = step_cap[i]
            else:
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


EdgeModel = namedtuple("EdgeModel", ["plate_map", "fit_size", "transparency", "slope", "radius", "last_stride", "clip"])
"""What every sphere of a frame is fitted with: the plate's relative brightness per pixel
(:func:`pipeline.detect.background.estimate_plate`, or a 1 × 1 array of 1 for an even plate), whether each sphere's
apparent size is fitted, the tables of 1 − α and α′/r in r² (:func:`opacity_tables`), R (px), the last step's row
stride, and ``clip``, the sensor's saturation level (pixels at or above it are left out)."""

Fits = namedtuple("Fits", ["x", "y", "peak", "plate", "size", "ep", "noise"])
"""The spheres of a frame as the fit stands: centres (px), peaks A and plate levels B (DN), size parameters
q = (R / R_sphere)², standard errors ``ep`` (px; inf until fitted) and RMS residuals of the annulus (DN)."""

Search = namedtuple("Search", ["field", "dilated", "level", "separation", "factor", "small", "small_level"])
"""The candidate search on the frame shrunk by ``factor``: the distance transform of its pixels above the threshold
(``field``), its running maximum over the separation disk (``dilated``), the least peak height (``level``) and
separation (shrunk px) of a candidate, and the shrunk frame itself (``small``) with its threshold level
(``small_level``), where light no fit explains is looked for (:func:`uncovered_starts`)."""


@numba.njit(nogil=True, cache=True)
def _new_fits(x, y, top, plate):  # pragma: no cover - compiled
    """Fits started at (x, y) with peak ``top``, plate ``plate`` and the nominal size, not yet fitted."""
    count = x.shape[0]
    return Fits(
        x, y, np.full(count, top), np.full(count, plate), np.ones(count), np.full(count, np.inf), np.full(count, np.inf)
    )


@numba.njit(nogil=True, cache=True)
def _joined(fits, more):  # pragma: no cover - compiled
    """The fits of ``fits`` followed by those of ``more``."""
    return Fits(
        np.concatenate((fits.x, more.x)),
        np.concatenate((fits.y, more.y)),
        np.concatenate((fits.peak, more.peak)),
        np.concatenate((fits.plate, more.plate)),
        np.concatenate((fits.size, more.size)),
        np.concatenate((fits.ep, more.ep)),
        np.concatenate((fits.noise, more.noise)),
    )


@numba.njit(nogil=True, cache=True)
def _taken(fits, index):  # pragma: no cover - compiled
    """The fits at ``index``, copied."""
    return Fits(
        fits.x[index],
        fits.y[index],
        fits.peak[index],
        fits.plate[index],
        fits.size[index],
        fits.ep[index],
        fits.noise[index],
    )


@numba.njit(nogil=True, cache=True)
def _converged(fits, start_x, start_y, radius):  # pragma: no cover - compiled
    """Fits that are finite, not singular, brighter than their plate and within R/2 of their start."""
    x, y, peak, plates, ep = fits.x, fits.y, fits.peak, fits.plate, fits.ep
    keep = np.empty(x.shape[0], dtype=np.bool_)
    limit2 = (0.5 * radius) ** 2
    for m in range(x.shape[0]):
        finite = np.isfinite(x[m]) and np.isfinite(y[m]) and np.isfinite(ep[m]) and np.isfinite(peak[m])
        keep[m] = finite and np.isfinite(plates[m]) and peak[m] > plates[m]
        keep[m] = keep[m] and (x[m] - start_x[m]) ** 2 + (y[m] - start_y[m]) ** 2 < limit2
    return keep


@numba.njit(nogil=True, cache=True)
def _candidate_fits(image, model, search, plate, top, steps):  # pragma: no cover - compiled
    """The candidates (:func:`peaks` of the search), their chord starts, the caps at the frame's edge, and their
    edge fits: those whose start went back to its candidate (:func:`keep_apart`) with :data:`HELD_STEPS` more steps,
    those that failed from their chord start again from their candidate (in a cluster of overlapping projections
    the chords may cross other spheres' edges and start a fit on no sphere). Returns the fits that converged and
    their starts, and the number of starts."""
    radius = model.radius
    half = 0.5 * (plate + top)
    xs, ys = peaks(search.field, search.dilated, search.level, search.separation, search.factor)
    candidate_x, candidate_y = xs.copy(), ys.copy()
    chord_starts(image, xs, ys, half, radius, 2)
    held = keep_apart(xs, ys, candidate_x, candidate_y, radius)
    cap_x, cap_y = border_caps(image, xs, ys, candidate_x, candidate_y, half, radius)
    fits = _new_fits(np.concatenate((xs, cap_x)), np.concatenate((ys, cap_y)), top, plate)
    count = fits.x.shape[0]
    start_x = fits.x.copy()
    start_y = fits.y.copy()
    if count == 0:
        return fits, start_x, start_y, count
    fit_edges(image, model, fits, steps, np.ones(count, dtype=np.bool_))
    if held.any():
        # Those starts may lie a few pixels off, and steps are clipped to 1 px.
        fit_edges(image, model, fits, HELD_STEPS, np.concatenate((held, np.zeros(cap_x.shape[0], dtype=np.bool_))))
    keep = _converged(fits, start_x, start_y, radius)
    retry = np.zeros(count, dtype=np.bool_)
    x, y = fits.x, fits.y
    for m in range(xs.shape[0]):
        if not keep[m] and not held[m] and (x[m] - candidate_x[m]) ** 2 + (y[m] - candidate_y[m]) ** 2 > 1.0:
            retry[m] = True
            x[m] = start_x[m] = candidate_x[m]
            y[m] = start_y[m] = candidate_y[m]
            fits.peak[m] = top
            fits.plate[m] = plate
            fits.size[m] = 1.0
    if retry.any():
        fit_edges(image, model, fits, steps + HELD_STEPS, reached(x, y, retry, radius))
        keep = _converged(fits, start_x, start_y, radius)
    kept = np.flatnonzero(keep)
    return _taken(fits, kept), start_x[kept], start_y[kept], count


@numba.njit(nogil=True, cache=True)
def _hidden_kept(image, fits, settled, count, converged, radius):  # pragma: no cover - compiled
    """Which of the spheres found hidden (those after the first ``count`` of ``fits``) are kept: a hidden sphere
    must fit about as well as the frame's others (its ``ep`` is larger, part of its edge being hidden), its middle
    must be bright (a fit that settles in a gap between spheres can match their edges), or, in a cluster, it must
    make the spheres around it fit better than they did without it (``settled``, the fits before it joined). A cap
    beyond the frame's edge (:func:`edge_light_starts`) shows neither its middle nor enough of its edge for its
    residual and ``ep`` to compare (a sliver of a pixel or two is fitted on the few pixels the model lacks most): it
    must make the spheres it reaches fit better."""
    keep = converged
    typical_noise = median(settled.noise)
    typical_ep = median(settled.ep)
    x, y, noise = fits.x, fits.y, fits.noise
    height, width = image.shape
    for m in range(count, x.shape[0]):
        if x[m] < 0.0 or x[m] > width - 1 or y[m] < 0.0 or y[m] > height - 1:
            if not keep[m]:
                continue
        else:
            bright = disc_mean(image, x[m], y[m], 0.5 * radius) > fits.plate[m] + HIDDEN_BRIGHT_MIDDLE * (
                fits.peak[m] - fits.plate[m]
            )
            if not (keep[m] and bright):
                keep[m] = False
                continue
            if noise[m] <= HIDDEN_NOISE_FACTOR * typical_noise and fits.ep[m] <= HIDDEN_EP_FACTOR * typical_ep:
                continue
        before = after = 0.0
        for n in range(count):
            if reached_by(x, y, n, m, radius) and np.isfinite(noise[n]):
                before += settled.noise[n] ** 2
                after += noise[n] ** 2
        keep[m] = after < HIDDEN_BETTER_FIT * before
    return keep


@numba.njit(nogil=True, cache=True)
def _with_hidden(image, model, search, fits, start_x, start_y, plate, top, steps):  # pragma: no cover - compiled
    """The fits with the spheres found hidden (:func:`overlap_starts`, :func:`uncovered_starts`) fitted beside them,
    and which to keep. The hidden spheres and those whose annulus they reach are refitted; a hidden sphere found
    wanting (:func:`_hidden_kept`) is dropped, and the spheres refitted beside it, fitted against a sphere that is
    not there, go back to their fits before."""
    radius = model.radius
    count = fits.x.shape[0]
    keep = np.ones(count, dtype=np.bool_)
    hidden_x, hidden_y = overlap_starts(image, model.plate_map, fits, keep, radius, model.transparency, model.clip)
    chord_starts(image, hidden_x, hidden_y, 0.5 * (plate + top), radius, 2)
    uncovered_x, uncovered_y = uncovered_starts(
        search.small, search.small_level, search.factor, fits.x, fits.y, keep, hidden_x, hidden_y, radius
    )
    hidden_x = np.concatenate((hidden_x, uncovered_x))
    hidden_y = np.concatenate((hidden_y, uncovered_y))
    edge_x, edge_y = edge_light_starts(
        image, model.plate_map, fits, keep, radius, model.transparency, model.clip, hidden_x, hidden_y
    )
    hidden_x = np.concatenate((hidden_x, edge_x))
    hidden_y = np.concatenate((hidden_y, edge_y))
    if not hidden_x.shape[0]:
        return fits, keep
    settled = _taken(fits, np.arange(count))
    fits = _joined(fits, _new_fits(hidden_x, hidden_y, top, plate))
    start_x = np.concatenate((start_x, hidden_x))
    start_y = np.concatenate((start_y, hidden_y))
    new = np.concatenate((np.zeros(count, dtype=np.bool_), np.ones(hidden_x.shape[0], dtype=np.bool_)))
    fit_edges(image, model, fits, steps + HELD_STEPS, reached(fits.x, fits.y, new, radius))
    keep = _hidden_kept(image, fits, settled, count, _converged(fits, start_x, start_y, radius), radius)
    rejected = new & ~keep
    if rejected.any():
        spoiled = reached(fits.x, fits.y, rejected, radius)
        for m in range(count):
            if spoiled[m]:
                fits.x[m], fits.y[m], fits.peak[m], fits.plate[m] = (
                    settled.x[m],
                    settled.y[m],
                    settled.peak[m],
                    settled.plate[m],
                )
                fits.size[m], fits.ep[m], fits.noise[m], keep[m] = (
                    settled.size[m],
                    settled.ep[m],
                    settled.noise[m],
                    True,
                )
    return fits, keep


@numba.njit(nogil=True, cache=True)
def _rows(image, fits, keep, radius, area):  # pragma: no cover - compiled
    """Rows (x, y, mass, size, ecc, signal, ep) of the fits kept, of two closer than R (two starts on one sphere)
    the one with the smaller ``ep``, all finite."""
    drop_duplicates(fits.x, fits.y, fits.ep, keep, radius)
    kept = np.flatnonzero(keep)
    size, ecc = moments(image, fits.x[kept], fits.y[kept], fits.plate[kept], radius)
    table = np.empty((kept.shape[0], DETECTION_COLUMNS))
    rows = 0
    for j in range(kept.shape[0]):
        m = kept[j]
        signal = fits.peak[m] - fits.plate[m]
        row = (fits.x[m], fits.y[m], signal * area, size[j], ecc[j], signal, fits.ep[m])
        if np.isfinite(size[j]) and np.isfinite(ecc[j]):
            for k in range(DETECTION_COLUMNS):
                table[rows, k] = row[k]
            rows += 1
    return table[:rows]


@numba.njit(nogil=True, cache=True)
def refine(image, search, model, plate, top, steps, area):  # pragma: no cover - compiled
    """From the candidate search to the table of one frame: the fits of the candidates and the caps at the frame's
    edge (:func:`_candidate_fits`), then of the spheres found hidden beside them (:func:`_with_hidden`), and the
    rows (x, y, mass, size, ecc, signal, ep) of those that converged, all finite; ``area`` turns a signal into a
    mass.

    A fit is dropped if it is not finite, its normal equations were singular, its peak is not above its plate, or
    it moved more than R/2 from its start."""
    fits, start_x, start_y, starts = _candidate_fits(image, model, search, plate, top, steps)
    if starts == 0:
        return np.zeros((0, DETECTION_COLUMNS))
    fits, keep = _with_hidden(image, model, search, fits, start_x, start_y, plate, top, steps)
    return _rows(image, fits, keep, model.radius, area)


class FastLocator(Locator):
    """The fast method (module docstring) for the frames of one movie: tables and kernels are built once.

    Parameters
    ----------
    config
        The detection parameters: D and w of the ideal particle, the candidate search (``separation_diameters``,
        ``threshold``), the Gauss–Newton steps (``fast_steps``, the last on every ``fast_last_stride``-th row, the
        accuracy knob) and whether each sphere's apparent size is fitted (``fit_size``, for layers whose spheres move
        out of the focal plane).
    plate_map
        The plate's relative brightness per pixel of the frames to come
        (:func:`pipeline.detect.background.estimate_plate`), or None for an even plate.
    """

    def __init__(self, config: DetectConfig, plate_map: np.ndarray | None = None) -> None:
        super().__init__(config)
        self.radius = 0.5 * config.diameter_px
        self.plate_map = np.ones((1, 1)) if plate_map is None else np.ascontiguousarray(plate_map, dtype=np.float64)
        self.factor = shrink_factor(config.diameter_px)
        shrunk = config.diameter_px / self.factor
        self.shrunk_radius = 0.5 * shrunk
        self.separation = config.separation_diameters * shrunk
        self.kernel = separation_kernel(max(1, round(0.5 * self.separation)))
        self.transparency, self.slope = opacity_tables(self.radius, config.edge_width_px)
        # ∫ I 2πr dr = π R² + π³ w² / 12 (Sommerfeld's expansion of the tanh edge).
        self.area = math.pi * self.radius**2 + math.pi**3 * config.edge_width_px**2 / 12.0

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one grey frame as rows in the order of :data:`pipeline.detect.locator.COLUMNS`; all
        finite.

        The candidates are searched on the shrunk frame's distance transform (module docstring, step 1), whose
        peaks are taken in :func:`refine`, in the same compiled call as the fit."""
        small, plate, top, level, inside = search_input(frame, self.factor, self.config.threshold)
        if not top > plate:
            return np.zeros((0, DETECTION_COLUMNS))
        if self.plate_map.shape[0] > 1 and self.plate_map.shape != frame.shape:
            raise ValueError(f"a frame of {frame.shape} against a plate map of {self.plate_map.shape}")
        distance = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_5)
        dilated = cv2.dilate(distance, self.kernel)
        # One pixel type for the compiled fit, whatever the movie's: numba compiles the whole chain of kernels under
        # refine once per type of its arguments (the longest compilation of a fresh install), and float32 holds
        # every 8- and 16-bit value exactly. The shrunk frame is only compared with its level, so its type changes
        # nothing else.
        pixels = np.ascontiguousarray(frame, dtype=np.float32)
        search = Search(
            distance,
            dilated,
            CANDIDATE_DEPTH_RADII * self.shrunk_radius,
            self.separation,
            self.factor,
            np.ascontiguousarray(small, dtype=np.float32),
            level,
        )
        config = self.config
        model = EdgeModel(
            self.plate_map,
            config.fit_size,
            self.transparency,
            self.slope,
            self.radius,
            config.fast_last_stride,
            saturation(frame.dtype),
        )
        return refine(pixels, search, model, plate, top, config.fast_steps, self.area)
