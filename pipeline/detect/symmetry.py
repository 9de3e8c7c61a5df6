"""Model-free sub-pixel centres: the iterative intensity centroid and the radial-symmetry centre.

Both assume only that a sphere's image is symmetric about its centre, not its profile, so they serve looks the
ideal-particle fit does not model (a specular steel sphere's highlight ring, say). They start from the maxima of the
smoothed frame (:class:`SymmetryLocator`) and look at the pixels within R + 2 px of the current centre that lie in
its Voronoi cell among the candidates (nearer to it than to any other), so that a touching neighbour's edge pulls
them less; what of it reaches into the cell still does, and in dense layers of disks they are less accurate than the
model fit, which models the neighbours.

* **Iterative centroid** (Crocker & Grier, J. Colloid Interface Sci. 179, 298 (1996)): the brightness-weighted mean
  position of the plate-subtracted pixels (clipped at 0) under a disk mask of radius R + 2 px with an anti-aliased
  edge, the mask moved to the new centre until the centre moves by less than :data:`CENTROID_TOLERANCE_PX`.
* **Radial symmetry** (R. Parthasarathy, Nat. Methods 9, 724 (2012)): the point closest, in the least-squares sense,
  to the lines through every pixel corner along the brightness gradient there (each line weighted by the squared
  gradient over its distance from the previous centre), repeated :data:`SYMMETRY_ROUNDS` times about the new centre.
  The gradient at the corner of four pixels is that of the bilinear patch through them, averaged over the 3 × 3
  corners around it that lie in the cell (Parthasarathy's smoothing, without which the flat interior's noise
  scatters the centre far more).

``ep`` is the first-order propagation of pixel noise through each estimator with the mask and weights held fixed:
Var(c) = σ̂² Σ_p (∂c/∂I_p)², σ̂² the variance of the sphere's pixels within R about their azimuthal mean profile
(0.5 px bins in r, linearly interpolated; the sphere's own interior, where in-plane neighbours do not reach).

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import (
    disc_mean,
    drop_duplicates,
    levels,
    moments,
    neighbours,
    response_peaks,
    separation_kernel,
    shrink,
    shrink_factor,
)
from pipeline.detect.locator import DETECTION_COLUMNS, MIN_DIAMETER_PX, Locator

MASK_MARGIN_PX = 2.0
"""Both estimators look at the pixels within R + this of the centre."""

CENTROID_TOLERANCE_PX = 1e-3

CENTROID_ITERATIONS = 20

SYMMETRY_ROUNDS = 3

PATCH_SLACK_PX = 5.0
"""How far a radial-symmetry centre may move from where its pass began (the patch reaches this beyond the mask)."""

PROFILE_BIN_PX = 0.5


@numba.njit(nogil=True, cache=True)
def profile_noise(image, cx, cy, radius):  # pragma: no cover - compiled
    """Standard deviation of the pixels within ``radius`` of (cx, cy) about their azimuthal mean profile (bins of
    :data:`PROFILE_BIN_PX`, linearly interpolated); NaN with too few pixels."""
    height, width = image.shape
    bins = int(radius / PROFILE_BIN_PX) + 2
    total = np.zeros(bins)
    count = np.zeros(bins)
    reach2 = radius * radius
    y0 = max(0, math.ceil(cy - radius))
    y1 = min(height - 1, math.floor(cy + radius))
    x0 = max(0, math.ceil(cx - radius))
    x1 = min(width - 1, math.floor(cx + radius))
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            r2 = (x - cx) ** 2 + (y - cy) ** 2
            if r2 <= reach2:
                k = int(math.sqrt(r2) / PROFILE_BIN_PX)
                total[k] += image[y, x]
                count[k] += 1.0
    # Bin means at the bins' centres; empty bins take the previous one's.
    mean = np.zeros(bins)
    previous = 0.0
    for k in range(bins):
        if count[k] > 0:
            previous = total[k] / count[k]
        mean[k] = previous
    squares = 0.0
    pixels = 0
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            r2 = (x - cx) ** 2 + (y - cy) ** 2
            if r2 <= reach2:
                u = math.sqrt(r2) / PROFILE_BIN_PX - 0.5
                k = min(max(math.floor(u), 0), bins - 2)
                f = min(max(u - k, 0.0), 1.0)
                residual = image[y, x] - (mean[k] + (mean[k + 1] - mean[k]) * f)
                squares += residual * residual
                pixels += 1
    used = 0
    for k in range(bins):
        if count[k] > 0:
            used += 1
    if pixels <= used + 2:
        return np.nan
    return math.sqrt(squares / (pixels - used))


@numba.njit(nogil=True, cache=True, inline="always")
def _mask_weight(x, y, cx, cy, mask):  # pragma: no cover - compiled
    """The estimators' anti-aliased disk mask of radius ``mask`` about (cx, cy) at pixel (x, y): 1 inside, 0 beyond
    half a pixel outside, linear between."""
    return min(max(mask + 0.5 - math.sqrt((x - cx) ** 2 + (y - cy) ** 2), 0.0), 1.0)


@numba.njit(nogil=True, cache=True, inline="always")
def _own(px, py, cx, cy, m, others_x, others_y, starts, near):  # pragma: no cover - compiled
    """Whether (px, py) lies at least as near to (cx, cy) as to each neighbour of sphere m (its Voronoi cell)."""
    here = (px - cx) ** 2 + (py - cy) ** 2
    for i in range(starts[m], starts[m + 1]):
        n = near[i]
        if (px - others_x[n]) ** 2 + (py - others_y[n]) ** 2 < here:
            return False
    return True


@numba.njit(nogil=True, cache=True)
def iterative_centroid(image, xs, ys, plate, radius, others_x, others_y, starts, near, with_ep):  # pragma: no cover
    """Centroids (x, y), moved in place in ``xs``, ``ys``, and, with ``with_ep``, their standard errors (module
    docstring; NaN otherwise); a centroid whose window holds no light gets NaN. Pixels nearer to a neighbour (at
    ``others_x``, ``others_y``; the CSR lists ``starts``, ``near``) than to the centre are left out."""
    height, width = image.shape
    mask = radius + MASK_MARGIN_PX
    reach = mask + 0.5
    count = xs.shape[0]
    ep = np.full(count, np.nan)
    for m in range(count):
        cx = xs[m]
        cy = ys[m]
        total = 0.0
        for _ in range(CENTROID_ITERATIONS):
            total = sx = sy = 0.0
            for y in range(max(0, math.ceil(cy - reach)), min(height - 1, math.floor(cy + reach)) + 1):
                for x in range(max(0, math.ceil(cx - reach)), min(width - 1, math.floor(cx + reach)) + 1):
                    w = _mask_weight(x, y, cx, cy, mask)
                    if w > 0.0 and not _own(x, y, cx, cy, m, others_x, others_y, starts, near):
                        continue
                    light = max(image[y, x] - plate, 0.0) * w
                    total += light
                    sx += light * x
                    sy += light * y
            if not total > 0.0:
                break
            nx = sx / total
            ny = sy / total
            moved = math.hypot(nx - cx, ny - cy)
            cx = nx
            cy = ny
            if moved < CENTROID_TOLERANCE_PX:
                break
        if not total > 0.0:
            xs[m] = np.nan
            ys[m] = np.nan
            continue
        xs[m] = cx
        ys[m] = cy
        if not with_ep:
            continue
        # ∂c_x/∂I_p = w_p (x_p − c_x) / Σ w (I − B) for the pixels above the plate.
        gx = gy = 0.0
        for y in range(max(0, math.ceil(cy - reach)), min(height - 1, math.floor(cy + reach)) + 1):
            for x in range(max(0, math.ceil(cx - reach)), min(width - 1, math.floor(cx + reach)) + 1):
                w = _mask_weight(x, y, cx, cy, mask)
                if image[y, x] > plate and _own(x, y, cx, cy, m, others_x, others_y, starts, near):
                    gx += (w * (x - cx)) ** 2
                    gy += (w * (y - cy)) ** 2
        ep[m] = profile_noise(image, cx, cy, radius) * math.sqrt(0.5 * (gx + gy)) / total
    return ep


@numba.njit(nogil=True, cache=True)
def radial_symmetry(image, xs, ys, radius, others_x, others_y, starts, near, with_ep):  # pragma: no cover
    """Radial-symmetry centres (module docstring), moved in place in ``xs``, ``ys``, and, with ``with_ep``, their
    standard errors (NaN otherwise, and where the gradients do not fix a point).

    Corners nearer to a neighbour than to the sphere, among the centres ``others_x``, ``others_y`` (this sphere's
    included; the CSR lists ``starts``, ``near``), are left out: the cell is that of the centres given, so the
    gradients are computed and smoothed once, over a patch reaching :data:`PATCH_SLACK_PX` beyond the mask.
    """
    height, width = image.shape
    mask = radius + MASK_MARGIN_PX
    reach = mask + PATCH_SLACK_PX
    side = int(2 * reach) + 4
    count = xs.shape[0]
    ep = np.full(count, np.nan)
    raw = np.zeros((side, side, 2))  # gradient at the pixel corners (x + 1/2, y + 1/2)
    smooth = np.zeros((side, side, 2))
    inside = np.zeros((side, side), dtype=np.bool_)
    kernel = np.zeros((side, side, 4))  # K of the last round, per corner (0 outside the mask)
    sensitivity = np.zeros((side + 1, side + 1, 2))
    for m in range(count):
        cx = xs[m]
        cy = ys[m]
        # Corners (x0 + i + 1/2, y0 + j + 1/2), i < columns, j < rows, from pixels x0 … x0 + columns.
        x0 = max(0, math.floor(cx - reach))
        y0 = max(0, math.floor(cy - reach))
        columns = min(width - 1, math.ceil(cx + reach)) - x0
        rows = min(height - 1, math.ceil(cy + reach)) - y0
        if rows < 3 or columns < 3:
            xs[m] = np.nan
            ys[m] = np.nan
            continue
        for j in range(rows):
            for i in range(columns):
                # A neighbour's edge is left out before the smoothing could spread it into this cell.
                own = _own(x0 + i + 0.5, y0 + j + 0.5, others_x[m], others_y[m], m, others_x, others_y, starts, near)
                inside[j, i] = own
                if own:
                    a = float(image[y0 + j, x0 + i])  # unsigned pixels would wrap in the differences
                    b = float(image[y0 + j, x0 + i + 1])
                    c = float(image[y0 + j + 1, x0 + i])
                    e = float(image[y0 + j + 1, x0 + i + 1])
                    raw[j, i, 0] = 0.5 * ((b - a) + (e - c))
                    raw[j, i, 1] = 0.5 * ((c - a) + (e - b))
                else:
                    raw[j, i, 0] = 0.0
                    raw[j, i, 1] = 0.0
        # Parthasarathy's 3 × 3 average of the gradient (over the corners that exist at the patch's edge).
        for j in range(rows):
            for i in range(columns):
                sx = sy = 0.0
                n = 0
                for jj in range(max(j - 1, 0), min(j + 2, rows)):
                    for ii in range(max(i - 1, 0), min(i + 2, columns)):
                        sx += raw[jj, ii, 0]
                        sy += raw[jj, ii, 1]
                        n += 1
                smooth[j, i, 0] = sx / n
                smooth[j, i, 1] = sy / n
        ok = True
        m00 = m01 = m11 = determinant = 0.0
        rounds = SYMMETRY_ROUNDS + 1 if with_ep else SYMMETRY_ROUNDS
        for round_index in range(rounds):
            last = with_ep and round_index == SYMMETRY_ROUNDS
            m00 = m01 = m11 = b0 = b1 = 0.0
            for j in range(rows):
                for i in range(columns):
                    if last:
                        kernel[j, i, :] = 0.0
                    if not inside[j, i]:
                        continue
                    px = x0 + i + 0.5
                    py = y0 + j + 0.5
                    qx = cx - px
                    qy = cy - py
                    d2 = qx * qx + qy * qy
                    if d2 > mask * mask or d2 < 1e-6:
                        continue
                    d = math.sqrt(d2)
                    # The line's normal n ∝ (−gy, gx); weight |g|²/d, so w n̂ n̂ᵀ = n nᵀ / d.
                    nx = -smooth[j, i, 1]
                    ny = smooth[j, i, 0]
                    m00 += nx * nx / d
                    m01 += nx * ny / d
                    m11 += ny * ny / d
                    projection = (nx * px + ny * py) / d
                    b0 += nx * projection
                    b1 += ny * projection
                    if last:
                        # ∂F/∂n = K = (e I + n qᵀ) / d with e = nᵀq, F = Σ n nᵀ (c − p) / d = 0.
                        residual = nx * qx + ny * qy
                        kernel[j, i, 0] = (residual + nx * qx) / d
                        kernel[j, i, 1] = nx * qy / d
                        kernel[j, i, 2] = ny * qx / d
                        kernel[j, i, 3] = (residual + ny * qy) / d
            determinant = m00 * m11 - m01 * m01
            if not determinant > 1e-12 * (m00 * m11 + 1e-300):
                ok = False
                break
            if last:
                break
            cx = (m11 * b0 - m01 * b1) / determinant
            cy = (m00 * b1 - m01 * b0) / determinant
            # A centre beyond the patch's slack has left the sphere it started on.
            if not (abs(cx - xs[m]) < PATCH_SLACK_PX and abs(cy - ys[m]) < PATCH_SLACK_PX):
                ok = False
                break
        if not ok:
            xs[m] = np.nan
            ys[m] = np.nan
            continue
        xs[m] = cx
        ys[m] = cy
        if not with_ep:
            continue
        # Back through the smoothing to the raw corner gradients, then to their four pixels: δF = −M δc = Σ s δI.
        sensitivity[: rows + 1, : columns + 1, :] = 0.0
        for j in range(rows):
            for i in range(columns):
                if not inside[j, i]:
                    continue
                q00 = q01 = q10 = q11 = 0.0
                for jj in range(max(j - 1, 0), min(j + 2, rows)):
                    for ii in range(max(i - 1, 0), min(i + 2, columns)):
                        n = (min(jj + 2, rows) - max(jj - 1, 0)) * (min(ii + 2, columns) - max(ii - 1, 0))
                        q00 += kernel[jj, ii, 0] / n
                        q01 += kernel[jj, ii, 1] / n
                        q10 += kernel[jj, ii, 2] / n
                        q11 += kernel[jj, ii, 3] / n
                if q00 == 0.0 and q01 == 0.0 and q10 == 0.0 and q11 == 0.0:
                    continue
                for corner in range(4):
                    dgx = 0.5 if corner % 2 == 1 else -0.5
                    dgy = 0.5 if corner // 2 == 1 else -0.5
                    # δn = (−δgy, δgx)
                    sensitivity[j + corner // 2, i + corner % 2, 0] += q00 * -dgy + q01 * dgx
                    sensitivity[j + corner // 2, i + corner % 2, 1] += q10 * -dgy + q11 * dgx
        # Var(c) = σ̂² M⁻¹ (Σ s sᵀ) M⁻¹.
        i00 = m11 / determinant
        i01 = -m01 / determinant
        i11 = m00 / determinant
        s00 = s01 = s11 = 0.0
        for j in range(rows + 1):
            for i in range(columns + 1):
                u = sensitivity[j, i, 0]
                v = sensitivity[j, i, 1]
                s00 += u * u
                s01 += u * v
                s11 += v * v
        var_x = i00 * (i00 * s00 + i01 * s01) + i01 * (i00 * s01 + i01 * s11)
        var_y = i01 * (i01 * s00 + i11 * s01) + i11 * (i01 * s01 + i11 * s11)
        ep[m] = profile_noise(image, cx, cy, radius) * math.sqrt(max(0.5 * (var_x + var_y), 0.0))
    return ep


@numba.njit(nogil=True, cache=True)
def window_mass(image, xs, ys, plate, radius, starts, near):  # pragma: no cover - compiled
    """Σ w (I − B)⁺ under the estimators' anti-aliased mask of radius R + 2 px about each centre, over the pixels of
    its Voronoi cell among the others (the CSR lists ``starts``, ``near``)."""
    height, width = image.shape
    mask = radius + MASK_MARGIN_PX
    reach = mask + 0.5
    mass = np.zeros(xs.shape[0])
    for m in range(xs.shape[0]):
        cx = xs[m]
        cy = ys[m]
        for y in range(max(0, math.ceil(cy - reach)), min(height - 1, math.floor(cy + reach)) + 1):
            for x in range(max(0, math.ceil(cx - reach)), min(width - 1, math.floor(cx + reach)) + 1):
                w = _mask_weight(x, y, cx, cy, mask)
                if w > 0.0 and _own(x, y, cx, cy, m, xs, ys, starts, near):
                    mass[m] += max(image[y, x] - plate, 0.0) * w
    return mass


@numba.njit(nogil=True, cache=True)
def centre_rows(image, x, y, start_x, start_y, mass, ep, plate, radius):  # pragma: no cover - compiled
    """Rows (x, y, mass, size, ecc, signal, ep) of the centres that are finite and within R/2 of their start; of two
    closer than R (two candidates on one sphere), the one with the larger ``ep`` is dropped."""
    count = x.shape[0]
    keep = np.zeros(count, dtype=np.bool_)
    for m in range(count):
        finite = np.isfinite(x[m]) and np.isfinite(y[m]) and np.isfinite(ep[m]) and np.isfinite(mass[m])
        keep[m] = finite and (x[m] - start_x[m]) ** 2 + (y[m] - start_y[m]) ** 2 < (0.5 * radius) ** 2
    drop_duplicates(x, y, ep, keep, radius)
    kept = np.flatnonzero(keep)
    plates = np.full(kept.shape[0], plate)
    size, ecc = moments(image, x[kept], y[kept], plates, radius)
    table = np.empty((kept.shape[0], DETECTION_COLUMNS))
    rows = 0
    for j in range(kept.shape[0]):
        m = kept[j]
        signal = disc_mean(image, x[m], y[m], 0.5 * radius) - plate
        row = (x[m], y[m], mass[m], size[j], ecc[j], signal, ep[m])
        finite = True
        for k in range(DETECTION_COLUMNS):
            finite = finite and np.isfinite(row[k])
        if finite:
            for k in range(DETECTION_COLUMNS):
                table[rows, k] = row[k]
            rows += 1
    return table[:rows]


class SymmetryLocator(Locator):
    """The ``centroid`` or ``radial-symmetry`` method (module docstring) for frames of one movie.

    Candidates are the local maxima of the frame shrunk as for the fast method (D/s ≈ 10 px) and smoothed with a
    Gaussian of σ = D/4, at least ``separation_diameters`` · D apart and above the fraction ``threshold`` of the way
    from the smoothed frame's median to its top (:func:`pipeline.detect.frame_ops.response_peaks`): a sphere's
    smoothed image peaks at its centre whatever its look (the disk's plateau, the specular sphere's highlight ring),
    where the fast method's threshold assumes the disk. Two projections closer than about D give one candidate.

    Parameters
    ----------
    method
        ``"centroid"`` or ``"radial-symmetry"``.
    diameter_px
        D, px: the estimators' mask reaches R + 2 px.
    separation_diameters, threshold
        Candidate search, as above.
    """

    def __init__(self, method: str, diameter_px: float, separation_diameters: float, threshold: float) -> None:
        if method not in ("centroid", "radial-symmetry"):
            raise ValueError(f"unknown model-free method {method!r}")
        if not diameter_px > MIN_DIAMETER_PX:
            raise ValueError(f"a locator needs D in px, not {diameter_px}")
        self.method = method
        self.radius = 0.5 * diameter_px
        self.factor = shrink_factor(diameter_px)
        self.sigma = 0.25 * diameter_px / self.factor
        self.separation = separation_diameters * diameter_px / self.factor
        self.kernel = separation_kernel(max(1, round(0.5 * self.separation)))
        self.threshold = threshold
        self.config: DetectConfig | None = None

    @classmethod
    def from_config(cls, config: DetectConfig) -> SymmetryLocator:
        """The method ``config.method`` (``centroid`` or ``radial-symmetry``) with the configuration's D, separation
        and threshold."""
        locator = cls(config.method, config.diameter_px, config.separation_diameters, config.threshold)
        locator.config = config
        return locator

    def candidates(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Candidate centres (x, y) and the plate level (the shrunk frame's 5th percentile); None for a uniform
        frame."""
        small = shrink(frame, self.factor).astype(np.float32, copy=False)
        smooth = cv2.GaussianBlur(small, (0, 0), self.sigma, borderType=cv2.BORDER_REFLECT)
        found = response_peaks(smooth, self.kernel, self.threshold, self.separation, self.factor)
        return None if found is None else (*found, levels(small)[0])

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one grey frame as rows (x, y, mass, size, ecc, signal, ep); all finite."""
        found = self.candidates(frame)
        if found is None:
            return np.zeros((0, DETECTION_COLUMNS))
        start_x, start_y, plate = found
        if not len(start_x):
            return np.zeros((0, DETECTION_COLUMNS))
        starts, near = neighbours(start_x, start_y, 2.0 * (self.radius + MASK_MARGIN_PX))
        frame = np.ascontiguousarray(frame, dtype=np.float32)  # one pixel type: the kernels compile once
        # Twice: the second time from the first's centres, with the Voronoi cells drawn about them.
        x, y = start_x.copy(), start_y.copy()
        for final in (False, True):
            lost = ~np.isfinite(x)
            x[lost], y[lost] = start_x[lost], start_y[lost]
            others_x, others_y = x.copy(), y.copy()
            if self.method == "centroid":
                ep = iterative_centroid(frame, x, y, plate, self.radius, others_x, others_y, starts, near, final)
            else:
                ep = radial_symmetry(frame, x, y, self.radius, others_x, others_y, starts, near, final)
        mass = window_mass(frame, x, y, plate, self.radius, starts, near)
        return centre_rows(frame, x, y, start_x, start_y, mass, ep, plate, self.radius)
