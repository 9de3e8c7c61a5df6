"""The profile method: each sphere fitted with the radial profile of the movie's own spheres.

For looks the ideal particle does not describe whose image is radially symmetric and carries its information inside
the outline — a steel sphere under a ring light: a highlight ring, a diffuse body, a dark rim. Inside R − m no
neighbour in the plane reaches (one in contact covers only r ≥ R, and its edge's tail little beyond R − m), so each
sphere is fitted alone, on its disk of radius R − m, with m = :data:`FIT_MARGIN_EDGE_WIDTHS` · w:

1. **Profile** (:func:`measure_profile`, once per movie): on its first frame, the radial-symmetry centres
   (:mod:`~pipeline.detect.symmetry`, R. Parthasarathy, Nat. Methods 9, 724 (2012)) of its spheres; the mean brightness
   of the pixels of each sphere's Voronoi cell in bins of :data:`PROFILE_BIN_PX` of their distance from its centre,
   lightly smoothed (Savitzky–Golay) — the pixel-averaged image of the mean sphere, as the camera samples it. The
   centres are then fitted with it and the profile measured again about them (:data:`PROFILE_ROUNDS` in all).
2. **Candidates** (:meth:`ProfileLocator.candidates`): maxima of the frame shrunk as for the fast method (D/s ≈
   10 px) and correlated with the profile's matched filter (the profile within the fitted disk, less its mean).
3. **Fit.** Gauss–Newton steps on the centre c, gain b and offset a of μ(p) = a + b T(|p − c|), T the profile
   (tabulated in r²), over the pixels within R − m of the centre and not within R + m of another (where
   projections overlap, out of the plane, either may hide the other); steps but the last use every
   :data:`COARSE_STRIDE`-th row; centre steps are clipped to 1 px. b absorbs the light falling on the sphere, a the
   plate's glow through it.
4. **Uncertainty.** ``ep`` from the sandwich covariance (JᵀJ)⁻¹ (Σ e² J Jᵀ) (JᵀJ)⁻¹ (H. White, Econometrica 48,
   817 (1980)), e the residuals, x and y averaged: the shot noise of the bright highlight, where the information
   lies, exceeds the mean residual variance that σ̂² (JᵀJ)⁻¹ would assume (that ``ep`` was 1.3 times too small).

The same profile, measured out beyond the spheres in their cells, gives D where the bright-disk fit cannot
(:func:`estimate_outline_diameter`): beyond its outline every pixel of a sphere's cell shows the plate.

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from pipeline.compiled import FASTMATH
from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import (
    levels,
    neighbours,
    response_peaks,
    separation_kernel,
    shrink,
    shrink_factor,
)
from pipeline.detect.locator import DETECTION_COLUMNS, Locator
from pipeline.detect.symmetry import SymmetryLocator, centre_rows

PROFILE_BIN_PX = 0.1
"""Width of the profile's bins in r (px)."""

PROFILE_SMOOTHING_PX = 0.5
"""Window of the Savitzky–Golay smoothing of the binned profile (quadratic), px: well under the 1.5-px features
of a highlight, enough to average the bins' noise (a few hundred pixels each)."""

PROFILE_REACH_PX = 3.0
"""The profile is measured out to R + this (beyond the fitted disk, for a centre a step away)."""

PROFILE_ROUNDS = 2

TABLE_STEP_PX2 = 0.25

FIT_MARGIN_EDGE_WIDTHS = 2.0
"""m / w: a touching neighbour's tanh edge has fallen to 2 % of its contrast at R − 2w."""

FIT_STEPS = 3

COARSE_STRIDE = 3

MIN_PIXELS = 12


