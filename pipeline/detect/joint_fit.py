"""The accurate method: every sphere refined against the model of the whole frame, after the convolution-based
least-squares method of the authors' lab (M. D. Shattuck, Levich Institute); it also serves the estimate of D.

1. **Levels.** The plate level B and the sphere level start as the 5th and 99.5th percentiles of the frame, or, with
   ``averaged_levels`` (a dim movie, whose single pixels spread them by its noise), of the frame averaged over 5 × 5
   pixels (:func:`pipeline.detect.frame_ops.mean_levels`; on frames that are not dim it lowers the sphere level
   where defocus narrows the peaks, and the accurate method found 94.5 % of the spheres of the all-effects hard scene
   instead of 99.3 %, 10 frames, D given); B is refitted by linear least squares at every step of the fit.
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
   Of two fits closer than ``separation_diameters`` · D (two starts on one sphere), the less certain is dropped;
   in a saturated frame, where such starts are caps whose few pixels let them wander, the rest are then fitted
   again without them.
4. **Uncertainty.** ``ep`` is the standard error of the centre from the fit, √(σ̂² [(JᵀJ)⁻¹]), σ̂² the residual
   variance of the sphere's pixels, averaged over x and y.

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import dataclasses

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree

from pipeline.compiled import FASTMATH
from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import drop_duplicates, levels, mean_levels, moments, peaks, saturation
from pipeline.detect.locator import DETECTION_COLUMNS, Locator
from pipeline.particle_model import TAIL, Look, build_templates, composite, lerp, phase_of, row_spans

MISSING_GAIN = 0.02
"""A start for a sphere the model lacks must remove at least this fraction of the squared residual a whole sphere
on the plate would (:meth:`JointFitLocator.missing`): a cap whose centre lies 0.9 R beyond the frame's edge shows
about that much. Caps left out pull their neighbours' fits and so bias the estimate of D low."""

CAP_SIGNIFICANCE = 10.0
"""In a saturated frame, a start for a sphere beyond the frame's edge must remove at least this many times the
squared pixel noise (:meth:`JointFitLocator.missing`). An overexposed sphere's halo reaches beyond R, so a sphere
whose centre lies almost R beyond the edge still shows a bright column or two that pulls its neighbour inside. On the
overexposed hard scene (10 frames, D given; the larger axis) bounds from 2 to 10 give the same σ/CRLB RMS (1.13),
25 gives 1.26 and 100 gives 1.79: the caps left out are the tail."""


