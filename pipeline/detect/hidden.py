"""The fast method's search for spheres its candidates miss: caps of spheres beyond the frame's edge, spheres whose
projection another's hides in part (out of the focal plane), and light no fitted sphere explains, in the frame and
along its border lines.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pipeline.compiled import FASTMATH
from pipeline.detect.edge_model import FIT_HALF_WIDTH_PX, annulus_buffers, bottom_first, gather
from pipeline.detect.frame_ops import NOT_FOUND, TABLE_STEP_PX2, TRANSMITTANCE_REACH_PX, median, neighbours

MISFIT_FACTOR = 2.0

MISFIT_CONTRAST = 0.1
"""A fit whose annulus residual exceeds :data:`MISFIT_FACTOR` times the frame's median, or :data:`MISFIT_CONTRAST`
times its own contrast, is looked at for a hidden sphere."""

HIDDEN_NOISE_FACTOR = 6.0

HIDDEN_EP_FACTOR = 10.0
"""A sphere found hidden is kept if its annulus residual is at most :data:`HIDDEN_NOISE_FACTOR` times the frame's
median and its ``ep`` at most :data:`HIDDEN_EP_FACTOR` times the median ``ep``: part of its edge is hidden, and in a
cluster of overlapping projections out of the plane its neighbours' fits are still settling, so the bounds are
wider than a sphere in full view would need (a start in a gap between spheres is told by its dark middle,
:func:`pipeline.detect.frame_ops.disc_mean`)."""

HIDDEN_BETTER_FIT = 0.8
"""A hidden sphere beyond those bounds is kept if, with it, the spheres whose annulus it reaches leave at most this
fraction of the squared residual they left without it: in a cluster its neighbours' fits improve with it."""


BORDER_START_RADII = 0.2
"""A candidate less than this (in R) inside the frame's border line, or beyond it, is a cap's (:func:`border_caps`):
the distance transform of a cap peaks on the line, and the candidates are found on the frame shrunk by a factor of
about D/10 px, whose pixel spans R/5."""

HIDDEN_START_RADII = 1.8
"""A hidden sphere's start lies 0.9 D (in radii, 1.8 R) from the sphere that hides it: projections overlap down to
about 0.8 D."""
KNOWN_SPHERE_RADII = 1.4
"""A start within 0.7 D (1.4 R) of a known sphere is that sphere's own light, not a hidden one."""
HIDDEN_APART_RADII = 1.2
"""Two starts for hidden spheres at least 0.6 D (1.2 R) apart, the closest separation of candidates."""
EVERY_ROW = np.int64(1)
"""The row stride of an annulus read whole (:func:`gather`); a numpy integer (:mod:`pipeline.compiled`)."""


@numba.njit(nogil=True, cache=True, inline="always")
def _from_line(side, x, y, height, width):  # pragma: no cover - compiled
    """How far (x, y) lies inside the frame from its top (``side`` 0), bottom (1), left (2) or right (3) line, px."""
    if side == 0:
        return y
    if side == 1:
        return height - 1 - y
    if side == 2:
        return x
    return width - 1 - x