@dataclass(frozen=True)
class RadialProfile:
    """A sphere's mean image T(r) in the frame's levels, on distances ``r_px`` from its centre (px)."""

    r_px: np.ndarray
    brightness: np.ndarray

    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """T and T′(r)/r on r² from 0 in steps of :data:`TABLE_STEP_PX2` over the profile's range."""
        r2 = np.arange(0.0, self.r_px[-1] ** 2, TABLE_STEP_PX2)
        r = np.sqrt(r2)
        brightness = np.interp(r, self.r_px, self.brightness)
        derivative = np.interp(r, self.r_px, np.gradient(self.brightness, self.r_px))
        # T′(0) = 0 by symmetry; T′/r there is the curvature T″(0).
        curvature = np.gradient(np.gradient(self.brightness, self.r_px), self.r_px)[0]
        slope = np.where(r > 1e-9, derivative / np.maximum(r, 1e-9), curvature)
        return brightness, slope


@numba.njit(nogil=True, cache=True)
def radial_sums(image, xs, ys, measured, reach, guard, starts, near, bin_px, bins):  # pragma: no cover - compiled
    """Per bin of distance from the centres (``bin_px`` wide, ``bins`` of them, out to ``reach``): the sum of the
    pixels, of their distances and their count, over the pixels of each sphere ``measured`` that lie ``guard`` px
    nearer to it than to any other centre (CSR lists ``starts``, ``near``; 0: its Voronoi cell)."""
    height, width = image.shape
    total = np.zeros(bins)
    distance = np.zeros(bins)
    count = np.zeros(bins)
    for m in range(xs.shape[0]):
        if not measured[m]:
            continue
        cx = xs[m]
        cy = ys[m]
        for y in range(max(0, math.ceil(cy - reach)), min(height - 1, math.floor(cy + reach)) + 1):
            for x in range(max(0, math.ceil(cx - reach)), min(width - 1, math.floor(cx + reach)) + 1):
                r2 = (x - cx) ** 2 + (y - cy) ** 2
                if r2 >= reach * reach:
                    continue
                r = math.sqrt(r2)
                bound = (r + guard) ** 2
                own = True
                for i in range(starts[m], starts[m + 1]):
                    n = near[i]
                    if (x - xs[n]) ** 2 + (y - ys[n]) ** 2 < bound:
                        own = False
                        break
                if not own:
                    continue
                k = min(int(r / bin_px), bins - 1)
                total[k] += image[y, x]
                distance[k] += r
                count[k] += 1.0
    return total, distance, count


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def fit_profiles(image, xs, ys, table, slope, region, steps, plate, cover, starts, near):  # pragma: no cover
    """Fit every sphere's centre (moved in place in ``xs``, ``ys``), gain and offset on its disk of radius
    ``region`` (module docstring); returns (ep, mass), NaN centres and ep where a fit fails, the mass
    Σ (I − ``plate``)⁺ over the disk of the last step.

    Pixels within ``cover`` of another centre among the sphere's neighbours (CSR lists ``starts``, ``near``) are left
    out: where two projections overlap, either may hide the other. With ``cover`` = 2R − ``region`` no pixel of a
    sphere's disk is left out for a neighbour in the plane (at 2R or more)."""
    height, width = image.shape
    count = xs.shape[0]
    ep = np.full(count, np.nan)
    mass = np.zeros(count)
    last_entry = table.shape[0] - 2
    region2 = region * region
    m_matrix = np.empty((4, 4))
    vector = np.empty(4)
    jacobian = np.empty(4)
    spread = np.empty((4, 4))
    for m in range(count):
        cx = xs[m]
        cy = ys[m]
        a = 0.0
        b = 1.0
        ok = True
        for step in range(steps):
            final = step == steps - 1
            stride = 1 if final else COARSE_STRIDE
            s11 = s1t = s1x = s1y = stt = stx = sty = sxx = sxy = syy = 0.0
            e1 = et = ex = ey = 0.0
            pixels = 0
            spread[:, :] = 0.0
            y_first = max(0, math.ceil(cy - region))
            y_last = min(height - 1, math.floor(cy + region))
            for y in range(y_first, y_last + 1, stride):
                dy = y - cy
                half = region2 - dy * dy
                if half < 0.0:
                    continue
                half = math.sqrt(half)
                for x in range(max(0, math.ceil(cx - half)), min(width - 1, math.floor(cx + half)) + 1):
                    hidden = False
                    for i in range(starts[m], starts[m + 1]):
                        n = near[i]
                        if (x - xs[n]) ** 2 + (y - ys[n]) ** 2 < cover * cover:
                            hidden = True
                    if hidden:
                        continue
                    dx = x - cx
                    u = (dx * dx + dy * dy) * (1.0 / TABLE_STEP_PX2)
                    k = min(int(u), last_entry)
                    f = u - k
                    t = table[k] + f * (table[k + 1] - table[k])
                    s = slope[k] + f * (slope[k + 1] - slope[k])
                    jx = -b * s * dx
                    jy = -b * s * dy
                    value = float(image[y, x])
                    e = value - (a + b * t)
                    if final:
                        mass[m] += max(value - plate, 0.0)
                        jacobian[0] = 1.0
                        jacobian[1] = t
                        jacobian[2] = jx
                        jacobian[3] = jy
                        for i in range(4):
                            for j in range(i, 4):
                                spread[i, j] += e * e * jacobian[i] * jacobian[j]
                    s11 += 1.0
                    s1t += t
                    s1x += jx
                    s1y += jy
                    stt += t * t
                    stx += t * jx
                    sty += t * jy
                    sxx += jx * jx
                    sxy += jx * jy
                    syy += jy * jy
                    e1 += e
                    et += e * t
                    ex += e * jx
                    ey += e * jy
                    pixels += 1
            if pixels < MIN_PIXELS:
                ok = False
                break
            m_matrix[0, 0] = s11
            m_matrix[0, 1] = m_matrix[1, 0] = s1t
            m_matrix[0, 2] = m_matrix[2, 0] = s1x
            m_matrix[0, 3] = m_matrix[3, 0] = s1y
            m_matrix[1, 1] = stt
            m_matrix[1, 2] = m_matrix[2, 1] = stx
            m_matrix[1, 3] = m_matrix[3, 1] = sty
            m_matrix[2, 2] = sxx
            m_matrix[2, 3] = m_matrix[3, 2] = sxy
            m_matrix[3, 3] = syy
            vector[0] = e1
            vector[1] = et
            vector[2] = ex
            vector[3] = ey
            determinant = np.linalg.det(m_matrix)
            if not abs(determinant) > 0.0:
                ok = False
                break
            if final:
                for i in range(4):
                    for j in range(i):
                        spread[i, j] = spread[j, i]
                inverse = np.linalg.inv(m_matrix)
                covariance = inverse @ spread @ inverse * (pixels / max(pixels - 4, 1))
                ep[m] = math.sqrt(max(0.5 * (covariance[2, 2] + covariance[3, 3]), 0.0))
            delta = np.linalg.solve(m_matrix, vector)
            a += delta[0]
            b += delta[1]
            cx += min(max(delta[2], -1.0), 1.0)
            cy += min(max(delta[3], -1.0), 1.0)
            if not b > 0.0:
                ok = False
                break
        if ok:
            xs[m] = cx
            ys[m] = cy
        else:
            xs[m] = np.nan
            ys[m] = np.nan
            ep[m] = np.nan
    return ep, mass


