"""Detection and sub-pixel localization of spheres in one frame.

``method`` in :class:`DetectConfig` picks one of five methods, :func:`make_locator` builds it. Two fit the ideal
particle (after the convolution-based least-squares method of the authors' lab, M. D. Shattuck, Levich Institute):

* ``fast`` (the default, :mod:`pipeline.edge_fit`): every sphere fitted on its own edge annulus, neighbours held
  fixed, two Gauss–Newton steps — hundreds of frames per second. Where the first frame's spheres are not bright
  disks, the fast default becomes the profile method (:func:`method_for_look`).
* ``accurate`` (:class:`JointFitLocator`, below): every sphere refined against the model of the whole frame until no
  centre moves by ``tolerance_px``; it also serves the estimate of D.

One fits the spheres' own image, for looks the ideal particle does not describe, such as a specular steel sphere's
highlight ring:

* ``profile`` (:mod:`pipeline.profile_fit`): every sphere fitted inside its outline with the mean radial profile
  measured on the movie's first frame.

Two assume only that a sphere's image is radially symmetric (:mod:`pipeline.symmetry`):

* ``centroid``: the iterative intensity centroid (Crocker & Grier 1996);
* ``radial-symmetry``: the radial-symmetry centre (Parthasarathy 2012).

The accurate method:

1. **Levels.** The plate level B and the sphere level start as the 5th and 99.5th percentiles of the frame; B is
   refitted by linear least squares at every step of the fit.
2. **Candidates.** Local maxima of the frame smoothed with a Gaussian of σ = ``smoothing_diameters`` · D, at least
   ``separation_diameters`` · D apart, brighter than B + ``threshold`` × (sphere level − B); sub-pixel start by a
   parabola through the maximum and its neighbours.
3. **Fit.** The frame is modelled as the plate with every sphere composited on it,
   μ = B (1 − α) + A f per sphere (:mod:`pipeline.particle_model`), and each sphere's centre and peak A are refined by
   Gauss–Newton steps on the residual of the whole model, so touching and overlapping neighbours are accounted for
   (block-Jacobi: all spheres step together, then the model is redrawn). After half the steps, the spheres the
   model still lacks join the fit, started at the maxima of the squared residual one more sphere would remove
   (:meth:`JointFitLocator.missing`): caps of spheres beyond the frame's edge, whose light would pull their
   neighbours, and, out of the focal plane, spheres partly hidden by a nearer one or sharing one candidate with it.
   Of two fits closer than ``separation_diameters`` · D (two starts on one sphere), the less certain is dropped.
4. **Uncertainty.** ``ep`` is the standard error of the centre from the fit, √(σ̂² [(JᵀJ)⁻¹]), σ̂² the residual
   variance of the sphere's pixels, averaged over x and y.

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import cv2
import numba
import numpy as np
import pandas as pd
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree
from scipy.stats import f as f_distribution

from pipeline.config import bounded
from pipeline.edge_fit import EdgeFitLocator, opacity_tables, transmittance
from pipeline.particle_model import TAIL, Look, build_templates, composite, lerp, phase_of, row_spans
from pipeline.profile_fit import ProfileFitLocator, estimate_outline_diameter, measure_profile
from pipeline.symmetry import SymmetryLocator

COLUMNS = ("x", "y", "mass", "size", "ecc", "signal", "ep")
MISSING_GAIN = 0.02
"""A start for a sphere the model lacks must remove at least this fraction of the squared residual a whole sphere
on the plate would (:meth:`JointFitLocator.missing`): a cap whose centre lies 0.9 R beyond the frame's edge shows
about that much. Caps left out pull their neighbours' fits and so the estimate of D: at 0.1 it came out 0.06 px
low on the paper window at φ = 0.72 and 0.17 px low at 0.80 (D = 40.65 px), at 0.02 within 0.01 and 0.04."""


@dataclass(frozen=True)
class DetectConfig:
    """Detection parameters (defaults in ``configs/detect.toml``).

    ``method`` is ``fast``, ``accurate``, ``profile``, ``centroid`` or ``radial-symmetry`` (module docstring; the
    last three use only D, ``separation_diameters`` and ``threshold``, the profile method ``edge_width_px`` too, to
    keep its fit 2w inside the outline). ``diameter_px`` and ``edge_width_px`` describe the ideal particle fitted,
    [1 − tanh((r − D/2)/w)]/2 (``diameter_px`` 0: estimate D from the movie, :func:`estimated_diameter`). The fast
    method takes ``fast_steps`` Gauss–Newton steps, the last on every ``fast_last_stride``-th row (1; 2 is 10–25 %
    faster on frames in memory at 1.4 times the error), fitting each sphere's apparent size too with ``fit_size``
    (out-of-plane movies); the accurate one steps until no centre moves by more than ``tolerance_px``, or for at most
    ``iterations`` steps (the dense layer at φ = 0.80 needs about 20). With ``flat_field``, frames are divided by the
    illumination estimated from the first one (:func:`estimate_illumination`); with ``plate_map``, the fast method
    fits against the plate's static texture estimated from the movie (:func:`estimate_plate`).
    """

    method: Literal["fast", "accurate", "profile", "centroid", "radial-symmetry"]
    diameter_px: float = bounded(ge=0)
    edge_width_px: float = bounded(gt=0)
    look: Literal["disk"]
    smoothing_diameters: float = bounded(gt=0, le=1)
    separation_diameters: float = bounded(gt=0, le=1.5)
    threshold: float = bounded(gt=0, lt=1)
    fast_steps: int = bounded(ge=1, le=20)
    fast_last_stride: int = bounded(ge=1, le=4)
    fit_size: bool
    flat_field: bool
    plate_map: bool
    iterations: int = bounded(ge=1, le=100)
    tolerance_px: float = bounded(gt=0, le=0.5)
    supersample: int = bounded(ge=1, le=16)

    def problems(self):
        if 0 < self.diameter_px <= 4:
            yield "diameter_px", "must exceed 4 px (or be 0 to estimate D from the movie)"


@numba.njit(nogil=True, cache=True, fastmath=True)
def _gauss_newton(residual, plate, xs, ys, amps, dadx, dady, alpha, phases, centre, spans):  # pragma: no cover
    """One Gauss–Newton step (Δx, Δy, ΔA) per sphere on the shared residual, and the fit's variances of x and y.

    Model of sphere n's pixels: μ = B (1 − α) + A α, so ∂μ/∂x = (A − B) ∂α/∂x, ∂μ/∂A = α.
    """
    height, width = residual.shape
    size = alpha.shape[-1]
    count = xs.shape[0]
    steps = np.zeros((count, 3))
    variances = np.full((count, 2), np.inf)
    for n in range(count):
        ix, a, tx = phase_of(xs[n], phases)
        iy, b, ty = phase_of(ys[n], phases)
        w00 = (1.0 - ty) * (1.0 - tx)
        w01 = (1.0 - ty) * tx
        w10 = ty * (1.0 - tx)
        w11 = ty * tx
        contrast = amps[n] - plate
        top = iy - centre
        left = ix - centre
        m = np.zeros((3, 3))
        v = np.zeros(3)
        squares = 0.0
        pixels = 0
        for row in range(size):
            y = top + row
            if y < 0 or y >= height:
                continue
            for col in range(max(spans[row, 0], -left), min(spans[row, 1], width - left)):
                x = left + col
                jx = contrast * lerp(dadx, 0, b, a, row, col, w00, w01, w10, w11)
                jy = contrast * lerp(dady, 0, b, a, row, col, w00, w01, w10, w11)
                ja = lerp(alpha, 0, b, a, row, col, w00, w01, w10, w11)
                r = residual[y, x]
                m[0, 0] += jx * jx
                m[0, 1] += jx * jy
                m[0, 2] += jx * ja
                m[1, 1] += jy * jy
                m[1, 2] += jy * ja
                m[2, 2] += ja * ja
                v[0] += jx * r
                v[1] += jy * r
                v[2] += ja * r
                squares += r * r
                pixels += 1
        m[1, 0] = m[0, 1]
        m[2, 0] = m[0, 2]
        m[2, 1] = m[1, 2]
        if pixels <= 3:
            continue
        determinant = np.linalg.det(m)
        if not determinant > 1e-12 * (m[0, 0] * m[1, 1] * m[2, 2] + 1e-300):
            continue
        inverse = np.linalg.inv(m)
        steps[n] = inverse @ v
        noise = squares / (pixels - 3)
        variances[n, 0] = noise * inverse[0, 0]
        variances[n, 1] = noise * inverse[1, 1]
    return steps, variances


class JointFitLocator:
    """The accurate method: finds and fits the spheres of frames of one movie; the model templates are built once.

    Parameters
    ----------
    config
        The detection parameters.
    """

    def __init__(self, config: DetectConfig) -> None:
        if not config.diameter_px > 4:
            raise ValueError(f"a locator needs D in px, not {config.diameter_px} (see estimate_diameter)")
        self.config = config
        look = Look(
            kind=config.look,
            radius_px=config.diameter_px / 2.0,
            edge_width_px=config.edge_width_px,
            sigma_px=1.0,
            ring_radius_px=0.0,
            highlight_width_px=1.0,
            diffuse=0.0,
        )
        self.templates = build_templates(look, config.supersample)
        tail = np.float32(TAIL)
        alpha = self.templates.alpha[None]
        self.alpha = alpha
        self.dadx = self.templates.dadx[None]
        self.dady = self.templates.dady[None]
        self.spans = row_spans(np.abs(alpha) > tail)
        radius = max(1, round(config.separation_diameters * config.diameter_px / 2.0))
        self.peak_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))

    def levels(self, frame: np.ndarray) -> tuple[float, float]:
        """Plate and sphere levels: the 5th and 99.5th percentiles."""
        low, high = np.percentile(frame, [5.0, 99.5])
        return float(low), float(high)

    def candidates(self, image: np.ndarray, level: float, contrast: float) -> tuple[np.ndarray, np.ndarray]:
        """Sub-pixel starting centres (x, y) of bright blobs in a float32 image: local maxima of the smoothed image
        above ``level`` + ``threshold`` · ``contrast``, at least the separation apart."""
        sigma = self.config.smoothing_diameters * self.config.diameter_px
        smooth = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        peaks = (smooth >= cv2.dilate(smooth, self.peak_kernel)) & (smooth > level + self.config.threshold * contrast)
        rows, cols = np.nonzero(peaks)
        if len(rows) == 0:
            return np.zeros(0), np.zeros(0)
        # Flat tops give several equal maxima: keep the brightest of any group closer than the separation.
        rows, cols = _highest_apart(smooth, rows, cols, self.config.separation_diameters * self.config.diameter_px)
        return cols + _vertex(smooth, rows, cols, axis=1), rows + _vertex(smooth, rows, cols, axis=0)

    def missing(
        self, image: np.ndarray, plate: float, top: float, xs: np.ndarray, ys: np.ndarray, amps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Starts (x, y) for the spheres the fitted model of ``image`` still lacks, centres beyond the frame's edge
        included.

        A sphere of peak ``top`` composited over the model μ at p changes it by c t_p, t_p(q) = α(q − p) (top − μ(q)),
        and removes (Σ r t_p)² / Σ t_p² of the squared residual r = I − μ at the best c = Σ r t_p / Σ t_p²: both
        sums are correlations of the frame with the template α (or α²), so the whole map costs two filterings. Its
        local maxima at least the separation apart are starts where the removed residual is at least
        :data:`MISSING_GAIN` of a whole sphere's on the plate, (top − B)² Σ α², and 0.5 < c < 1.5: a sphere half
        hidden by a nearer one out of the plane, one that shares a single candidate with an overlapping neighbour
        (whose fit then sits between them), a cap of one beyond the frame's edge. A start next to a sphere the model
        has already explains little and falls below the bound; one within R/2 of a fitted centre is that sphere's own
        misfit (the wider edge of a saturated disk) and is left out."""
        kernel = np.ascontiguousarray(self.templates.alpha[0, 0], dtype=np.float32)
        pad = self.templates.centre
        model = self.model(image.shape, plate, xs, ys, amps)
        change = np.maximum(np.float32(top) - model, 0.0)
        weighted = cv2.copyMakeBorder(change * (image - model), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0.0)
        squared = cv2.copyMakeBorder(change * change, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0.0)
        numerator = cv2.filter2D(weighted, cv2.CV_32F, kernel, borderType=cv2.BORDER_CONSTANT)
        denominator = cv2.filter2D(squared, cv2.CV_32F, kernel * kernel, borderType=cv2.BORDER_CONSTANT)
        full = (top - plate) ** 2 * float(np.sum(kernel.astype(np.float64) ** 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = numerator / denominator
            gain = np.where((scale > 0.5) & (scale < 1.5), numerator * scale, 0.0).astype(np.float32)
        peaks = (gain >= cv2.dilate(gain, self.peak_kernel)) & (gain > MISSING_GAIN * full)
        rows, cols = np.nonzero(peaks)
        if len(rows) == 0:
            return np.zeros(0), np.zeros(0)
        rows, cols = _highest_apart(gain, rows, cols, self.config.separation_diameters * self.config.diameter_px)
        starts = np.column_stack([cols, rows]).astype(float) - pad
        if len(xs):
            reach = 0.25 * self.config.diameter_px
            starts = starts[
                ~np.isfinite(cKDTree(np.column_stack([xs, ys])).query(starts, distance_upper_bound=reach)[0])
            ]
        return starts[:, 0], starts[:, 1]

    def model(
        self, shape: tuple[int, int], plate: float, xs: np.ndarray, ys: np.ndarray, amps: np.ndarray
    ) -> np.ndarray:
        """The modelled frame: the plate with every sphere composited on it."""
        image = np.full(shape, plate, dtype=np.float32)
        composite(
            image,
            xs,
            ys,
            amps,
            np.zeros(len(xs), dtype=np.int64),
            self.alpha,
            self.alpha,
            True,
            True,
            self.templates.phases,
            self.templates.centre,
            self.spans,
        )
        return image

    def _fit(
        self, image: np.ndarray, plate: float, xs: np.ndarray, ys: np.ndarray, amps: np.ndarray, iterations: int
    ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Block-Jacobi Gauss–Newton steps of every sphere against the whole frame's model, at most ``iterations``,
        until the largest step of a centre is below ``tolerance_px``.

        Each step first refits the plate level B by linear least squares: the model is μ = B T + S, with T the
        plate's transmittance Π(1 − α) and S the spheres' light, so B = Σ T (I − S) / Σ T². A percentile is a
        poor plate level in a dense packing, where the plate shows only in small gaps.
        """
        variances = np.full((len(xs), 2), np.inf)
        for _ in range(iterations):
            spheres = self.model(image.shape, 0.0, xs, ys, amps)
            transmittance = self.model(image.shape, 1.0, xs, ys, np.zeros_like(amps))
            weight = float(np.sum(transmittance * transmittance, dtype=np.float64))
            if weight > 1.0:
                plate = float(np.sum(transmittance * (image - spheres), dtype=np.float64) / weight)
            residual = image - spheres - plate * transmittance
            steps, variances = _gauss_newton(
                residual,
                plate,
                xs,
                ys,
                amps,
                self.dadx,
                self.dady,
                self.alpha,
                self.templates.phases,
                self.templates.centre,
                self.spans,
            )
            # Keep steps within a pixel: the linearization holds over the edge width, not beyond.
            steps[:, :2] = np.clip(steps[:, :2], -1.0, 1.0)
            xs, ys, amps = xs + steps[:, 0], ys + steps[:, 1], amps + steps[:, 2]
            if not len(steps) or np.max(np.abs(steps[:, :2])) < self.config.tolerance_px:
                break
        return plate, xs, ys, amps, variances

    def _fit_frame(self, frame: np.ndarray) -> tuple | None:
        """The fitted frame: (image, plate, x, y, peak, variances) of the spheres kept, or None without any."""
        image = np.ascontiguousarray(frame, dtype=np.float32)
        plate, top = self.levels(image)
        if not top > plate:  # a uniform frame holds no sphere
            return None
        xs, ys = self.candidates(image, plate, top - plate)
        if len(xs) == 0:
            return None
        amps = np.full(len(xs), top, dtype=np.float64)
        start_x, start_y = xs.copy(), ys.copy()
        first = max(1, self.config.iterations // 2)
        plate, xs, ys, amps, variances = self._fit(image, plate, xs, ys, amps, first)
        extra_x, extra_y = self.missing(image, plate, top, xs, ys, amps)
        if len(extra_x):
            xs, ys = np.concatenate([xs, extra_x]), np.concatenate([ys, extra_y])
            amps = np.concatenate([amps, np.full(len(extra_x), top)])
            start_x, start_y = np.concatenate([start_x, extra_x]), np.concatenate([start_y, extra_y])
        plate, xs, ys, amps, variances = self._fit(image, plate, xs, ys, amps, max(1, self.config.iterations - first))
        limit = 0.5 * self.config.diameter_px
        moved = np.hypot(xs - start_x, ys - start_y)
        good = np.isfinite(xs) & np.isfinite(ys) & (moved < limit) & (amps > plate)
        good &= np.all(np.isfinite(variances), axis=1)
        kept = np.flatnonzero(good)
        distance = self.config.separation_diameters * self.config.diameter_px
        good[kept] = _first_of_pairs(xs[kept], ys[kept], variances[kept], distance)
        return image, plate, xs[good], ys[good], amps[good], variances[good]

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        """Detect and fit every sphere of one frame; a table with the columns of :data:`COLUMNS`."""
        fitted = self._fit_frame(frame)
        if fitted is None:
            return _empty()
        image, plate, xs, ys, amps, variances = fitted
        mass = (amps - plate) * float(self.alpha[0, 0, 0].sum())
        ep = np.sqrt(variances.mean(axis=1))
        size, ecc = _moments(image - plate, xs, ys, 0.5 * self.config.diameter_px)
        table = pd.DataFrame(
            {"x": xs, "y": ys, "mass": mass, "size": size, "ecc": ecc, "signal": amps - plate, "ep": ep}
        )
        return table[np.isfinite(table.to_numpy()).all(axis=1)].reset_index(drop=True)

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """:meth:`locate` as an array of rows in the order of :data:`COLUMNS`."""
        return self.locate(frame).to_numpy()

    def misfit(self, frame: np.ndarray) -> float:
        """Mean squared residual of the fitted model over the frame (digital numbers squared); inf without spheres."""
        fitted = self._fit_frame(frame)
        if fitted is None or not len(fitted[2]):
            return float("inf")
        image, plate, xs, ys, amps, _ = fitted
        residual = image - self.model(image.shape, plate, xs, ys, amps)
        return float(np.mean(residual.astype(np.float64) ** 2))


def estimate_diameter(frame: np.ndarray, config: DetectConfig, tolerance_px: float = 0.02) -> float:
    """The sphere diameter D in px that fits one frame best, for movies whose D is not known.

    A first guess is twice the median of the local maxima of the distance transform of the frame thresholded halfway
    between plate and spheres (the inscribed radius of each disk, whether or not it touches others; a few per cent
    low). Then D is the minimum of the fit's mean squared residual (:meth:`JointFitLocator.misfit`) over
    [0.9, 1.25] × that guess, by Brent's bounded search (:func:`scipy.optimize.minimize_scalar`) to
    ``tolerance_px``, with coarser templates (supersample 2) and at most 10 steps.

    Raises
    ------
    ValueError
        If the frame shows no sphere.
    """
    image = np.ascontiguousarray(frame, dtype=np.float32)
    low, high = np.percentile(image, [5.0, 99.5])
    if not high > low:
        raise ValueError("the frame is uniform")
    mask = (image > 0.5 * (low + high)).astype(np.uint8)
    distance = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    peaks = distance[(distance >= cv2.dilate(distance, np.ones((3, 3), np.uint8))) & (distance > 2.0)]
    if not len(peaks):
        raise ValueError("no sphere of more than 4 px is seen")
    guess = 2.0 * float(np.median(peaks))

    best = minimize_scalar(
        lambda diameter: _quick_misfit(image, config, diameter),
        bounds=(0.9 * guess, 1.25 * guess),
        method="bounded",
        options={"xatol": tolerance_px},
    )
    return float(best.x)


OUTLINE_DISAGREEMENT = 0.1
"""An outline D (:func:`pipeline.profile_fit.estimate_outline_diameter`) further than this fraction from the
bright-disk fit's shows that the fit took a feature inside the spheres (a highlight) for them."""


def estimated_diameter(frame: np.ndarray, config: DetectConfig) -> tuple[float, str]:
    """D in px for a movie whose D is not known, and how it was found: the bright-disk fit
    (:func:`estimate_diameter`), unless the outline of the spheres' mean image
    (:func:`pipeline.profile_fit.estimate_outline_diameter`) differs from it by more than
    :data:`OUTLINE_DISAGREEMENT` — the specular look, whose highlight the disk fit takes for a 6.0–6.8-px disk. On
    the paper window (D = 40.65 px, φ = 0.5–0.8) the outline gives 40.66–40.70 px on the disk look and 40.67–40.68
    on the specular one.

    Raises
    ------
    ValueError
        If the frame shows no sphere.
    """
    disk = estimate_diameter(frame, config)
    outline = estimate_outline_diameter(frame, config.separation_diameters, config.threshold)
    if outline is not None and abs(disk - outline) > OUTLINE_DISAGREEMENT * outline:
        return outline, f"the outline of the spheres' mean image; the bright-disk fit gave {disk:.2f} px"
    return disk, "the bright-disk fit"


def _quick_misfit(image: np.ndarray, config: DetectConfig, diameter_px: float) -> float:
    """:meth:`JointFitLocator.misfit` of a float32 frame for spheres of ``diameter_px``, with coarser templates
    (supersample 2) and at most 10 steps."""
    trial = dataclasses.replace(config, diameter_px=diameter_px, supersample=2, iterations=min(config.iterations, 10))
    return JointFitLocator(trial).misfit(image)


def unexplained_ratio(frame: np.ndarray, config: DetectConfig) -> float:
    """The ideal-particle fit's mean squared residual over one frame (:meth:`JointFitLocator.misfit`, spheres of
    ``config.diameter_px``) over the frame's pixel noise variance σ², σ from the median absolute deviation of the
    differences of neighbouring pixels along rows (σ² = (1.4826 MAD)² / 2; the edges are too few to move it).

    Measured on rendered frames: 0.5–1.3 for bright disks in the focal plane (with uneven light or a textured plate
    too), 8.9 for spheres moving out of the plane, 82 for gaussian spots (D given), 25 for specular spheres (D
    estimated by the disk fit alone)."""
    image = np.ascontiguousarray(frame, dtype=np.float32)
    steps = np.diff(image, axis=1)
    mad = float(np.median(np.abs(steps - np.median(steps))))
    noise = (1.4826 * mad) ** 2 / 2.0
    if not noise > 0:
        return float("nan")
    return _quick_misfit(image, config, config.diameter_px) / noise


class FastLocator:
    """The fast method (:class:`pipeline.edge_fit.EdgeFitLocator`) behind the interface of :class:`JointFitLocator`;
    ``plate_map`` is the plate's relative brightness per pixel (:func:`estimate_plate`), None for an even plate."""

    def __init__(self, config: DetectConfig, plate_map: np.ndarray | None = None) -> None:
        if not config.diameter_px > 4:
            raise ValueError(f"a locator needs D in px, not {config.diameter_px} (see estimate_diameter)")
        self.config = config
        self.edges = EdgeFitLocator(
            diameter_px=config.diameter_px,
            edge_width_px=config.edge_width_px,
            separation_diameters=config.separation_diameters,
            threshold=config.threshold,
            steps=config.fast_steps,
            last_stride=config.fast_last_stride,
            fit_size=config.fit_size,
            plate_map=plate_map,
        )

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one frame as rows in the order of :data:`COLUMNS`; all finite."""
        return self.edges.locate_array(frame)

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        """Every sphere of one frame; a table with the columns of :data:`COLUMNS`."""
        return pd.DataFrame(self.locate_array(frame), columns=list(COLUMNS))


class ProfileMethodLocator:
    """The profile method (:class:`pipeline.profile_fit.ProfileFitLocator`) behind the interface of
    :class:`JointFitLocator`, with the spheres' profile measured on ``frame`` (the movie's first)."""

    def __init__(self, config: DetectConfig, frame: np.ndarray) -> None:
        if not config.diameter_px > 4:
            raise ValueError(f"a locator needs D in px, not {config.diameter_px} (see estimate_diameter)")
        self.config = config
        profile = measure_profile(
            frame, config.diameter_px, config.separation_diameters, config.threshold, config.edge_width_px
        )
        if profile is None:
            raise ValueError("no spheres to measure their profile on")
        self.profile = ProfileFitLocator(
            config.diameter_px, config.separation_diameters, config.threshold, config.edge_width_px, profile
        )

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one frame as rows in the order of :data:`COLUMNS`; all finite."""
        return self.profile.locate_array(frame)

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        """Every sphere of one frame; a table with the columns of :data:`COLUMNS`."""
        return pd.DataFrame(self.locate_array(frame), columns=list(COLUMNS))


class SymmetryMethodLocator:
    """The model-free methods (:class:`pipeline.symmetry.SymmetryLocator`) behind the interface of
    :class:`JointFitLocator`."""

    def __init__(self, config: DetectConfig) -> None:
        if not config.diameter_px > 4:
            raise ValueError(f"a locator needs D in px, not {config.diameter_px} (see estimate_diameter)")
        self.config = config
        self.symmetry = SymmetryLocator(
            config.method, config.diameter_px, config.separation_diameters, config.threshold
        )

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one frame as rows in the order of :data:`COLUMNS`; all finite."""
        return self.symmetry.locate_array(frame)

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        """Every sphere of one frame; a table with the columns of :data:`COLUMNS`."""
        return pd.DataFrame(self.locate_array(frame), columns=list(COLUMNS))


Locator = FastLocator | JointFitLocator | ProfileMethodLocator | SymmetryMethodLocator


def make_locator(config: DetectConfig, first_frame: np.ndarray | None = None) -> Locator:
    """The locator of ``config.method``; the profile method measures the spheres' profile on ``first_frame``
    (ValueError without one, or when it holds no sphere)."""
    if config.method == "fast":
        return FastLocator(config)
    if config.method == "accurate":
        return JointFitLocator(config)
    if config.method == "profile":
        if first_frame is None:
            raise ValueError("the profile method measures the spheres' profile on a first frame; none was given")
        return ProfileMethodLocator(config, first_frame)
    return SymmetryMethodLocator(config)


def method_for_look(frame: np.ndarray | None, config: DetectConfig) -> tuple[str, float]:
    """The method that fits ``frame``'s spheres, and the share of bright pixels that chose it: the fast default
    becomes the profile method when under :data:`DISK_LOOK_MIN_BRIGHT` of the pixels within D/2 of the centres it
    finds are bright (:func:`bright_share`; bright disks 0.93–0.96, a specular sphere's highlight ring 0.15). Other
    methods, and a frame without spheres (NaN), keep theirs."""
    if config.method != "fast" or frame is None:
        return config.method, float("nan")
    share = bright_share(frame, FastLocator(config).locate_array(frame), config.diameter_px)
    return ("profile" if share < DISK_LOOK_MIN_BRIGHT else "fast"), share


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
    table = locator.locate_array(frame)
    height, width = frame.shape
    radius = 0.5 * locator.config.diameter_px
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
    if not f_distribution.sf(statistic, terms - 1, count - terms) < ILLUMINATION_SIGNIFICANCE:
        return None
    u, v = scaled(np.arange(width, dtype=float)[None, :], np.arange(height, dtype=float)[:, None])
    light = np.zeros((height, width))
    for (i, j), coefficient in zip(powers, coefficients, strict=True):
        light += coefficient * (u**i * v**j)
    light /= light.mean()
    if not np.all(light > 0.05):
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


class FlatFielded:
    """A locator that divides every frame by a relative illumination map before fitting it (the light falls on
    plate and spheres alike, so the quotient is the evenly lit frame); ``signal`` and ``mass`` are then in the
    units of the frame's mean light."""

    def __init__(self, locator: Locator, light: np.ndarray) -> None:
        self.locator = locator
        self.config = locator.config
        self.inverse = (1.0 / light).astype(np.float32)

    def flat(self, frame: np.ndarray) -> np.ndarray:
        """The frame divided by the illumination (float32)."""
        if frame.shape != self.inverse.shape:
            raise ValueError(f"a frame of {frame.shape} against an illumination map of {self.inverse.shape}")
        return cv2.multiply(frame, self.inverse, dtype=cv2.CV_32F)

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        return self.locator.locate_array(self.flat(frame))

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        return self.locator.locate(self.flat(frame))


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
(the texture's variance as large as the noise's). Measured a diameter from the frame's edge over 84 frames: an
untextured plate gives 0.001–0.43 (the paper window at φ = 0.60–0.80, the small cell's at 0.50 and at 0.72 with
uneven light divided out) and 1.49 out of the focal plane (``fit_size``), the scenes' ``background`` 6.1–6.5."""


def estimate_plate(frames: Callable[[], Iterable[np.ndarray]], locator: FastLocator) -> np.ndarray | None:
    """The plate's relative brightness m(x, y) (median 1) seen between the spheres of the frames ``frames()`` yields,
    or None where the plate is even within its noise or too little of it is seen.

    A static background estimate that knows where the spheres are: with T_f(x, y) the plate's transmittance through
    the spheres ``locator`` finds in frame f (:func:`pipeline.edge_fit.transmittance`), each pixel is modelled as
    I_f = a (1 − T_f) + p T_f over the frames, a the spheres' brightness there and p the plate's, and (a, p) is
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
    tables = []
    sums = None
    fitted = None
    for pass_index in range(2):
        sums = None
        for index, frame in enumerate(frames()):
            image = np.asarray(frame)
            if pass_index == 0:
                tables.append(locator.locate_array(frame)[:, :2])
            elif index >= len(tables):
                break
            xs, ys = tables[index][:, 0], tables[index][:, 1]
            bare = transmittance(image.shape, xs, ys, locator.edges.transparency, locator.edges.radius)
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
    even = np.median(np.concatenate([locator.locate_array(frame)[:, 6] for frame in checked]))
    textured = np.median(np.concatenate([against.locate_array(frame)[:, 6] for frame in checked]))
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


DISK_LOOK_MIN_BRIGHT = 0.5
"""Below this bright share of the disks found, the spheres do not look like the bright disks the fits assume."""
DISK_MODEL_MAX_UNEXPLAINED = 4.0
"""Above this :func:`unexplained_ratio`, the ideal-particle model does not describe the frame (twice the largest
ratio measured on bright disks in the focal plane)."""


def bright_share(frame: np.ndarray, table: np.ndarray, diameter_px: float) -> float:
    """The share of the pixels within D/2 of the centres found (rows of :data:`COLUMNS`) that are brighter than
    halfway between the frame's plate and sphere levels (its 5th and 99.5th percentiles): about 0.9 for the bright
    disks the ideal-particle fits assume, far less for a specular sphere's highlight ring or a gaussian spot; NaN
    without a sphere."""
    height, width = frame.shape
    covered = np.zeros((height, width), dtype=np.uint8)
    shift = 4  # cv2.circle's fixed-point bits: centres and radius to 1/16 px
    for x, y in table[:, :2]:
        centre = (round(x * 2**shift), round(y * 2**shift))
        cv2.circle(covered, centre, round(0.5 * diameter_px * 2**shift), 1, thickness=-1, shift=shift)
    inside = covered > 0
    if not inside.any():
        return float("nan")
    low, high = np.percentile(frame, [5.0, 99.5])
    return float(np.mean(frame[inside] > 0.5 * (low + high)))


def _highest_apart(
    field: np.ndarray, rows: np.ndarray, cols: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """The maxima (rows, cols) of ``field``, highest first, without those closer than ``reach`` px to a higher one
    (flat tops give several equal maxima)."""
    order = np.argsort(-field[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    keep = np.ones(len(rows), dtype=bool)
    points = np.column_stack([cols, rows])
    for index, neighbours in enumerate(cKDTree(points).query_ball_point(points, reach)):
        if keep[index]:
            for other in neighbours:
                if other > index:
                    keep[other] = False
    return rows[keep], cols[keep]


def _first_of_pairs(xs: np.ndarray, ys: np.ndarray, variances: np.ndarray, distance: float) -> np.ndarray:
    """Which fits to keep where two lie closer than ``distance`` px (two starts that found one sphere): of each such
    pair, the one with the smaller position variance."""
    keep = np.ones(len(xs), dtype=bool)
    if len(xs) < 2:
        return keep
    spread = variances.sum(axis=1)
    for a, b in sorted(cKDTree(np.column_stack([xs, ys])).query_pairs(distance)):
        if keep[a] and keep[b]:
            keep[b if spread[b] > spread[a] else a] = False
    return keep


def _vertex(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, axis: int) -> np.ndarray:
    """Offset of the vertex of the parabola through a maximum and its two neighbours along ``axis`` (±0.5 px)."""
    height, width = image.shape
    if axis == 1:
        before = image[rows, np.maximum(cols - 1, 0)]
        after = image[rows, np.minimum(cols + 1, width - 1)]
    else:
        before = image[np.maximum(rows - 1, 0), cols]
        after = image[np.minimum(rows + 1, height - 1), cols]
    centre = image[rows, cols]
    curvature = before - 2.0 * centre + after
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(curvature < 0, 0.5 * (before - after) / curvature, 0.0)
    return np.clip(offset, -0.5, 0.5)


def _moments(image: np.ndarray, xs: np.ndarray, ys: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Radius of gyration and eccentricity of the plate-subtracted brightness within ``radius`` of each centre."""
    height, width = image.shape
    reach = math.ceil(radius)
    size = np.zeros(len(xs))
    ecc = np.zeros(len(xs))
    offsets = np.arange(-reach, reach + 1)
    for n, (x, y) in enumerate(zip(xs, ys, strict=True)):
        rows = np.clip(round(y) + offsets, 0, height - 1)
        cols = np.clip(round(x) + offsets, 0, width - 1)
        patch = np.clip(image[np.ix_(rows, cols)], 0.0, None)
        dy = rows[:, None] - y
        dx = cols[None, :] - x
        inside = dx**2 + dy**2 <= radius**2
        weight = np.where(inside, patch, 0.0)
        total = weight.sum()
        if total <= 0:
            size[n], ecc[n] = np.nan, np.nan
            continue
        mxx = (weight * dx**2).sum() / total
        myy = (weight * dy**2).sum() / total
        mxy = (weight * dx * dy).sum() / total
        size[n] = math.sqrt(mxx + myy)
        ecc[n] = math.sqrt((mxx - myy) ** 2 + 4 * mxy**2) / (mxx + myy) if mxx + myy > 0 else np.nan
    return size, ecc


def _empty() -> pd.DataFrame:
    return pd.DataFrame({name: np.zeros(0) for name in COLUMNS})