@numba.njit(nogil=True, cache=True, inline="always")
def _line_pixel(side, p, height, width):  # pragma: no cover - compiled
    """The (x, y) pixel ``p`` along the frame's top (``side`` 0), bottom (1), left (2) or right (3) line."""
    if side == 0:
        return p, 0
    if side == 1:
        return p, height - 1
    if side == 2:
        return 0, p
    return width - 1, p


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def border_caps(image, xs, ys, candidate_x, candidate_y, half, radius):  # pragma: no cover - compiled
    """Centres of spheres beyond the frame's edge whose caps show on it and that no (x, y) accounts for.

    Along each of the frame's four border lines, a run above ``half`` of half-length L is the chord of a circle of
    radius R at depth √(R² − L²) from the line, inside or outside the frame; a run with no centre near either place is
    a cap of a sphere outside. Only a centre less than R from the line accounts for a run as its own chord: a sphere
    wholly inside that touches a cap beyond the edge lies near the cap's mirror image.
    Runs reaching a corner or longer than a diameter (touching caps) are left out. A start in ``xs``, ``ys`` within R
    of a cap's centre outside whose candidate (``candidate_x``, ``candidate_y``, where the chords started from) or
    itself lies on or beyond the line (:data:`BORDER_START_RADII`) is that cap's, and moves there (in place): the
    chords place a cap badly, each along its row or column through a centre that may be far off (they moved a cap's
    candidate on the line to 4.3 px inside it, where it was fitted as a second sphere beside the cap), or not at all
    where the cap touches the sphere inside it (no half-level crossing between them). A candidate on the line within
    R/2 of the centre inside still takes the run for its own chord: a cap less than R/2 deep stays where the
    chords left it.
    """
    height, width = image.shape
    found_x = []
    found_y = []
    tolerance2 = (0.5 * radius) ** 2
    for side in range(4):
        length = width if side < 2 else height
        start = NOT_FOUND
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
            elif v < 0.0 and before >= 0.0 and p > 0 and start > NOT_FOUND:
                end = (p - 1) + before / (before - v)
                chord = 0.5 * (end - start)
                if 0.0 < chord <= radius:
                    middle = 0.5 * (start + end)
                    depth = math.sqrt(radius * radius - chord * chord)
                    if side < 2:
                        inside_x = outside_x = middle
                        inside_y, outside_y = (depth, -depth) if side == 0 else (height - 1 - depth, height - 1 + depth)
                    else:
                        inside_y = outside_y = middle
                        inside_x, outside_x = (depth, -depth) if side == 2 else (width - 1 - depth, width - 1 + depth)
                    chord_of = False  # a centre inside that reaches the line: the run is its chord
                    beside = False  # a centre near the one outside: the cap is known
                    own = -1  # a candidate on or beyond the line near the centre outside: the cap's own
                    for m in range(xs.shape[0]):
                        reach = _from_line(side, xs[m], ys[m], height, width)
                        if abs(reach) < radius and (xs[m] - inside_x) ** 2 + (ys[m] - inside_y) ** 2 < tolerance2:
                            chord_of = True
                            break
                        off = (xs[m] - outside_x) ** 2 + (ys[m] - outside_y) ** 2
                        beside |= off < tolerance2
                        on_line = min(reach, _from_line(side, candidate_x[m], candidate_y[m], height, width))
                        if on_line < BORDER_START_RADII * radius and off < radius * radius:
                            own = m
                    if not chord_of:
                        if own >= 0:
                            xs[own] = outside_x
                            ys[own] = outside_y
                        elif not beside:
                            found_x.append(outside_x)
                            found_y.append(outside_y)
                start = NOT_FOUND
            before = v
    return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)