SMOOTHING_ORDER = 2
"""Degree of the polynomial of the profile's Savitzky–Golay smoothing."""


def savitzky_golay(values: np.ndarray, window: int, order: int = SMOOTHING_ORDER) -> np.ndarray:
    """``values`` smoothed by the least-squares polynomial of degree ``order`` through each odd ``window`` of them
    (A. Savitzky & M. J. E. Golay, Anal. Chem. 36, 1627 (1964)): in the middle, the polynomial's value at the
    window's centre; in the first and last half-windows, the polynomial through the first or last window, evaluated
    there (``scipy.signal.savgol_filter``'s ``mode="interp"``, whose module takes over a second to import on every
    run that measures a profile)."""
    values = np.asarray(values, dtype=np.float64)
    half = window // 2
    if window % 2 == 0 or values.size < window or order >= window:
        raise ValueError(f"{values.size} values cannot be smoothed over an odd window of {window} with degree {order}")
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    # Row 0 of the pseudo-inverse of the window's Vandermonde matrix gives the polynomial's constant term, its value
    # at the centre, as a weighted sum of the window's values.
    weights = np.linalg.pinv(np.vander(offsets, order + 1, increasing=True))[0]
    smoothed = np.empty_like(values)
    smoothed[half : values.size - half] = np.correlate(values, weights, mode="valid")
    ends = np.arange(window, dtype=np.float64)
    first = np.polynomial.polynomial.polyfit(ends, values[:window], order)
    last = np.polynomial.polynomial.polyfit(ends, values[-window:], order)
    smoothed[:half] = np.polynomial.polynomial.polyval(ends[:half], first)
    smoothed[values.size - half :] = np.polynomial.polynomial.polyval(ends[window - half :], last)
    return smoothed