def _beyond_frame(xs: np.ndarray, ys: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Which centres (px) lie beyond the edge of a frame of ``shape`` (height, width)."""
    height, width = shape
    return (xs < 0) | (ys < 0) | (xs > width - 1) | (ys > height - 1)


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH)
def _gauss_newton(
    residual, used, plate, xs, ys, amps, free_amps, dadx, dady, alpha, phases, centre, spans
):  # pragma: no cover
    """One Gauss–Newton step (Δx, Δy, ΔA) per sphere on the shared residual, over the pixels ``used`` (all but the
    clipped ones the model already puts at or above their level), and the fit's variances of x and y; a sphere
    whose peak is not free (``free_amps``) takes a step in x and y only.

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
                if not used[y, x]:
                    continue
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
        unknowns = 3 if free_amps[n] else 2
        if pixels <= unknowns:
            continue
        if not free_amps[n]:
            m[2, 2] = 1.0
            m[0, 2] = m[1, 2] = m[2, 0] = m[2, 1] = 0.0
            v[2] = 0.0
        determinant = np.linalg.det(m)
        if not determinant > 1e-12 * (m[0, 0] * m[1, 1] * m[2, 2] + 1e-300):
            continue
        inverse = np.linalg.inv(m)
        step = inverse @ v
        # Element by element: for an array assigned to a slice, numba compiles an error message, about 3 s
        # for each set of compiler flags among the kernels.
        for k in range(3):
            steps[n, k] = step[k]
        noise = squares / (pixels - unknowns)
        variances[n, 0] = noise * inverse[0, 0]
        variances[n, 1] = noise * inverse[1, 1]
    return steps, variances


class JointFitLocator(Locator):
    """The accurate method: finds and fits the spheres of frames of one movie; the model templates are built once.

    Parameters
    ----------
    config
        The detection parameters.
    """

    def __init__(self, config: DetectConfig) -> None:
        super().__init__(config)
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
        self.template_power = float(np.sum(self.templates.alpha[0, 0].astype(np.float64) ** 2))

    def candidates(self, image: np.ndarray, level: float, contrast: float) -> tuple[np.ndarray, np.ndarray]:
        """Sub-pixel starting centres (x, y) of bright blobs in a float32 image: local maxima of the smoothed image
        above ``level`` + ``threshold`` · ``contrast``, at least the separation apart."""
        sigma = self.config.smoothing_diameters * self.config.diameter_px
        smooth = cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        separation = self.config.separation_diameters * self.config.diameter_px
        dilated = cv2.dilate(smooth, self.peak_kernel)
        return peaks(smooth, dilated, level + self.config.threshold * contrast, separation, 1)

    def missing(
        self,
        image: np.ndarray,
        clipped: np.ndarray | None,
        plate: float,
        top: float,
        xs: np.ndarray,
        ys: np.ndarray,
        amps: np.ndarray,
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
        misfit (the wider edge of a saturated disk) and is left out.

        In a frame with ``clipped`` pixels (censored, :meth:`_fit`) a cap beyond the edge shows only its unclipped
        rim: a second map, for spheres of the fitted spheres' median peak, adds the starts beyond the edge that
        remove at least :data:`CAP_SIGNIFICANCE` times the pixel noise's variance."""
        model = self.model(image.shape, plate, xs, ys, amps)
        if clipped is not None:  # a clipped pixel the model reaches is explained (censored, :meth:`_fit`)
            model = np.where(clipped, np.minimum(model, image), model)
        full = (top - plate) ** 2 * self.template_power
        starts = self._gain_peaks(image, model, top, MISSING_GAIN * full)
        if clipped is not None and clipped.any() and len(amps) and (~clipped).any():
            # Caps beyond the edge as bright as the spheres fitted (the clip hides how bright that is); their light
            # on the frame is a sliver a few pixels wide, far below a whole sphere's but many times the noise's.
            # The noise variance is the median squared residual of the unclipped pixels over χ²₁'s median, 0.455.
            noise = float(np.median((image - model)[~clipped] ** 2)) / 0.455
            beyond = self._gain_peaks(image, model, float(np.median(amps)), CAP_SIGNIFICANCE * noise)
            beyond = beyond[_beyond_frame(beyond[:, 0], beyond[:, 1], image.shape)]
            if len(beyond) and len(starts):  # a cap the first map found already
                separation = self.config.separation_diameters * self.config.diameter_px
                taken = cKDTree(starts).query(beyond, distance_upper_bound=separation)[0]
                beyond = beyond[~np.isfinite(taken)]
            starts = np.concatenate([starts, beyond])
        if len(starts) and len(xs):
            reach = 0.25 * self.config.diameter_px
            starts = starts[
                ~np.isfinite(cKDTree(np.column_stack([xs, ys])).query(starts, distance_upper_bound=reach)[0])
            ]
        return starts[:, 0], starts[:, 1]

    def _gain_peaks(self, image: np.ndarray, model: np.ndarray, peak: float, least: float) -> np.ndarray:
        """The starts (x, y) of :meth:`missing` for spheres of ``peak`` whose gain is at least ``least``."""
        kernel = np.ascontiguousarray(self.templates.alpha[0, 0], dtype=np.float32)
        pad = self.templates.centre
        change = np.maximum(np.float32(peak) - model, 0.0)
        weighted = cv2.copyMakeBorder(change * (image - model), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0.0)
        squared = cv2.copyMakeBorder(change * change, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0.0)
        numerator = cv2.filter2D(weighted, cv2.CV_32F, kernel, borderType=cv2.BORDER_CONSTANT)
        denominator = cv2.filter2D(squared, cv2.CV_32F, kernel * kernel, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = numerator / denominator
            gain = np.where((scale > 0.5) & (scale < 1.5), numerator * scale, 0.0).astype(np.float32)
        separation = self.config.separation_diameters * self.config.diameter_px
        found_x, found_y = peaks(gain, cv2.dilate(gain, self.peak_kernel), least, separation, 1)
        return np.column_stack([found_x, found_y]).reshape(-1, 2) - pad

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
        self,
        image: np.ndarray,
        clipped: np.ndarray | None,
        plate: float,
        xs: np.ndarray,
        ys: np.ndarray,
        amps: np.ndarray,
        iterations: int,
        free: np.ndarray | None = None,
    ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Block-Jacobi Gauss–Newton steps of every sphere against the whole frame's model, at most ``iterations``,
        until the largest step of a centre is below ``tolerance_px``.

        Each step first refits the plate level B by linear least squares: the model is μ = B T + S, with T the
        plate's transmittance Π(1 − α) and S the spheres' light, so B = Σ T (I − S) / Σ T². A percentile is a
        poor plate level in a dense packing, where the plate shows only in small gaps.

        A ``clipped`` pixel (the sensor saturated there) says only that the light was at least its value: it is
        censored (Tobit's model; J. Tobin, Econometrica 26, 24 (1958)). Where the model puts it at or above that
        value it agrees and carries no information, so it is left out; where the model puts it below, it pulls the
        model up like any other residual. Without this a saturated sphere's flat top drags its peak down to the clip
        and its modelled edge off the pixels that still see it. The peaks of the spheres not ``free`` (None: all
        are) stay as given.
        """
        variances = np.full((len(xs), 2), np.inf)
        used = np.ones(image.shape, dtype=np.bool_)
        if free is None:
            free = np.ones(len(xs), dtype=np.bool_)
        for _ in range(iterations):
            spheres = self.model(image.shape, 0.0, xs, ys, amps)
            transmittance = self.model(image.shape, 1.0, xs, ys, np.zeros_like(amps))
            if clipped is not None:
                np.logical_not(clipped & (spheres + plate * transmittance >= image), out=used)
            weight = float(np.sum(transmittance * transmittance, where=used, dtype=np.float64))
            if weight > 1.0:
                plate = float(np.sum(transmittance * (image - spheres), where=used, dtype=np.float64) / weight)
            residual = image - spheres - plate * transmittance
            steps, variances = _gauss_newton(
                residual,
                used,
                plate,
                xs,
                ys,
                amps,
                free,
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

    def _fit_frame(self, frame: np.ndarray, clipped: np.ndarray | None) -> tuple | None:
        """The fitted frame: (image, plate, x, y, peak, variances) of the spheres kept, or None without any; the
        ``clipped`` pixels (None: none) are censored (:meth:`_fit`). A cap beyond the edge of a clipped frame keeps
        the fitted spheres' median peak: its own is hidden by the clip, and left free it trades against the cap's
        position."""
        image = np.ascontiguousarray(frame, dtype=np.float32)
        plate, top = mean_levels(image) if self.config.averaged_levels else levels(image)
        if not top > plate:  # a uniform frame holds no sphere
            return None
        xs, ys = self.candidates(image, plate, top - plate)
        if len(xs) == 0:
            return None
        amps = np.full(len(xs), top, dtype=np.float64)
        start_x, start_y = xs.copy(), ys.copy()
        first = max(1, self.config.iterations // 2)
        plate, xs, ys, amps, variances = self._fit(image, clipped, plate, xs, ys, amps, first)
        extra_x, extra_y = self.missing(image, clipped, plate, top, xs, ys, amps)
        free = np.ones(len(xs) + len(extra_x), dtype=np.bool_)
        if len(extra_x):
            xs, ys = np.concatenate([xs, extra_x]), np.concatenate([ys, extra_y])
            cap_peak = top
            if clipped is not None and clipped.any():
                beyond = _beyond_frame(extra_x, extra_y, image.shape)
                free[len(free) - len(extra_x) :] = ~beyond
                cap_peak = np.where(beyond, float(np.median(amps)), top)
            amps = np.concatenate([amps, np.broadcast_to(cap_peak, extra_x.shape)])
            start_x, start_y = np.concatenate([start_x, extra_x]), np.concatenate([start_y, extra_y])
        plate, xs, ys, amps, variances = self._fit(
            image, clipped, plate, xs, ys, amps, max(1, self.config.iterations - first), free
        )
        good = self._kept(plate, xs, ys, amps, variances, start_x, start_y)
        if clipped is not None and clipped.any() and not good.all():
            # In a clipped frame a cap start that ended on a sphere fitted already, or ran off, pulled its
            # neighbours while it was in the model: they are fitted again without it. (Elsewhere the fits dropped
            # include one of two spheres overlapping out of the plane, whose partner was fitted beside it: fitted
            # again alone, it takes both: the out-of-plane hard scene's robust σ/CRLB went from 18 to 64, 10 frames.)
            xs, ys, amps, free, start_x, start_y = (a[good] for a in (xs, ys, amps, free, start_x, start_y))
            plate, xs, ys, amps, variances = self._fit(
                image, clipped, plate, xs, ys, amps, max(1, self.config.iterations - first), free
            )
            good = self._kept(plate, xs, ys, amps, variances, start_x, start_y)
        return image, plate, xs[good], ys[good], amps[good], variances[good]

    def _kept(self, plate, xs, ys, amps, variances, start_x, start_y) -> np.ndarray:
        """Which fits are spheres: finite, with a finite variance, brighter than the plate, less than D/2 from
        their start, and of two closer than the separation the more certain."""
        moved = np.hypot(xs - start_x, ys - start_y)
        good = np.isfinite(xs) & np.isfinite(ys) & (moved < 0.5 * self.config.diameter_px) & (amps > plate)
        good &= np.all(np.isfinite(variances), axis=1)
        distance = self.config.separation_diameters * self.config.diameter_px
        drop_duplicates(xs, ys, variances.sum(axis=1), good, distance)
        return good

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one frame as rows in the order of :data:`pipeline.detect.locator.COLUMNS`; all finite."""
        top = saturation(frame.dtype)
        fitted = self._fit_frame(frame, frame >= top if np.isfinite(top) else None)
        if fitted is None:
            return np.zeros((0, DETECTION_COLUMNS))
        image, plate, xs, ys, amps, variances = fitted
        mass = (amps - plate) * float(self.alpha[0, 0, 0].sum())
        ep = np.sqrt(variances.mean(axis=1))
        size, ecc = moments(image, xs, ys, np.full(len(xs), plate), 0.5 * self.config.diameter_px)
        table = np.column_stack([xs, ys, mass, size, ecc, amps - plate, ep])
        return table[np.isfinite(table).all(axis=1)]

    def misfit(self, frame: np.ndarray, valid: np.ndarray | None = None) -> float:
        """Mean squared residual of the fitted model over the frame, or over its ``valid`` pixels (digital numbers
        squared; the others, where the sensor saturated, are censored in the fit); inf without spheres."""
        fitted = self._fit_frame(frame, None if valid is None else ~valid)
        if fitted is None or not len(fitted[2]):
            return float("inf")
        image, plate, xs, ys, amps, _ = fitted
        residual = (image - self.model(image.shape, plate, xs, ys, amps)).astype(np.float64)
        if valid is not None:
            residual = residual[valid]
        return float(np.mean(residual**2)) if residual.size else float("inf")


def quick_misfit(
    image: np.ndarray,
    config: DetectConfig,
    diameter_px: float,
    valid: np.ndarray | None = None,
    iterations: int = 10,
) -> float:
    """:meth:`JointFitLocator.misfit` of a float32 frame (over its ``valid`` pixels) for spheres of
    ``diameter_px``, with coarser templates (supersample 2) and ``iterations`` steps."""
    trial = dataclasses.replace(config, diameter_px=diameter_px, supersample=2, iterations=iterations)
    return JointFitLocator(trial).misfit(image, valid)
