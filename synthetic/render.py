"""The synthetic camera: frames of the scene's window rendered from ground truth, with only the effects the scene
names, and the Cramér–Rao lower bound of every sphere's position for that rendering and noise model.

Image formation, per pixel k, in photo-electrons:

    μ_k = L_k · C_k,   C = composite over spheres of  C ← C (1 − α_i) + A_i f_i,  starting from the plate B_k,

with f_i, α_i the pixel-integrated look of sphere i (:mod:`synthetic.optics`), A_i its peak signal, B the plate
(``optics.background_e``, times the static texture with ``effects.background``) and L the illumination map
(``effects.illumination``; 1 otherwise). With ``effects.motion_blur`` the composite is averaged over
``optics.blur_samples`` instants spread evenly over the exposure, centred on the frame's instant, each sphere moving
with its recorded velocity. With ``effects.out_of_plane`` spheres are composited from the bottom plate up, so the
upper sphere hides the lower, and their apparent size and brightness follow their height.

Noise: shot noise is Poisson in μ_k (drawn exactly below :data:`POISSON_EXACT_BELOW_E` electrons, by its Gaussian
limit N(μ, μ) above), read noise N(0, σ_r²). Digitization multiplies by the gain, rounds (``quantization``) and
clips to [0, 2^bits − 1] (``saturation``).

Cramér–Rao bound: with pixel variance v_k (in DN²: g²(μ_k + σ_r²) + 1/12 for the effects that are on), the Fisher
information of sphere i's centre is I_ab = Σ_k κ_k (∂μ_k/∂θ_a)(∂μ_k/∂θ_b)/v_k (Mortensen et al., Nat. Methods 7,
377 (2010)), and crlb_x = √[I⁻¹]_xx. The derivative is that of the sphere's own term, L (A ∂f/∂θ − B ∂α/∂θ),
averaged over the exposure; a sphere that another covers in projection is treated as if uncovered (which makes the
bound optimistic where it occurs). κ_k is 1, or with ``saturation`` the share of a pixel's information that
clipping leaves, that of a censored normal value (the Tobit model): a pixel deep in saturation carries none.

Randomness: frame n's noise comes from ``numpy.random.SeedSequence([seed, 2, n])`` (see :meth:`Camera.digitize`) and
the plate texture from ``default_rng([seed, 1])``, so the same seed gives identical frames whatever the order or
thread that renders them.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter

from pipeline.parallel import ordered_map
from pipeline.particle_model import (
    TAIL,
    Look,
    Templates,
    build_templates,
    composite,
    lerp,
    phase_of,
    phase_weights,
    row_spans,
)
from pipeline.progress import NoProgress
from synthetic.noise import normal_pair
from synthetic.scene import Optics, Scene
from synthetic.simulate import height_levels_mm

SLOPE_TAIL = 1e-5
"""Template derivatives below this fraction of their largest value are left out of the Fisher information (their
squared contribution is below 1e-10 of the largest)."""
POISSON_EXACT_BELOW_E = 100.0
"""Mean signal (electrons) below which shot noise is drawn from the Poisson distribution itself."""


@numba.njit(nogil=True, cache=True, fastmath=True, inline="always")
def _gradient(
    dfdx, dfdy, dadx, dady, k, b, a, row, col, w00, w01, w10, w11, amp, plate, alpha_terms, same
):  # pragma: no cover
    """∂μ/∂x and ∂μ/∂y of one sphere's term A f − B α at one patch pixel (before illumination)."""
    if same:  # f = α (the disk look): (A − B) ∂α
        scale = amp - plate
        return (
            scale * lerp(dadx, k, b, a, row, col, w00, w01, w10, w11),
            scale * lerp(dady, k, b, a, row, col, w00, w01, w10, w11),
        )
    gx = amp * lerp(dfdx, k, b, a, row, col, w00, w01, w10, w11)
    gy = amp * lerp(dfdy, k, b, a, row, col, w00, w01, w10, w11)
    if alpha_terms:
        gx -= plate * lerp(dadx, k, b, a, row, col, w00, w01, w10, w11)
        gy -= plate * lerp(dady, k, b, a, row, col, w00, w01, w10, w11)
    return gx, gy


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
def _fisher_disk(weights, plate, xs, ys, amps, kinds, dadx, dady, phases, centre, spans):  # pragma: no cover
    """Fisher information (I_xx, I_yy, I_xy) of each sphere of the disk look (f = α) in a frame without motion
    blur: ∂μ/∂θ = (A − B) ∂α/∂θ, bilinear between the template phases; ``weights`` is L²/v per pixel.

    Each row segment is one loop over contiguous row slices, which LLVM vectorizes (1.7 × faster than indexing the
    5-D tables per pixel)."""
    height, width = weights.shape
    out = np.zeros((xs.shape[0], 3))
    for n in range(xs.shape[0]):
        ix, iy, a, b, w00, w01, w10, w11 = phase_weights(xs[n], ys[n], phases)
        k = kinds[n]
        amp = np.float32(amps[n])
        top, left = iy - centre, ix - centre
        sxx = syy = sxy = 0.0
        for row in range(dadx.shape[-2]):
            y = top + row
            if y < 0 or y >= height:
                continue
            for segment in range(0, spans.shape[1], 2):
                lo = max(spans[row, segment], -left)
                hi = min(spans[row, segment + 1], width - left)
                weight, base = weights[y, left + lo : left + hi], plate[y, left + lo : left + hi]
                ax00, ax01 = dadx[k, b, a, row, lo:hi], dadx[k, b, a + 1, row, lo:hi]
                ax10, ax11 = dadx[k, b + 1, a, row, lo:hi], dadx[k, b + 1, a + 1, row, lo:hi]
                ay00, ay01 = dady[k, b, a, row, lo:hi], dady[k, b, a + 1, row, lo:hi]
                ay10, ay11 = dady[k, b + 1, a, row, lo:hi], dady[k, b + 1, a + 1, row, lo:hi]
                for col in range(hi - lo):
                    c = amp - base[col]
                    gx = c * (w00 * ax00[col] + w01 * ax01[col] + w10 * ax10[col] + w11 * ax11[col])
                    gy = c * (w00 * ay00[col] + w01 * ay01[col] + w10 * ay10[col] + w11 * ay11[col])
                    sxx += gx * gx * weight[col]
                    syy += gy * gy * weight[col]
                    sxy += gx * gy * weight[col]
        out[n, 0] = sxx
        out[n, 1] = syy
        out[n, 2] = sxy
    return out


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
def _fisher_still(
    weights, plate, xs, ys, amps, kinds, dfdx, dfdy, dadx, dady, alpha_terms, phases, centre, spans
):  # pragma: no cover - compiled
    """Fisher information (I_xx, I_yy, I_xy) of each sphere in a frame without motion blur: ∂μ/∂θ = A ∂f/∂θ −
    B ∂α/∂θ (the second term with ``alpha_terms``), bilinear between the template phases; ``weights`` is L²/v per
    pixel. Each row segment is one loop over contiguous row slices, which LLVM vectorizes (9 × faster than
    indexing the 5-D tables per pixel, on the specular look)."""
    height, width = weights.shape
    out = np.zeros((xs.shape[0], 3))
    alpha_on = np.float32(1.0 if alpha_terms else 0.0)
    for n in range(xs.shape[0]):
        ix, iy, a, b, w00, w01, w10, w11 = phase_weights(xs[n], ys[n], phases)
        k = kinds[n]
        amp = np.float32(amps[n])
        top, left = iy - centre, ix - centre
        sxx = syy = sxy = 0.0
        for row in range(dfdx.shape[-2]):
            y = top + row
            if y < 0 or y >= height:
                continue
            for segment in range(0, spans.shape[1], 2):
                lo = max(spans[row, segment], -left)
                hi = min(spans[row, segment + 1], width - left)
                weight, base = weights[y, left + lo : left + hi], plate[y, left + lo : left + hi]
                fx00, fx01 = dfdx[k, b, a, row, lo:hi], dfdx[k, b, a + 1, row, lo:hi]
                fx10, fx11 = dfdx[k, b + 1, a, row, lo:hi], dfdx[k, b + 1, a + 1, row, lo:hi]
                fy00, fy01 = dfdy[k, b, a, row, lo:hi], dfdy[k, b, a + 1, row, lo:hi]
                fy10, fy11 = dfdy[k, b + 1, a, row, lo:hi], dfdy[k, b + 1, a + 1, row, lo:hi]
                ax00, ax01 = dadx[k, b, a, row, lo:hi], dadx[k, b, a + 1, row, lo:hi]
                ax10, ax11 = dadx[k, b + 1, a, row, lo:hi], dadx[k, b + 1, a + 1, row, lo:hi]
                ay00, ay01 = dady[k, b, a, row, lo:hi], dady[k, b, a + 1, row, lo:hi]
                ay10, ay11 = dady[k, b + 1, a, row, lo:hi], dady[k, b + 1, a + 1, row, lo:hi]
                for col in range(hi - lo):
                    shade = alpha_on * base[col]
                    gx = amp * (w00 * fx00[col] + w01 * fx01[col] + w10 * fx10[col] + w11 * fx11[col]) - shade * (
                        w00 * ax00[col] + w01 * ax01[col] + w10 * ax10[col] + w11 * ax11[col]
                    )
                    gy = amp * (w00 * fy00[col] + w01 * fy01[col] + w10 * fy10[col] + w11 * fy11[col]) - shade * (
                        w00 * ay00[col] + w01 * ay01[col] + w10 * ay10[col] + w11 * ay11[col]
                    )
                    sxx += gx * gx * weight[col]
                    syy += gy * gy * weight[col]
                    sxy += gx * gy * weight[col]
        out[n, 0] = sxx
        out[n, 1] = syy
        out[n, 2] = sxy
    return out