def profile_about(
    frame: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    reach: float,
    min_pixels: int = 1,
    measured: np.ndarray | None = None,
    guard: float = 0.0,
) -> RadialProfile | None:
    """The mean radial profile of the spheres at (``xs``, ``ys``) (those ``measured``, default all; the others
    bound their cells) out to ``reach`` (module docstring, step 1), or as far as its bins hold ``min_pixels``, over
    the pixels ``guard`` px nearer to the sphere than to any other (:func:`radial_sums`)."""
    bins = math.ceil(reach / PROFILE_BIN_PX)
    starts, near = neighbours(xs, ys, 2.0 * reach + guard)
    measured = np.ones(len(xs), dtype=bool) if measured is None else measured
    total, distance, count = radial_sums(frame, xs, ys, measured, reach, guard, starts, near, PROFILE_BIN_PX, bins)
    filled = count >= min_pixels
    if filled.sum() < bins // 2:
        return None
    bins = int(np.flatnonzero(filled)[-1]) + 1
    filled = filled[:bins]
    r = distance[:bins][filled] / count[:bins][filled]
    brightness = total[:bins][filled] / count[:bins][filled]
    grid = (np.arange(bins) + 0.5) * PROFILE_BIN_PX
    brightness = np.interp(grid, r, brightness)
    brightness = savitzky_golay(brightness, 2 * round(0.5 * PROFILE_SMOOTHING_PX / PROFILE_BIN_PX) + 1)
    # Start at r = 0 with a flat top: T′(0) = 0.
    return RadialProfile(np.r_[0.0, grid], np.r_[brightness[0], brightness])


def measure_profile(
    frame: np.ndarray, diameter_px: float, separation_diameters: float, threshold: float, edge_width_px: float
) -> RadialProfile | None:
    """The spheres' mean radial profile in ``frame`` (module docstring, step 1); None for a frame without spheres
    to measure it on."""
    image = np.ascontiguousarray(frame, dtype=np.float64)
    radius = 0.5 * diameter_px
    seed = SymmetryLocator("radial-symmetry", diameter_px, separation_diameters, threshold).locate_array(image)
    if len(seed) < 1:
        return None
    xs, ys = seed[:, 0].copy(), seed[:, 1].copy()
    reach = radius + PROFILE_REACH_PX
    profile = None
    for round_index in range(PROFILE_ROUNDS):
        profile = profile_about(image, xs, ys, reach)
        if profile is None or round_index == PROFILE_ROUNDS - 1:
            break
        table, slope = profile.tables()
        region = max(radius - FIT_MARGIN_EDGE_WIDTHS * edge_width_px, 1.0)
        starts, near = neighbours(xs, ys, 2.0 * radius)
        fit_profiles(image, xs, ys, table, slope, region, FIT_STEPS, 0.0, 2.0 * radius - region, starts, near)
        fitted = np.isfinite(xs) & np.isfinite(ys)
        xs, ys = xs[fitted], ys[fitted]
        if not len(xs):
            return None
    return profile


