"""The particle image model: the radial models of the looks, their pixel-integrated templates, and the kernel
that draws them.

A look gives, for the distance r (px) from a sphere's centre, its relative brightness f(r) (peak ≈ 1) and its
opacity α(r) (the fraction of the plate it hides; 0 for the transparent gaussian spot). An image of many spheres is
composited ``out ← out (1 − α) + A f``, one sphere after another (:func:`composite`). The model lives on the analysis
side because detection fits it; the synthetic camera draws with the same code.

Templates hold each look integrated over every pixel's area (``supersample`` × ``supersample`` samples per pixel)
for the sphere's centre at each of (K + 1)² sub-pixel phases, K = :data:`PHASES`, with the derivatives of f and α
with respect to the centre. A sphere at any position is drawn by bilinear interpolation between the four nearest
phases: the interpolated image's sum and first moments are exactly linear in the phase, so its intensity centroid
carries no interpolation bias, and its pixel values differ from the exact integral by O((1/K)² ∂²f/∂x²).

The ideal particle is that of the convolution-based least-squares method of the authors' lab (M. D. Shattuck,
Levich Institute): I(r) = [1 − tanh((r − D/2)/w)] / 2.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np

from pipeline.compiled import FASTMATH

PHASES = 8
"""Sub-pixel phases per pixel and axis at which templates are integrated."""
TAIL = 1e-5
"""Relative brightness below which a look's tail is cut off (0.02 electrons of a 2000-electron sphere)."""
DERIVATIVE_STEP_PX = 1e-3


