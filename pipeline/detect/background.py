"""The light and the plate behind the spheres: the illumination divided out of every frame (flat field), and the
plate's static texture the fast method fits against (plate map).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import cv2
import numba
import numpy as np

from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.edge_model import opacity_tables
from pipeline.detect.frame_ops import transmittance
from pipeline.detect.locator import Locator
from pipeline.parallel import ordered_map

ILLUMINATION_DEGREE = 3
"""Degree of the polynomial in x and y fitted to the spheres' brightness: the product of a linear gradient and a
quadratic vignetting is a cubic."""

ILLUMINATION_MIN_SPHERES = 30

ILLUMINATION_SIGNIFICANCE = 1e-3
"""The chance, below which the polynomial's better fit than a constant is taken as uneven light (F test)."""

ILLUMINATION_PLATE_SLOPE = 0.5

ILLUMINATION_MIN_PLATE_PX = 1000

PLATE_BARE = 0.99
"""A pixel whose transmittance through the spheres found exceeds this shows the plate alone."""


def signal_illumination(table: np.ndarray, shape: tuple[int, int], radius: float) -> np.ndarray | None:
    """The relative illumination L(x, y) (mean 1 over a frame of ``shape``) that the spheres' fitted signals A − B
    (rows of :data:`pipeline.detect.locator.COLUMNS`) follow: a polynomial of degree :data:`ILLUMINATION_DEGREE`
    in x and y fitted by least squares to the spheres at least ``radius`` inside the frame, once more without those
    3 standard deviations off, kept if it fits them significantly better than a constant
    (:data:`ILLUMINATION_SIGNIFICANCE`, F test) and positive everywhere; None otherwise (float32)."""
    from scipy.special import fdtrc  # the F distribution's survival function, without scipy.stats' 0.7 s import

    height, width = shape
    x, y, signal = table[:, 0], table[:, 1], table[:, 5]
    inside = (x >= radius) & (x <= width - 1 - radius) & (y >= radius) & (y <= height - 1 - radius)
    x, y, signal = x[inside], y[inside], signal[inside]
    if len(x) < ILLUMINATION_MIN_SPHERES:
        return None

    powers = [(i, j) for i in range(ILLUMINATION_DEGREE + 1) for j in range(ILLUMINATION_DEGREE + 1 - i)]

    def scaled(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return 2.0 * x / max(width - 1, 1) - 1.0, 2.0 * y / max(height - 1, 1) - 1.0

    u, v = scaled(x, y)
    design = np.stack([u**i * v**j for i, j in powers], axis=-1)
    keep = np.ones(len(x), dtype=bool)
    for _ in range(2):
        coefficients = np.linalg.lstsq(design[keep], signal[keep], rcond=None)[0]
        residual = signal - design @ coefficients
        keep = np.abs(residual) <= 3.0 * np.std(residual[keep])
    # Uneven only if the polynomial explains the signals better than their mean does beyond chance (F test).
    count, terms = int(keep.sum()), design.shape[1]
    if count < ILLUMINATION_MIN_SPHERES:
        return None
    fitted = float(np.sum(residual[keep] ** 2))
    flat = float(np.sum((signal[keep] - signal[keep].mean()) ** 2))
    statistic = (flat - fitted) / (terms - 1) / (fitted / (count - terms)) if fitted > 0 else np.inf
    if not fdtrc(terms - 1, count - terms, statistic) < ILLUMINATION_SIGNIFICANCE:
        return None
    u, v = scaled(np.arange(width, dtype=float)[None, :], np.arange(height, dtype=float)[:, None])
    light = np.zeros((height, width))
    for (i, j), coefficient in zip(powers, coefficients, strict=True):
        light += coefficient * (u**i * v**j)
    light /= light.mean()
    if not np.all(light > 0.05):
        return None
    return light.astype(np.float32)


def estimate_illumination(frame: np.ndarray, locator: Locator) -> np.ndarray | None:
    """The frame's relative illumination L(x, y) (mean 1 over the frame), or None where it is uniform or cannot be
    told.

    Every sphere's fitted signal A − B is proportional to the light that falls on it; a cubic polynomial in x and y is
    fitted to the signals of the spheres at least D/2 inside the frame by least squares, once more without those
    3 standard deviations off, and kept if it fits them significantly better than a constant
    (:data:`ILLUMINATION_SIGNIFICANCE`) and if the plate between the spheres follows it: the regression of the bare
    plate's pixels (transmittance above :data:`PLATE_BARE` through the spheres found in the frame divided by L, at
    least R inside the frame) on L must have a relative
    slope above :data:`ILLUMINATION_PLATE_SLOPE` (real light gives 1; the spheres' brightness following their height,
    0).
    Needs :data:`ILLUMINATION_MIN_SPHERES` spheres; the plate test needs :data:`ILLUMINATION_MIN_PLATE_PX` bare pixels.
    """
    light = signal_illumination(locator.locate_array(frame), frame.shape, 0.5 * locator.config.diameter_px)
    if light is None:
        return None
    # Light falls on the plate too; a brightness that follows the spheres alone (their heights, out of the focal
    # plane) leaves the plate flat. The plate is where no sphere is found in the frame divided by the light: dim
    # spheres in a vignetted corner may have been missed before, and would pass for plate.
    table = locator.locate_array((frame / light).astype(np.float32))
    radius_px, width_px = 0.5 * locator.config.diameter_px, locator.config.edge_width_px
    bare = transmittance(frame.shape, table[:, 0], table[:, 1], opacity_tables(radius_px, width_px)[0], radius_px)
    # Not within R of the frame's edge, where the cap of a sphere beyond it may be missed or misplaced.
    margin = math.ceil(radius_px)
    plate = np.zeros(frame.shape, dtype=bool)
    plate[margin:-margin, margin:-margin] = bare[margin:-margin, margin:-margin] > PLATE_BARE
    if plate.sum() >= ILLUMINATION_MIN_PLATE_PX:
        seen, expected = frame[plate].astype(np.float64), light[plate]
        slope = np.cov(expected, seen)[0, 1] / np.var(expected, ddof=1) / seen.mean()
        if not slope > ILLUMINATION_PLATE_SLOPE:
            return None
    return light.astype(np.float32)


class FlatFielded(Locator):
    """A locator that divides every frame by a relative illumination map before fitting it (the light falls on
    plate and spheres alike, so the quotient is the evenly lit frame); ``signal`` and ``mass`` are then in the
    units of the frame's mean light."""

    def __init__(self, locator: Locator, light: np.ndarray) -> None:
        super().__init__(locator.config)
        self.locator = locator
        self.inverse = (1.0 / light).astype(np.float32)

    def flat(self, frame: np.ndarray) -> np.ndarray:
        """The frame divided by the illumination (float32)."""
        if frame.shape != self.inverse.shape:
            raise ValueError(f"a frame of {frame.shape} against an illumination map of {self.inverse.shape}")
        return cv2.multiply(frame, self.inverse, dtype=cv2.CV_32F)

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        return self.locator.locate_array(self.flat(frame))


PLATE_MIN_WEIGHT = 3.0
"""A pixel's plate level is taken as measured where its information about it equals that of 3 bare views."""

PLATE_SMOOTHING_PX = 1.0

PLATE_FILL_PX = 4.0

PLATE_OUTLIER = 5.0

PLATE_CHECK_EVERY = 10

PLATE_GAIN = 0.98
"""The map is kept if the spheres' median ``ep`` on every :data:`PLATE_CHECK_EVERY` th frame falls below this
fraction of what it is against an even plate."""

PLATE_PLAUSIBLE = 0.5
"""A pixel's plate level farther than this fraction from the median is a sphere the locator missed, not plate."""

PLATE_EXCESS = 2.0
"""The plate is taken as textured when its per-pixel levels scatter this many times more than their noise gives
(the texture's variance as large as the noise's): an even plate scatters about as its noise does, a little more
out of the focal plane, where the spheres' own images vary."""


def estimate_plate(frames: Callable[[], Iterable[np.ndarray]], locator: FastLocator) -> np.ndarray | None:
    """The plate's relative brightness m(x, y) (median 1) seen between the spheres of the frames ``frames()`` yields,
    or None where the plate is even within its noise or too little of it is seen.

    A static background estimate that knows where the spheres are: with T_f(x, y) the plate's transmittance through
    the spheres ``locator`` finds in frame f (:func:`~pipeline.detect.frame_ops.transmittance`), each pixel is modelled
    as I_f = a (1 − T_f) + p T_f over the frames, a the spheres' brightness there and p the plate's, and (a, p) is
    solved by linear least squares per pixel — the spheres move, the plate does not, so a pixel half covered in some
    frames and bare in others tells both. A second pass leaves out the views that miss this model by more than
    :data:`PLATE_OUTLIER` times the noise. A level far from the plate's median (:data:`PLATE_PLAUSIBLE`) is a
    sphere that was not found, most often one beyond the frame's edge that stays in view, and is not taken.
    The levels are smoothed and filled where no frame showed the plate by normalized convolution (Knutsson & Westin,
    CVPR 1993) with Gaussians of :data:`PLATE_SMOOTHING_PX` and :data:`PLATE_FILL_PX`, each pixel weighted by its
    information about p. The plate is textured if the levels of the pixels where it is measured
    (:data:`PLATE_MIN_WEIGHT`) scatter more than their noise allows, Σ (p_k − p̄)² / var(p_k) per pixel above
    :data:`PLATE_EXCESS`, the noise from the fits' residuals, and if fitting the spheres against the map lowers their
    ``ep`` (:data:`PLATE_GAIN`; ``frames()`` is called a third time).
    """
    tables: list[np.ndarray] = []
    sums = None
    fitted = None

    def located(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        image = np.asarray(frame)
        table = locator.locate_array(image)[:, :2]
        return image, table, transmittance(image.shape, table[:, 0], table[:, 1], locator.transparency, locator.radius)

    def again(item: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        image, table = np.asarray(item[0]), item[1]
        return image, table, transmittance(image.shape, table[:, 0], table[:, 1], locator.transparency, locator.radius)

    for pass_index in range(2):
        sums = None
        # The frames' spheres and transmittances on every core; their sums in frame order, so the levels do not
        # depend on the threads.
        if pass_index == 0:
            views = ordered_map(located, frames())
        else:
            views = ordered_map(again, zip(frames(), tables, strict=False))
        for image, table, bare in views:
            if pass_index == 0:
                tables.append(table)
            if sums is None:
                sums = np.zeros((7, *image.shape))
            if fitted is None:
                _accumulate_plate(sums, image, bare, image, image, np.inf)
            else:
                spheres, plate, sigma = fitted
                _accumulate_plate(sums, image, bare, spheres, plate, PLATE_OUTLIER * sigma)
        if sums is None:
            return None
        solution = _plate_levels(sums)
        if solution is None:
            return None
        fitted = solution[:3]
    spheres, plate, sigma, weight = solution
    measured = weight >= PLATE_MIN_WEIGHT
    typical = float(np.median(plate[measured])) if measured.any() else 0.0
    measured &= np.abs(plate - typical) <= PLATE_PLAUSIBLE * typical
    # Whether the plate is textured is judged a diameter from the frame's edge, where spheres beyond it that were
    # not found pass for plate more often.
    margin = math.ceil(locator.config.diameter_px)
    judged = np.zeros_like(measured)
    judged[margin:-margin, margin:-margin] = measured[margin:-margin, margin:-margin]
    if judged.sum() < 100:
        return None
    level = float(np.average(plate[judged], weights=weight[judged]))
    statistic = float(np.sum(weight[judged] * (plate[judged] - level) ** 2)) / sigma**2
    pixels = int(judged.sum())
    if not statistic / (pixels - 1) > PLATE_EXCESS:
        return None

    # Only the pixels where the plate is measured enter: one barely bare view fixes p poorly and wildly.
    used = np.where(measured, weight, 0.0)

    def smoothed(width: float) -> tuple[np.ndarray, np.ndarray]:
        total = cv2.GaussianBlur(used * plate, (0, 0), width, borderType=cv2.BORDER_REFLECT)
        mass = cv2.GaussianBlur(used, (0, 0), width, borderType=cv2.BORDER_REFLECT)
        return total, mass

    near, near_weight = smoothed(PLATE_SMOOTHING_PX)
    wide, wide_weight = smoothed(PLATE_FILL_PX)
    with np.errstate(invalid="ignore", divide="ignore"):
        relative = np.where(
            near_weight >= 0.5 * PLATE_MIN_WEIGHT,
            near / near_weight,
            np.where(wide_weight > 1e-3, wide / wide_weight, level),
        )
    relative /= np.median(relative)
    # The map must make the spheres' fits better, not only the plate's: where the spheres' own images vary (out of
    # the focal plane, say), the model's misfit near their edges can pass for texture.
    checked = [frame for index, frame in enumerate(frames()) if index % PLATE_CHECK_EVERY == 0]
    against = FastLocator(locator.config, relative)
    even = np.median(np.concatenate([rows[:, 6] for rows in ordered_map(locator.locate_array, checked)]))
    textured = np.median(np.concatenate([rows[:, 6] for rows in ordered_map(against.locate_array, checked)]))
    return relative if textured < PLATE_GAIN * even else None


@numba.njit(nogil=True, cache=True)
def _accumulate_plate(sums, image, bare, spheres, plate, limit):  # pragma: no cover - compiled
    """Add one frame's views to the sums of :func:`estimate_plate` (Σ u², Σ u v, Σ v², Σ u I, Σ v I, Σ I², views;
    u = 1 − T, v = T), leaving out views whose residual from the levels ``spheres``, ``plate`` exceeds ``limit``."""
    height, width = image.shape
    for y in range(height):
        for x in range(width):
            v = bare[y, x]
            u = 1.0 - v
            value = float(image[y, x])
            if limit < np.inf and abs(value - spheres[y, x] * u - plate[y, x] * v) > limit:
                continue
            sums[0, y, x] += u * u
            sums[1, y, x] += u * v
            sums[2, y, x] += v * v
            sums[3, y, x] += u * value
            sums[4, y, x] += v * value
            sums[5, y, x] += value * value
            sums[6, y, x] += 1.0


def _plate_levels(sums: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
    """From the sums of :func:`estimate_plate`: per pixel the spheres' and the plate's levels a and p, the noise
    (the RMS residual pooled over the frame), and per pixel the information about p in units of the noise's
    variance."""
    uu, uv, vv, ui, vi, ii, views = sums
    determinant = uu * vv - uv * uv
    with np.errstate(invalid="ignore", divide="ignore"):
        solvable = determinant > 1e-6 * np.maximum(uu * vv, 1e-300)
        spheres = np.where(solvable, (vv * ui - uv * vi) / determinant, 0.0)
        # Where the spheres never reach, the plate is the mean and carries Σ T² of information.
        plate = np.where(solvable, (uu * vi - uv * ui) / determinant, vi / vv)
        weight = np.where(solvable, determinant / np.maximum(uu, 1e-300), vv)
    plate = np.where(np.isfinite(plate), plate, 0.0)
    weight = np.where(np.isfinite(weight), weight, 0.0)
    residual = ii - spheres * ui - plate * vi
    freedom = float(np.sum(views)) - 2.0 * views.size
    if not freedom > 0:
        return None
    variance = float(np.sum(residual)) / freedom
    if not variance > 0:
        return None
    return spheres, plate, math.sqrt(variance), weight