class ProfileLocator(Locator):
    """The profile method (module docstring) for the frames of one movie whose spheres look like ``profile``.

    Parameters
    ----------
    config
        The detection parameters: D, the candidate search (``separation_diameters``, ``threshold``) and w of the
        spheres' outline (``edge_width_px``: the fit stays :data:`FIT_MARGIN_EDGE_WIDTHS` w inside R).
    profile
        The spheres' mean image (:func:`measure_profile`, or :meth:`measured_on` a first frame).
    """

    def __init__(self, config: DetectConfig, profile: RadialProfile, steps: int = FIT_STEPS) -> None:
        super().__init__(config)
        self.radius = 0.5 * config.diameter_px
        self.factor = shrink_factor(config.diameter_px)
        self.separation = config.separation_diameters * config.diameter_px / self.factor
        self.dilation = separation_kernel(max(1, round(0.5 * self.separation)))
        self.threshold = config.threshold
        self.region = max(self.radius - FIT_MARGIN_EDGE_WIDTHS * config.edge_width_px, 1.0)
        self.profile = profile
        self.table, self.slope = profile.tables()
        self.matched = self._matched_kernel()
        self.steps = steps

    @classmethod
    def measured_on(cls, frame: np.ndarray | None, config: DetectConfig) -> ProfileLocator:
        """The profile method with the spheres' profile measured on ``frame`` (a movie's first).

        Raises
        ------
        ValueError
            Without a frame, or when it holds no sphere to measure the profile on.
        """
        if frame is None:
            raise ValueError("the profile method measures the spheres' profile on a first frame; none was given")
        profile = measure_profile(
            frame, config.diameter_px, config.separation_diameters, config.threshold, config.edge_width_px
        )
        if profile is None:
            raise ValueError("no spheres to measure their profile on")
        return cls(config, profile)

    def _matched_kernel(self) -> np.ndarray:
        """The profile within the fitted disk, shrunk like the frame about a shrunk pixel's centre, less its mean
        over the disk and scaled to unit norm: the matched filter of a sphere's interior on the shrunk frame."""
        factor = self.factor
        half = math.ceil(self.region / factor)
        side = (2 * half + 1) * factor
        centre = half * factor + 0.5 * (factor - 1)
        yy, xx = np.mgrid[0:side, 0:side]
        r = np.hypot(xx - centre, yy - centre)
        inside = r <= self.region
        image = np.where(inside, np.interp(r, self.profile.r_px, self.profile.brightness), 0.0)
        kernel = shrink(image.astype(np.float32), factor)
        disk = shrink(inside.astype(np.float32), factor) > 0.5
        kernel = np.where(disk, kernel - kernel[disk].mean(), 0.0)
        return (kernel / max(float(np.sqrt(np.sum(kernel**2))), 1e-12)).astype(np.float32)

    def candidates(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Candidate centres (x, y) and the plate level (the shrunk frame's 5th percentile); None for a uniform
        frame. The candidates are the maxima of the shrunk frame's correlation with :meth:`_matched_kernel`, at least
        ``separation_diameters`` · D apart and above the fraction ``threshold`` of the way from its median to its top
        (:func:`pipeline.detect.frame_ops.response_peaks`): the highlight's fine structure keeps two overlapping
        projections apart where a smoothed frame would merge them."""
        small = shrink(frame, self.factor).astype(np.float32, copy=False)
        response = cv2.filter2D(small, cv2.CV_32F, self.matched, borderType=cv2.BORDER_REFLECT)
        found = response_peaks(response, self.dilation, self.threshold, self.separation, self.factor)
        return None if found is None else (*found, levels(small)[0])

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one grey frame as rows (x, y, mass, size, ecc, signal, ep); all finite."""
        found = self.candidates(frame)
        if found is None or not len(found[0]):
            return np.zeros((0, DETECTION_COLUMNS))
        start_x, start_y, plate = found
        x, y = start_x.copy(), start_y.copy()
        frame = np.ascontiguousarray(frame, dtype=np.float32)  # one pixel type: the kernels compile once
        # Only overlapping projections are closer than 2R; their shared pixels are left out of both fits.
        starts, near = neighbours(x, y, 2.0 * self.radius)
        cover = 2.0 * self.radius - self.region
        ep, mass = fit_profiles(
            frame, x, y, self.table, self.slope, self.region, self.steps, plate, cover, starts, near
        )
        return centre_rows(frame, x, y, start_x, start_y, mass, ep, plate, self.radius)