@numba.njit(nogil=True, cache=True, fastmath=True)
def _fisher_blurred(
    weights,
    plate,
    xs,
    ys,
    amps,
    kinds,
    dfdx,
    dfdy,
    dadx,
    dady,
    alpha_terms,
    same,
    phases,
    centre,
    margin,
    spans,
):  # pragma: no cover - compiled
    """Fisher information (I_xx, I_yy, I_xy) of each sphere under motion blur; xs, ys have shape (spheres,
    instants); ``weights`` is L²/v per pixel (illumination squared over the noise variance)."""
    height, width = weights.shape
    size = dfdx.shape[-1]
    spheres, instants = xs.shape
    span = size + 2 * margin
    out = np.zeros((spheres, 3))
    grad_x = np.zeros((span, span))
    grad_y = np.zeros((span, span))
    for n in range(spheres):
        k = kinds[n]
        amp = amps[n]
        # Motion blur: the derivative of the exposure's mean image, accumulated over instants, then squared.
        grad_x[:, :] = 0.0
        grad_y[:, :] = 0.0
        base_x = math.floor(xs[n, instants // 2]) - centre - margin
        base_y = math.floor(ys[n, instants // 2]) - centre - margin
        for m in range(instants):
            ix, a, tx = phase_of(xs[n, m], phases)
            iy, b, ty = phase_of(ys[n, m], phases)
            w00 = (1.0 - ty) * (1.0 - tx)
            w01 = (1.0 - ty) * tx
            w10 = ty * (1.0 - tx)
            w11 = ty * tx
            for row in range(size):
                gy_index = iy - centre - base_y + row
                y = base_y + gy_index
                if gy_index < 0 or gy_index >= span or y < 0 or y >= height:
                    continue
                for segment in range(0, spans.shape[1], 2):
                    for col in range(spans[row, segment], spans[row, segment + 1]):
                        gx_index = ix - centre - base_x + col
                        x = base_x + gx_index
                        if gx_index < 0 or gx_index >= span or x < 0 or x >= width:
                            continue
                        gx, gy = _gradient(
                            dfdx,
                            dfdy,
                            dadx,
                            dady,
                            k,
                            b,
                            a,
                            row,
                            col,
                            w00,
                            w01,
                            w10,
                            w11,
                            amp,
                            plate[y, x],
                            alpha_terms,
                            same,
                        )
                        grad_x[gy_index, gx_index] += gx / instants
                        grad_y[gy_index, gx_index] += gy / instants
        for gy_index in range(span):
            y = base_y + gy_index
            if y < 0 or y >= height:
                continue
            for gx_index in range(span):
                x = base_x + gx_index
                if x < 0 or x >= width:
                    continue
                weight = weights[y, x]
                gx = grad_x[gy_index, gx_index]
                gy = grad_y[gy_index, gx_index]
                out[n, 0] += gx * gx * weight
                out[n, 1] += gy * gy * weight
                out[n, 2] += gx * gy * weight
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _censored_information(mean, deviation, low, high):  # pragma: no cover - compiled
    """The Fisher information about the mean of a normal pixel value clipped to [low, high], relative to the
    unclipped 1/σ² (1 far from the limits, → 0 deep in saturation).

    Notes
    -----
    With z = (limit − mean)/σ, the Tobit model's information (Amemiya, Econometrica 41, 997 (1973)):
    Φ(z_h) − Φ(z_l) − z_h φ(z_h) + z_l φ(z_l) + φ(z_h)²/(1 − Φ(z_h)) + φ(z_l)²/Φ(z_l): the unclipped values' part
    and that of the probability of landing on each limit.
    """
    z_high = (high - mean) / deviation
    z_low = (low - mean) / deviation
    if z_high > 8.0 and z_low < -8.0:
        return 1.0
    root2 = math.sqrt(2.0)
    density_high = math.exp(-0.5 * z_high * z_high) / math.sqrt(2.0 * math.pi)
    density_low = math.exp(-0.5 * z_low * z_low) / math.sqrt(2.0 * math.pi)
    above = 0.5 * math.erfc(z_high / root2)
    below = 0.5 * math.erfc(-z_low / root2)
    value = (1.0 - above - below) - z_high * density_high + z_low * density_low
    if above > 1e-300:
        value += density_high * density_high / above
    if below > 1e-300:
        value += density_low * density_low / below
    return min(max(value, 0.0), 1.0)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _fisher_weights(expected, light, lit, gain, shot, read_sq, quantum, clipped, low, high, out):  # pragma: no cover
    """out = L² κ / max(g² (μ · shot + σ_r²) + quantum, 1e-12), in one pass, with κ the share of the information
    clipping to [low, high] DN leaves when ``clipped`` (see :meth:`Camera.fisher_weights`)."""
    height, width = expected.shape
    gain_sq = np.float32(gain * gain)
    shot_on = np.float32(1.0 if shot else 0.0)
    read32 = np.float32(read_sq)
    quantum32 = np.float32(quantum)
    floor = np.float32(1e-12)
    for y in range(height):
        for x in range(width):
            variance = gain_sq * (shot_on * max(expected[y, x], np.float32(0.0)) + read32) + quantum32
            weight = np.float32(1.0) / max(variance, floor)
            if clipped:
                weight *= np.float32(
                    _censored_information(gain * expected[y, x], math.sqrt(max(variance, floor)), low, high)
                )
            if lit:
                weight *= light[y, x] * light[y, x]
            out[y, x] = weight


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy", inline="always")
def _level(mean, deviate, read_sq, shot_on, gain, quantize, saturate, top):  # pragma: no cover - compiled
    """One pixel's recorded value: μ plus √(σ_r² + μ) times a standard normal deviate, gain, rounding, clipping."""
    value = (mean + np.sqrt(read_sq + shot_on * mean) * deviate) * gain
    if quantize:
        value = np.floor(value + np.float32(0.5))
    if saturate:
        value = min(max(value, np.float32(0.0)), top)
    return value


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
def _digitize(
    expected, key, noisy, read, shot, gain, quantize, saturate, full_scale, exact_below, out
):  # pragma: no cover
    """Noise (Gaussian limit of shot noise plus read noise, deviates of :func:`synthetic.noise.normal_pair` under
    ``key``, laid out as :func:`synthetic.noise.fill_normal` lays them) when ``noisy``, gain, rounding and
    clipping into ``out``; returns the number of pixels whose mean is below ``exact_below`` (their shot noise must
    be drawn exactly)."""
    height, width = expected.shape
    pairs = width // 2
    half = width - pairs
    low = 0
    read_sq = np.float32(read * read)
    shot_on = np.float32(1.0 if shot else 0.0)
    gain32 = np.float32(gain)
    top = np.float32(full_scale)
    zero = np.float32(0.0)
    whole = quantize and saturate
    for y in range(height):
        # Row halves as separate views: with both stores into one array the loop is not vectorized.
        mean_left, mean_right = expected[y, :pairs], expected[y, half:]
        out_left, out_right = out[y, :pairs], out[y, half:]
        if noisy:
            for x in range(pairs):
                first, second = normal_pair(key, y * half + x)
                left = _level(mean_left[x], first, read_sq, shot_on, gain32, quantize, saturate, top)
                right = _level(mean_right[x], second, read_sq, shot_on, gain32, quantize, saturate, top)
                if whole:  # through int32: a float stored straight into 8 or 16 bits is not vectorized
                    out_left[x], out_right[x] = np.int32(left), np.int32(right)
                else:
                    out_left[x], out_right[x] = left, right
            if half > pairs:
                first = normal_pair(key, y * half + pairs)[0]
                out[y, pairs] = _level(expected[y, pairs], first, read_sq, shot_on, gain32, quantize, saturate, top)
            if shot:
                for x in range(width):
                    low += expected[y, x] < exact_below
        else:
            for x in range(width):
                out[y, x] = _level(expected[y, x], zero, zero, zero, gain32, quantize, saturate, top)
    return low


@dataclass(frozen=True)
class SphereSprites:
    """The templates of a camera's sphere images, one per apparent size, stacked as (size, K + 1, K + 1, P, P)
    arrays, with the row spans the kernels visit: where any image is above :data:`TAIL` (``image_spans``) and
    where the derivatives matter (``slope_spans``)."""

    templates: Templates
    stack: dict[str, np.ndarray]
    image_spans: np.ndarray
    slope_spans: np.ndarray


@functools.lru_cache(maxsize=4)
def sphere_sprites(looks: tuple[Look, ...], supersample: int) -> SphereSprites:
    """Templates and spans for spheres of the given looks on one shared patch (cached: built once per process for
    every camera of these looks; the stacked arrays are read-only)."""
    centre = max(math.ceil(look.extent_px) + 1 for look in looks)
    templates = [build_templates(look, supersample, centre=centre) for look in looks]
    stack = {
        name: np.stack([getattr(t, name) for t in templates]) for name in ("f", "alpha", "dfdx", "dfdy", "dadx", "dady")
    }
    for array in stack.values():
        array.flags.writeable = False
    tail = np.float32(TAIL)
    image = (np.abs(stack["f"]) > tail) | (np.abs(stack["alpha"]) > tail)
    slope = sum(np.abs(stack[name]) for name in ("dfdx", "dfdy", "dadx", "dady"))
    slope = slope > SLOPE_TAIL * slope.max()
    return SphereSprites(
        templates=templates[0],
        stack=stack,
        image_spans=row_spans(image),
        slope_spans=row_spans(slope, segments=2),
    )


@dataclass(frozen=True)
class FrameInput:
    """The spheres of one frame: centres (px) and velocities (px/s), heights (mm) with out-of-plane motion."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    z: np.ndarray | None = None


class Camera:
    """Renders frames of one scene. Templates, the plate and the illumination map are built once.

    Parameters
    ----------
    scene
        The validated scene (camera, optics and effects are read from it).
    """

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        camera, optics = scene.camera, scene.optics
        self.width, self.height = camera.sensor_px
        self.gain = camera.gain_dn_per_e
        self.full_scale = float(2**camera.bit_depth - 1)
        self.dtype = self.output_dtype(scene)
        diameter_mm = scene.particles.diameter_mm
        self.z_middle_mm = 0.5 * scene.cell.gap_diameters * diameter_mm
        self.level_scales = self._level_scales()
        looks = tuple(look_for(camera.look, scene.diameter_px, optics, scale) for scale in self.level_scales)
        sprites = sphere_sprites(looks, camera.supersample)
        self.templates: Templates = sprites.templates
        self.stack = sprites.stack
        self.image_spans = sprites.image_spans
        self.slope_spans = sprites.slope_spans
        self.opaque = looks[0].opaque
        self.same_f_alpha = camera.look == "disk"
        self.plate = self._plate()
        self.plate_dn = self.plate * np.float32(self.gain)
        self.plate_visible = bool(np.any(self.plate_dn))
        self.light = self._light()
        self.exposure_instants = self._instants()
        self._buffers = threading.local()

    @staticmethod
    def output_dtype(scene: Scene) -> np.dtype:
        """uint8 frames for an 8-bit camera, uint16 for a 12- or 16-bit one; float32 without quantization or
        saturation."""
        if scene.effects.quantization and scene.effects.saturation:
            return np.dtype(np.uint8 if scene.camera.bit_depth == 8 else np.uint16)
        return np.dtype(np.float32)

    def _level_scales(self) -> np.ndarray:
        """Apparent-size factors of the sphere images: one, or one per height level with out-of-plane motion."""
        if not self.scene.effects.out_of_plane:
            return np.array([1.0])
        return 1.0 + self.scene.optics.depth_size_per_mm * (height_levels_mm(self.scene) - self.z_middle_mm)

    def _plate(self) -> np.ndarray:
        level = self.scene.optics.background_e
        plate = np.full((self.height, self.width), level, dtype=np.float32)
        if self.scene.effects.background and level > 0:
            rng = np.random.default_rng([self.scene.seed, 1])
            sigma = self.scene.optics.texture_scale_mm / self.scene.mm_per_px
            field = gaussian_filter(rng.standard_normal((self.height, self.width)), sigma, mode="wrap")
            field /= field.std()
            plate *= (1.0 + self.scene.optics.texture_contrast * field).astype(np.float32)
        return plate

    def _light(self) -> np.ndarray:
        if not self.scene.effects.illumination:
            return np.ones((self.height, self.width), dtype=np.float32)
        return illumination_map(self.width, self.height, self.scene.optics.gradient, self.scene.optics.vignetting)

    def _instants(self) -> np.ndarray:
        """Times (s) relative to the frame's instant at which the exposure is sampled."""
        if not self.scene.effects.motion_blur:
            return np.zeros(1)
        count = self.scene.optics.blur_samples
        return self.scene.camera.exposure_s * ((np.arange(count) + 0.5) / count - 0.5)

    def _spheres(self, frame: FrameInput) -> tuple[np.ndarray, ...]:
        """Order (bottom first), amplitudes and template indices of a frame's spheres."""
        amps = np.full(len(frame.x), self.scene.optics.particle_e)
        kinds = np.zeros(len(frame.x), dtype=np.int64)
        if frame.z is None:
            order = np.arange(len(frame.x))
        else:
            order = np.argsort(frame.z, kind="stable")
            amps = amps * (1.0 + self.scene.optics.depth_brightness_per_mm * (frame.z - self.z_middle_mm))
            kinds = np.abs(frame.z[:, None] - height_levels_mm(self.scene)[None, :]).argmin(axis=1)
        return order, amps, kinds

    def _scratch(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 buffer private to the calling thread, reused from frame to frame (fresh pages cost time)."""
        buffers = self._buffers.__dict__
        if name not in buffers or buffers[name].shape != shape:
            buffers[name] = np.empty(shape, dtype=np.float32)
        return buffers[name]

    def expected(self, frame: FrameInput, out: np.ndarray | None = None) -> np.ndarray:
        """The noise-free image μ in photo-electrons (float32, height × width), written into ``out`` if given."""
        order, amps, kinds = self._spheres(frame)
        instants = self.exposure_instants
        total = None
        for index, instant in enumerate(instants):
            if index == 0 and out is not None:
                layer = out
                layer[...] = self.plate
            else:
                layer = self.plate.copy()
            composite(
                layer,
                (frame.x + frame.vx * instant)[order],
                (frame.y + frame.vy * instant)[order],
                amps[order],
                kinds[order],
                self.stack["f"],
                self.stack["alpha"],
                self.opaque,
                self.same_f_alpha,
                self.templates.phases,
                self.templates.centre,
                self.image_spans,
            )
            total = layer if total is None else total + layer
        if len(instants) > 1:
            total /= len(instants)
        if self.scene.effects.illumination:
            total *= self.light
        return total

    def fisher_weights(self, expected_e: np.ndarray) -> np.ndarray:
        """L² κ/v per pixel: the illumination squared over the noise variance v in DN² for the noise effects that are
        on, v = g² (μ [shot noise] + σ_r² [read noise]) + 1/12 [quantization], at least 1e-12, times κ, the share of
        the information that clipping to the bit depth's range leaves [saturation] (float32, a buffer reused by the
        calling thread). A pixel deep in saturation tells nothing of where a sphere is."""
        effects = self.scene.effects
        weights = self._scratch("weights", expected_e.shape)
        # A recorded value rounds to the limit from half a step inside it.
        step = 0.5 if effects.quantization else 0.0
        _fisher_weights(
            expected_e,
            self.light,
            effects.illumination,
            self.gain,
            effects.shot_noise,
            self.scene.optics.read_noise_e**2 if effects.read_noise else 0.0,
            1.0 / 12.0 if effects.quantization else 0.0,
            effects.saturation,
            step,
            self.full_scale - step,
            weights,
        )
        return weights

    def digitize(self, expected_e: np.ndarray, frame_index: int) -> np.ndarray:
        """One recorded frame: noise on μ, gain, rounding and clipping for the effects that are on.

        The pixels' normal deviates are those of :mod:`synthetic.noise` under the frame's key (the first word of
        ``numpy.random.SeedSequence([seed, 2, frame])``), computed where they are used; the exact Poisson draws below
        :data:`POISSON_EXACT_BELOW_E` and their read noise come from ``numpy.random.default_rng`` of that sequence.
        """
        effects = self.scene.effects
        out = np.empty(expected_e.shape, dtype=self.dtype)
        read = self.scene.optics.read_noise_e if effects.read_noise else 0.0
        stream = np.random.SeedSequence([self.scene.seed, 2, frame_index])
        low = _digitize(
            expected_e,
            stream.generate_state(1, dtype=np.uint64)[0],
            effects.shot_noise or effects.read_noise,
            read,
            effects.shot_noise,
            self.gain,
            effects.quantization,
            effects.saturation,
            self.full_scale,
            POISSON_EXACT_BELOW_E,
            out,
        )
        if low:
            exact = expected_e < POISSON_EXACT_BELOW_E
            rng = np.random.default_rng(stream)
            mean = expected_e[exact]
            value = (rng.poisson(mean) + read * rng.standard_normal(len(mean))) * self.gain
            if effects.quantization:
                value = np.floor(value + 0.5)
            if effects.saturation:
                value = np.clip(value, 0.0, self.full_scale)
            out[exact] = value
        return out

    def crlb(self, frame: FrameInput, expected_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cramér–Rao lower bounds (px) of each sphere's x and y in this frame; NaN where the bound is undefined
        (a sphere whose image lies wholly outside the frame)."""
        _, amps, kinds = self._spheres(frame)
        instants = self.exposure_instants
        xs = frame.x[:, None] + frame.vx[:, None] * instants[None, :]
        ys = frame.y[:, None] + frame.vy[:, None] * instants[None, :]
        reach = np.max(np.abs(np.concatenate([xs - frame.x[:, None], ys - frame.y[:, None]], axis=1)), initial=0.0)
        gain = self.gain
        plate_dn = self.plate_dn
        weights = self.fisher_weights(expected_e)
        alpha_terms = self.opaque and self.plate_visible
        stack, phases, centre, spans = self.stack, self.templates.phases, self.templates.centre, self.slope_spans
        if len(instants) > 1:
            information = _fisher_blurred(
                weights,
                plate_dn,
                xs,
                ys,
                amps * gain,
                kinds,
                stack["dfdx"],
                stack["dfdy"],
                stack["dadx"],
                stack["dady"],
                alpha_terms,
                self.same_f_alpha,
                phases,
                centre,
                math.ceil(reach) + 1,
                spans,
            )
        elif self.same_f_alpha:
            information = _fisher_disk(
                weights,
                plate_dn,
                xs[:, 0],
                ys[:, 0],
                amps * gain,
                kinds,
                stack["dadx"],
                stack["dady"],
                phases,
                centre,
                spans,
            )
        else:
            information = _fisher_still(
                weights,
                plate_dn,
                xs[:, 0],
                ys[:, 0],
                amps * gain,
                kinds,
                stack["dfdx"],
                stack["dfdy"],
                stack["dadx"],
                stack["dady"],
                alpha_terms,
                phases,
                centre,
                spans,
            )
        xx, yy, xy = information[:, 0], information[:, 1], information[:, 2]
        determinant = xx * yy - xy * xy
        with np.errstate(divide="ignore", invalid="ignore"):
            crlb_x = np.sqrt(yy / determinant)
            crlb_y = np.sqrt(xx / determinant)
        undefined = ~(determinant > 0)
        crlb_x[undefined] = np.nan
        crlb_y[undefined] = np.nan
        return crlb_x, crlb_y


def look_for(kind: str, diameter_px: float, optics: Optics, scale: float = 1.0) -> Look:
    """The :class:`Look` of the scene's camera for a sphere whose apparent diameter is ``scale`` · D."""
    radius = 0.5 * diameter_px * scale
    return Look(
        kind=kind,
        radius_px=radius,
        edge_width_px=optics.edge_width_px,
        sigma_px=optics.spot_sigma_diameters * diameter_px * scale,
        ring_radius_px=radius * math.sin(math.radians(optics.light_angle_deg) / 2.0),
        highlight_width_px=optics.highlight_width_px,
        diffuse=optics.diffuse_fraction,
    )


def illumination_map(width: int, height: int, gradient: float, vignetting: float) -> np.ndarray:
    """Relative illumination: (1 + g (x − x_c)/(W − 1)) (1 − v r²/r_corner²), r from the window's centre (px)."""
    x = np.arange(width) - (width - 1) / 2.0
    y = np.arange(height) - (height - 1) / 2.0
    radius_sq = x[None, :] ** 2 + y[:, None] ** 2
    corner_sq = ((width - 1) / 2.0) ** 2 + ((height - 1) / 2.0) ** 2
    ramp = 1.0 + gradient * x[None, :] / max(width - 1, 1)
    return (ramp * (1.0 - vignetting * radius_sq / corner_sq)).astype(np.float32)


def by_frame(truth: pd.DataFrame) -> pd.DataFrame:
    """The truth ordered by frame, then particle (the table itself when it already is, as the simulator writes
    it: sorting the small cell's 34 000 rows again took about as long as rendering a frame)."""
    frame, particle = truth.frame.to_numpy(), truth.particle.to_numpy()
    step_frame, step_particle = np.diff(frame), np.diff(particle)
    if np.all((step_frame > 0) | ((step_frame == 0) & (step_particle > 0))):
        return truth
    return truth.sort_values(["frame", "particle"], kind="stable")


def frame_inputs(truth: pd.DataFrame, scene: Scene) -> tuple[np.ndarray, list[FrameInput]]:
    """Split a truth table into per-frame inputs in the scene camera's pixel coordinates."""
    origin = np.asarray(scene.window_origin_mm)
    scale = scene.mm_per_px
    table = by_frame(truth)
    frames, starts = np.unique(table.frame.to_numpy(), return_index=True)
    bounds = [*starts[1:], len(table)]
    x = (table.x_mm.to_numpy() - origin[0]) / scale - 0.5
    y = (table.y_mm.to_numpy() - origin[1]) / scale - 0.5
    vx = table.vx_mm_s.to_numpy() / scale
    vy = table.vy_mm_s.to_numpy() / scale
    z = table.z.to_numpy() if (scene.effects.out_of_plane and "z" in table) else None
    inputs = [
        FrameInput(x[a:b], y[a:b], vx[a:b], vy[a:b], None if z is None else z[a:b])
        for a, b in zip(starts, bounds, strict=True)
    ]
    return frames, inputs


def render_movie(
    truth: pd.DataFrame,
    scene: Scene,
    sink: Callable[[np.ndarray], None],
    progress: Callable[..., Any] | None = None,
    workers: int | None = None,
    with_crlb: bool = True,
) -> pd.DataFrame:
    """Render every frame of a truth table in order into ``sink`` and return the truth with the CRLB.

    Frames are rendered by ``workers`` threads (default: one per core; the kernels release the GIL) and handed to
    ``sink`` in frame order. The returned table is the truth sorted by frame and particle, with ``x, y`` in the
    scene camera's pixels and, unless ``with_crlb`` is false, ``crlb_x, crlb_y`` (px) added.
    """
    camera = Camera(scene)
    frames, inputs = frame_inputs(truth, scene)
    bounds_x, bounds_y = [], []
    with (progress or NoProgress)(total=len(frames), desc="render") as bar:

        def job(index: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
            expected = camera.expected(inputs[index], out=camera._scratch("expected", camera.plate.shape))
            image = camera.digitize(expected, int(frames[index]))
            if not with_crlb:
                return image, None, None
            return (image, *camera.crlb(inputs[index], expected))

        for image, crlb_x, crlb_y in ordered_map(job, range(len(frames)), workers):
            sink(image)
            bounds_x.append(crlb_x)
            bounds_y.append(crlb_y)
            bar.update(1)
    table = by_frame(truth.drop(columns=["crlb_x", "crlb_y"], errors="ignore")).reset_index(drop=True)
    table["x"] = np.concatenate([frame.x for frame in inputs])
    table["y"] = np.concatenate([frame.y for frame in inputs])
    if with_crlb:
        table["crlb_x"] = np.concatenate(bounds_x)
        table["crlb_y"] = np.concatenate(bounds_y)
    return table