@dataclass(frozen=True)
class Look:
    """The radial model of one sphere's image, in pixels.

    Parameters
    ----------
    kind
        ``"disk"``, ``"gaussian"`` or ``"specular"``.
    radius_px
        Apparent radius D/2 of the sphere.
    edge_width_px
        w of the tanh edge (disk and specular).
    sigma_px
        s of the gaussian spot.
    ring_radius_px, highlight_width_px, diffuse
        The specular look's reflection ring (radius and Gaussian width) and body brightness.
    """

    kind: str
    radius_px: float
    edge_width_px: float
    sigma_px: float
    ring_radius_px: float
    highlight_width_px: float
    diffuse: float

    @property
    def opaque(self) -> bool:
        return self.kind != "gaussian"

    @property
    def extent_px(self) -> float:
        """Distance from the centre beyond which f and α are below :data:`TAIL`."""
        if self.kind == "gaussian":
            return self.sigma_px * math.sqrt(-2.0 * math.log(TAIL))
        return self.radius_px + self.edge_width_px * 0.5 * math.log(1.0 / TAIL)

    def edge(self, r: np.ndarray) -> np.ndarray:
        """The ideal particle [1 − tanh((r − R)/w)] / 2, written with exp for accuracy in the tail."""
        return 1.0 / (1.0 + np.exp(2.0 * (r - self.radius_px) / self.edge_width_px))

    def profile(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Brightness f(r) and opacity α(r) at distances ``r`` (px)."""
        if self.kind == "gaussian":
            return np.exp(-0.5 * (r / self.sigma_px) ** 2), np.zeros_like(r)
        alpha = self.edge(r)
        if self.kind == "disk":
            return alpha, alpha
        rim = 0.7 * self.radius_px
        body = self.diffuse / (1.0 + np.exp(2.0 * (r - rim) / self.edge_width_px))
        ring = np.exp(-0.5 * ((r - self.ring_radius_px) / self.highlight_width_px) ** 2)
        return alpha * np.minimum(body + ring, 1.0), alpha


@dataclass(frozen=True)
class Templates:
    """Pixel-integrated images of one look at (K + 1)² sub-pixel phases, as float32 arrays of shape
    (K + 1, K + 1, P, P): index [b, a, row, column] for the centre at (c + b/K, c + a/K) in patch pixels
    (row, column), c = ``centre``. ``dfdx`` etc. are derivatives with respect to the centre's x and y."""

    look: Look
    phases: int
    centre: int
    f: np.ndarray
    alpha: np.ndarray
    dfdx: np.ndarray
    dfdy: np.ndarray
    dadx: np.ndarray
    dady: np.ndarray


def _pixel_means(samples: np.ndarray, supersample: int) -> np.ndarray:
    """The mean of each pixel's ``supersample``² samples of (phases, rows × s, columns × s) ``samples``: sums of
    strided slices, row samples first (numpy's mean over two axes of the 5-d view is 2.4 times slower at 8 samples,
    8.5 times at 2)."""
    rows = samples[:, 0::supersample].copy()
    for offset in range(1, supersample):
        rows += samples[:, offset::supersample]
    pooled = rows[:, :, 0::supersample].copy()
    for offset in range(1, supersample):
        pooled += rows[:, :, offset::supersample]
    return pooled / (supersample * supersample)


@functools.lru_cache(maxsize=8)
def build_templates(look: Look, supersample: int, phases: int = PHASES, centre: int = 0) -> Templates:
    """Integrate ``look`` over each pixel with ``supersample``² samples for every sub-pixel phase (cached: the
    templates of a look are built once per process). ``centre`` enlarges the patch to at least 2 centre + 1
    pixels, so that the templates of spheres of several sizes share one shape.

    Derivatives come from the radial derivative: ∂f/∂x_c = −f′(r) (x − x_c)/r, with f′ by a central difference.
    """
    centre = max(math.ceil(look.extent_px) + 1, centre)
    size = 2 * centre + 1
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    pixel = np.arange(size, dtype=np.float64)
    sample = (pixel[:, None] + offsets[None, :]).ravel()  # sample coordinates along one axis, grouped by pixel
    phase = np.arange(phases + 1) / phases
    shape = (phases + 1, phases + 1, size, size)
    opacity_is_brightness = look.kind == "disk"  # then α and its derivatives are f's, pooled once and shared
    names = ("f", "dfdx", "dfdy") if opacity_is_brightness else ("f", "alpha", "dfdx", "dfdy", "dadx", "dady")
    arrays = {name: np.empty(shape, dtype=np.float32) for name in names}
    dx = sample[None, :] - (centre + phase[:, None])  # (phase, sample) along x; the same along y
    step = DERIVATIVE_STEP_PX
    for b in range(phases + 1):
        ry = dx[b][:, None]  # (sample y, 1)
        rx = dx[:, None, :]  # (phase a, 1, sample x)
        r = np.sqrt(rx**2 + ry**2)
        safe = np.where(r > 0, r, 1.0)
        # ∂/∂x_c of g(|p − c|) = −g′(r) (p_x − c_x)/r; zero at r = 0 by symmetry.
        cos_x = np.where(r > 0, rx / safe, 0.0)
        cos_y = np.where(r > 0, ry / safe, 0.0)
        f, alpha = look.profile(r)
        f_hi, alpha_hi = look.profile(r + step)
        f_lo, alpha_lo = look.profile(np.abs(r - step))
        df_dr = (f_hi - f_lo) / (2 * step)
        fields = {"f": f, "dfdx": -df_dr * cos_x, "dfdy": -df_dr * cos_y}
        if not opacity_is_brightness:
            da_dr = (alpha_hi - alpha_lo) / (2 * step)
            fields.update(alpha=alpha, dadx=-da_dr * cos_x, dady=-da_dr * cos_y)
        for name, values in fields.items():
            arrays[name][b] = _pixel_means(values, supersample)
    if opacity_is_brightness:
        arrays.update(alpha=arrays["f"], dadx=arrays["dfdx"], dady=arrays["dfdy"])
    return Templates(look=look, phases=phases, centre=centre, **arrays)


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def phase_of(x, phases):  # pragma: no cover - compiled
    """Integer pixel, template phase index and bilinear weight of one coordinate."""
    pixel = math.floor(x)
    u = (x - pixel) * phases
    index = min(int(u), phases - 1)
    return pixel, index, u - index


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def lerp(table, k, b, a, row, col, w00, w01, w10, w11):  # pragma: no cover - compiled
    return (
        w00 * table[k, b, a, row, col]
        + w01 * table[k, b, a + 1, row, col]
        + w10 * table[k, b + 1, a, row, col]
        + w11 * table[k, b + 1, a + 1, row, col]
    )


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def phase_weights(x, y, phases):  # pragma: no cover - compiled
    """Pixel, phase indices and the four bilinear weights (float32) of a centre (x, y)."""
    ix, a, tx = phase_of(x, phases)
    iy, b, ty = phase_of(y, phases)
    # Single precision inside the patch loop lets LLVM vectorize it; positions stay double precision.
    w00 = np.float32((1.0 - ty) * (1.0 - tx))
    w01 = np.float32((1.0 - ty) * tx)
    w10 = np.float32(ty * (1.0 - tx))
    w11 = np.float32(ty * tx)
    return ix, iy, a, b, w00, w01, w10, w11


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def _composite_opaque(out, xs, ys, amps, kinds, alpha, phases, centre, spans):  # pragma: no cover - compiled
    """out ← out (1 − α) + A α for each sphere in turn (the disk look: f = α)."""
    height, width = out.shape
    one = np.float32(1.0)
    for n in range(xs.shape[0]):
        ix, iy, a, b, w00, w01, w10, w11 = phase_weights(xs[n], ys[n], phases)
        k = kinds[n]
        amp = np.float32(amps[n])
        top, left = iy - centre, ix - centre
        for row in range(alpha.shape[-2]):
            y = top + row
            if y < 0 or y >= height:
                continue
            lo, hi = max(spans[row, 0], -left), min(spans[row, 1], width - left)
            line = out[y, left + lo : left + hi]
            a00, a01 = alpha[k, b, a, row, lo:hi], alpha[k, b, a + 1, row, lo:hi]
            a10, a11 = alpha[k, b + 1, a, row, lo:hi], alpha[k, b + 1, a + 1, row, lo:hi]
            for col in range(hi - lo):
                cover = w00 * a00[col] + w01 * a01[col] + w10 * a10[col] + w11 * a11[col]
                line[col] = line[col] * (one - cover) + amp * cover


@numba.njit(nogil=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def _composite_painted(out, xs, ys, amps, kinds, f, alpha, opaque, phases, centre, spans):  # pragma: no cover
    """out ← out (1 − α) + A f for each sphere in turn (α = 0 when not ``opaque``)."""
    height, width = out.shape
    one = np.float32(1.0)
    for n in range(xs.shape[0]):
        ix, iy, a, b, w00, w01, w10, w11 = phase_weights(xs[n], ys[n], phases)
        k = kinds[n]
        amp = np.float32(amps[n])
        top, left = iy - centre, ix - centre
        for row in range(f.shape[-2]):
            y = top + row
            if y < 0 or y >= height:
                continue
            lo, hi = max(spans[row, 0], -left), min(spans[row, 1], width - left)
            line = out[y, left + lo : left + hi]
            f00, f01 = f[k, b, a, row, lo:hi], f[k, b, a + 1, row, lo:hi]
            f10, f11 = f[k, b + 1, a, row, lo:hi], f[k, b + 1, a + 1, row, lo:hi]
            a00, a01 = alpha[k, b, a, row, lo:hi], alpha[k, b, a + 1, row, lo:hi]
            a10, a11 = alpha[k, b + 1, a, row, lo:hi], alpha[k, b + 1, a + 1, row, lo:hi]
            for col in range(hi - lo):
                value = amp * (w00 * f00[col] + w01 * f01[col] + w10 * f10[col] + w11 * f11[col])
                cover = w00 * a00[col] + w01 * a01[col] + w10 * a10[col] + w11 * a11[col] if opaque else np.float32(0.0)
                line[col] = line[col] * (one - cover) + value


def composite(out, xs, ys, amps, kinds, f, alpha, opaque, same, phases, centre, spans):
    """Composite spheres into ``out`` (float32, modified in place) in the given order: out ← out (1 − α) + A f
    (α = 0 when not opaque; f is not read when ``same``, f = α), bilinear between the template phases about each
    centre (px). ``kinds`` picks each sphere's template; ``spans`` bound each patch row's non-zero columns.

    Each patch row is one loop over contiguous row slices, which LLVM vectorizes (1.5–2.3 × faster than indexing the
    5-D tables per pixel); the two looks have their own kernels because a branch between them in the row loop
    keeps numba's reference counting of the slices in the loop and costs that gain again."""
    if same:
        _composite_opaque(out, xs, ys, amps, kinds, alpha, phases, centre, spans)
    else:
        _composite_painted(out, xs, ys, amps, kinds, f, alpha, opaque, phases, centre, spans)


def row_spans(mask: np.ndarray, segments: int = 1) -> np.ndarray:
    """For each row of a template patch, up to ``segments`` half-open column ranges [lo, hi) outside which every
    template of every phase and level is zero; shape (rows, 2 · segments). With two segments a ring (the derivative
    of a disk) skips its hollow middle; the first segment then covers the row when it has no gap."""
    patch = mask.reshape(-1, *mask.shape[-2:]).any(axis=0)
    spans = np.zeros((patch.shape[0], 2 * segments), dtype=np.int64)
    for row, values in enumerate(patch):
        columns = np.flatnonzero(values)
        if not len(columns):
            continue
        gaps = np.flatnonzero(np.diff(columns) > 1)
        if segments == 2 and len(gaps):
            widest = gaps[np.argmax(np.diff(columns)[gaps])]
            spans[row] = columns[0], columns[widest] + 1, columns[widest + 1], columns[-1] + 1
        else:
            spans[row, :2] = columns[0], columns[-1] + 1
    return spans


def draw_sphere(templates: Templates, x: float, y: float, shape: tuple[int, int]) -> np.ndarray:
    """One sphere of unit peak at (x, y) px on a black image of ``shape``, drawn by the renderer's own kernel."""
    f, alpha = templates.f[None], templates.alpha[None]
    image = np.zeros(shape, dtype=np.float32)
    tail = np.float32(TAIL)
    composite(
        image,
        np.array([x]),
        np.array([y]),
        np.ones(1),
        np.zeros(1, dtype=np.int64),
        f,
        alpha,
        templates.look.opaque,
        templates.look.kind == "disk",
        templates.phases,
        templates.centre,
        row_spans((np.abs(f) > tail) | (np.abs(alpha) > tail)),
    )
    return image