@numba.njit(nogil=True, cache=True)
def overlap_starts(image, plate_map, fits, keep, radius, transparency, clip):
    # pragma: no cover - compiled
    """Starts for spheres hidden in another's blob (overlapping projections, which give one candidate).

        A fit whose annulus residual is large (:data:`MISFIT_FACTOR`, :data:`MISFIT_CONTRAST`) has unmodelled light:
        the pixels of its annulus brighter than the model of it and its neighbours by half its contrast lie towards the
        hidden sphere, whose start is put 0.9 D from the centre in their mean direction (projections overlap down to
        ≈ 0.8 D), unless a known sphere lies within 0.7 D of it or it lies within R/2 of the frame's edge. ``fits`` are
    the frame's fits (:data:`pipeline.detect.edge_fit.Fits`), those marked ``keep`` the spheres known."""
    x, y, peak, plates, sizes, _, noise = fits
    kept = np.flatnonzero(keep)
    found_x = []
    found_y = []
    if kept.shape[0] == 0:
        return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)
    typical = median(noise[kept])
    height, width = image.shape
    hi = radius + FIT_HALF_WIDTH_PX
    outer = radius + TRANSMITTANCE_REACH_PX[1]
    scale = 1.0 / TABLE_STEP_PX2
    buffers = annulus_buffers(radius)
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
        pixels, in_front = gather(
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
            EVERY_ROW,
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
        cx = x[m] + HIDDEN_START_RADII * radius * sx / length
        cy = y[m] + HIDDEN_START_RADII * radius * sy / length
        margin = 0.5 * radius
        if not (margin <= cx <= width - 1 - margin and margin <= cy <= height - 1 - margin):
            continue  # most often light from beyond the frame's edge, a cap rather than a hidden sphere
        # A hidden sphere lies at least ≈ 0.8 D from every other; a start near a known sphere is that sphere's light.
        known = False
        for n in range(x.shape[0]):
            if n != m and (x[n] - cx) ** 2 + (y[n] - cy) ** 2 < (KNOWN_SPHERE_RADII * radius) ** 2:
                known = True
                break
        for n in range(len(found_x)):
            if (found_x[n] - cx) ** 2 + (found_y[n] - cy) ** 2 < (KNOWN_SPHERE_RADII * radius) ** 2:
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
    apart2 = (HIDDEN_APART_RADII * radius) ** 2
    margin = 0.5 * radius
    full_height, full_width = height * factor, width * factor
    for k in order:
        px = depth_columns[k] * factor + offset
        py = depth_rows[k] * factor + offset
        nearest = -1
        nearest2 = (HIDDEN_START_RADII * radius) ** 2
        for m in kept:
            d2 = (x[m] - px) ** 2 + (y[m] - py) ** 2
            if d2 < nearest2:
                nearest = m
                nearest2 = d2
        if nearest >= 0:
            length = math.sqrt(nearest2)
            px = x[nearest] + HIDDEN_START_RADII * radius * (px - x[nearest]) / length
            py = y[nearest] + HIDDEN_START_RADII * radius * (py - y[nearest]) / length
        if not (margin <= px <= full_width - 1 - margin and margin <= py <= full_height - 1 - margin):
            continue
        close = False
        for m in kept:
            if (x[m] - px) ** 2 + (y[m] - py) ** 2 < (KNOWN_SPHERE_RADII * radius) ** 2:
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


EDGE_LIGHT_CONTRAST = 0.25
"""Light along the frame's border line that the fits leave unexplained, above this fraction of the spheres' contrast
(and :data:`EDGE_LIGHT_NOISES` times their annulus residual), over at least :data:`EDGE_LIGHT_PIXELS` pixels, is a
cap's that the runs above the half level missed (:func:`edge_light_starts`)."""
EDGE_LIGHT_NOISES = 3.0
EDGE_LIGHT_PIXELS = 3
EDGE_LIGHT_THROUGH = 0.2
"""Pixels of the line whose light the fitted spheres let through less than this tell little of a cap's opacity."""
EDGE_LIGHT_OPACITY = 0.98
"""The most opacity a cap's start is placed by: one more opaque on the line lies deeper than the table resolves."""


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def edge_light_starts(image, plate_map, fits, keep, radius, transparency, clip, taken_x, taken_y):
    # pragma: no cover - compiled
    """Starts for caps beyond the frame's edge whose light along the border line no kept fit explains.

    :func:`border_caps` finds a cap by its run above the half level along the line, and takes a run for a sphere
    inside when that sphere reaches the line near the run. A cap whose edge shows a pixel or two beside such a
    sphere lifts its run, and is lost to it: left out of the model, its light pulls the sphere beside it by pixels,
    not hundredths. Here each line pixel is modelled as the kept fits composited over the plate of
    the nearest, B m, A_n α_n + (1 − α_n) C (:mod:`pipeline.detect.edge_fit`), and a run of light above it
    (:data:`EDGE_LIGHT_CONTRAST`, :data:`EDGE_LIGHT_NOISES`, :data:`EDGE_LIGHT_PIXELS`; none reaching the line's end)
    is a cap's. The light a cap adds is (A − B) α_cap T, T what the fits let through; so its largest opacity on the
    line, read back through the opacity table, gives how far beyond the line its centre lies, and the opacity-weighted
    mean of the run where it is clear (:data:`EDGE_LIGHT_THROUGH`) where along it. A start within 0.7 D of a kept
    centre, or within 0.6 D of a start ``taken`` already or of another, is left out."""
    x, y, peak, plates, sizes, _, noise = fits
    kept = np.flatnonzero(keep)
    found_x = []
    found_y = []
    if kept.shape[0] == 0:
        return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)
    height, width = image.shape
    textured = plate_map.shape[0] == height and plate_map.shape[1] == width
    contrast = median(peak[kept] - plates[kept])
    if not contrast > 0.0:
        return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)
    threshold = max(EDGE_LIGHT_CONTRAST * contrast, EDGE_LIGHT_NOISES * median(noise[kept]))
    scale = 1.0 / TABLE_STEP_PX2
    end = float(transparency.shape[0] - 2)
    reach = radius / math.sqrt(sizes[kept].min()) + TRANSMITTANCE_REACH_PX[1]
    known2 = (KNOWN_SPHERE_RADII * radius) ** 2
    apart2 = (HIDDEN_APART_RADII * radius) ** 2
    for side in range(4):
        length = width if side < 2 else height
        reaching = np.zeros(kept.shape[0], dtype=np.bool_)
        for k in range(kept.shape[0]):
            reaching[k] = abs(_from_line(side, x[kept[k]], y[kept[k]], height, width)) < reach
        near = kept[reaching]
        if near.shape[0] == 0:
            continue
        residual = np.zeros(length)
        through = np.ones(length)
        local = np.zeros(length)
        for p in range(length):
            px, py = _line_pixel(side, p, height, width)
            nearest = near[0]
            closest = np.inf
            for m in near:
                d2 = (x[m] - px) ** 2 + (y[m] - py) ** 2
                if d2 < closest:
                    nearest, closest = m, d2
            plate = plates[nearest] * (plate_map[py, px] if textured else 1.0)
            light = plate
            passed = 1.0
            for m in near:
                u = min(((x[m] - px) ** 2 + (y[m] - py) ** 2) * sizes[m] * scale, end)
                i = int(u)
                t = transparency[i] + (transparency[i + 1] - transparency[i]) * (u - i)
                light = peak[m] * (1.0 - t) + t * light
                passed *= t
            residual[p] = image[py, px] - light if image[py, px] < clip else 0.0
            through[p] = passed
            local[p] = peak[nearest] - plate
        p = 0
        while p < length:
            if residual[p] <= threshold:
                p += 1
                continue
            first = p
            while p < length and residual[p] > threshold:
                p += 1
            if first == 0 or p == length or p - first < EDGE_LIGHT_PIXELS:
                continue
            weight = along = opacity = 0.0
            for q in range(first, p):
                if through[q] < EDGE_LIGHT_THROUGH or not local[q] > 0.0:
                    continue
                a = min(residual[q] / (local[q] * through[q]), EDGE_LIGHT_OPACITY)
                weight += a
                along += a * q
                opacity = max(opacity, a)
            if weight <= 0.0:
                continue
            i = 0
            while i < transparency.shape[0] - 1 and transparency[i] < 1.0 - opacity:
                i += 1
            depth = math.sqrt(i * TABLE_STEP_PX2)
            middle = along / weight
            if side == 0:
                cx, cy = middle, -depth
            elif side == 1:
                cx, cy = middle, height - 1 + depth
            elif side == 2:
                cx, cy = -depth, middle
            else:
                cx, cy = width - 1 + depth, middle
            close = False
            for m in kept:
                close |= (x[m] - cx) ** 2 + (y[m] - cy) ** 2 < known2
            for n in range(taken_x.shape[0]):
                close |= (taken_x[n] - cx) ** 2 + (taken_y[n] - cy) ** 2 < apart2
            for n in range(len(found_x)):
                close |= (found_x[n] - cx) ** 2 + (found_y[n] - cy) ** 2 < apart2
            if not close:
                found_x.append(cx)
                found_y.append(cy)
    return np.array(found_x, dtype=np.float64), np.array(found_y, dtype=np.float64)


@numba.njit(nogil=True, cache=True)
def reached_by(x, y, m, h, radius):  # pragma: no cover - compiled
    """Whether sphere ``h`` reaches sphere ``m``'s annulus (with its neighbours' reach)."""
    return (x[m] - x[h]) ** 2 + (y[m] - y[h]) ** 2 < (2.0 * radius + FIT_HALF_WIDTH_PX + TRANSMITTANCE_REACH_PX[1]) ** 2


@numba.njit(nogil=True, cache=True)
def reached(x, y, chosen, radius):  # pragma: no cover - compiled
    """The ``chosen`` spheres and those whose annulus one of them reaches (:func:`reached_by`)."""
    reached = chosen.copy()
    picked = np.flatnonzero(chosen)
    for m in range(x.shape[0]):
        for h in picked:
            if reached_by(x, y, m, h, radius):
                reached[m] = True
                break
    return reached
