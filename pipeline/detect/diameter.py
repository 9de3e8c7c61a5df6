"""The sphere diameter D in px of a movie whose D is not known: the bright-disk fit, and the outline of the spheres'
mean image for looks the disk fit misreads.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import levels
from pipeline.detect.joint_fit import quick_misfit
from pipeline.detect.profile_fit import PROFILE_BIN_PX, RadialProfile, profile_about
from pipeline.detect.quality import MIN_LIGHT_CONTRAST, light_contrast
from pipeline.detect.symmetry import SymmetryLocator

GUESS_BOUNDS = (0.9, 1.25)
"""D is searched over this range of the outline's guess (:func:`estimate_diameter`), a few per cent low."""
DIM_GUESS_BOUNDS = (0.75, 1.25)
"""... and over this range of the spacing's guess in a dim frame: a layer's spacing exceeds D by 0 to 30 %. On the
dim hard scene (φ = 0.80, D = 40.65 px) the misfit falls steadily to its one minimum across the whole range, at
40.66 px."""

REFINE_ITERATIONS = 30
"""Steps of the whole-frame fit at each D tried by :func:`refine_diameter`. A fit stopped before it converges leaves
a misfit that jumps by several per cent between neighbouring D, and a search settles in one of its dips: on the dense
back-lit layer (φ = 0.80, first three frames) the search of 10 steps gave D 0.09–0.35 % low, of 20 steps 0.07–0.49 %,
of 30 steps 0.04–0.06 %."""

REFINE_STEP = 0.005
"""The refinement's three D lie this fraction of D apart: the quick search's D lies within about 0.5 % of the
minimum."""

REFINE_ROUNDS = 3
"""At most this many moves of the three D towards the least misfit: three steps of :data:`REFINE_STEP` cover the quick
search's spread."""


def estimate_diameter(frame: np.ndarray, config: DetectConfig, tolerance_px: float = 0.02) -> float:
    """The sphere diameter D in px that fits one frame best, for movies whose D is not known.

    A first guess is twice the median of the local maxima of the distance transform of the frame thresholded halfway
    between plate and spheres (the inscribed radius of each disk, whether or not it touches others; a few per cent
    low), searched over :data:`GUESS_BOUNDS` × that guess. In a frame too dim for that
    (:func:`pipeline.detect.quality.light_contrast` under
    :data:`~pipeline.detect.quality.MIN_LIGHT_CONTRAST`), whose noise cuts the thresholded disks into specks, the
    guess is the spheres' spacing over :data:`SPACING_TO_DIAMETER` (:func:`spacing_px`), searched over
    :data:`DIM_GUESS_BOUNDS` × it, and the fit reads its levels on the frame averaged over a few pixels
    (``averaged_levels``). Then D is the minimum of the fit's mean squared residual
    (:meth:`pipeline.detect.joint_fit.JointFitLocator.misfit`) over that range, by Brent's bounded search
    (:func:`scipy.optimize.minimize_scalar`) to ``tolerance_px``, with coarser templates (supersample 2) and
    10 steps (:func:`refine_diameter` takes it further).

    Raises
    ------
    ValueError
        If the frame shows no sphere, or features too large for ten of them to fit in it
        (:data:`pipeline.detect.quality.MIN_SPHERES_INSIDE`).
    """
    from scipy.optimize import minimize_scalar  # imported on use: it is slow to import and rarely needed

    image = np.ascontiguousarray(frame, dtype=np.float32)
    low, high = levels(image)
    if not high > low:
        raise ValueError("the frame is uniform")
    if light_contrast(frame) < MIN_LIGHT_CONTRAST:
        spacing = spacing_px(image)
        if spacing is None:
            raise ValueError("the frame is too dim to show its spheres' outlines, and shows no spacing of spheres")
        guess, bounds = spacing / SPACING_TO_DIAMETER, DIM_GUESS_BOUNDS
        config = dataclasses.replace(config, averaged_levels=True)
    else:
        mask = (image > 0.5 * (low + high)).astype(np.uint8)
        distance = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        peaks = distance[(distance >= cv2.dilate(distance, np.ones((3, 3), np.uint8))) & (distance > 2.0)]
        if not len(peaks):
            raise ValueError("no sphere of more than 4 px is seen")
        guess, bounds = 2.0 * float(np.median(peaks)), GUESS_BOUNDS
    if guess > min(image.shape) / 3.0:
        raise ValueError(
            f"its round features are {guess:.0f} px across, more than a third of the frame's shorter side, too few "
            "to be a layer of spheres"
        )

    best = minimize_scalar(
        lambda diameter: quick_misfit(image, config, diameter),
        bounds=(bounds[0] * guess, bounds[1] * guess),
        method="bounded",
        options={"xatol": tolerance_px},
    )
    return float(best.x)


def refine_diameter(frame: np.ndarray, config: DetectConfig, diameter_px: float) -> float:
    """D (px) refined from :func:`estimate_diameter`'s ``diameter_px`` on the same frame: the vertex of the parabola
    through the misfit of the fit in :data:`REFINE_ITERATIONS` steps at D and D (1 ± :data:`REFINE_STEP`), once the
    middle one is the least (the three move a step towards the least otherwise, at most :data:`REFINE_ROUNDS` times;
    then the least is taken). The quick search's fits are not converged in a dense layer, and its D may sit in a dip
    of their misfit; the polarity is decided on the quick search's D, so that the decisions it feeds stay as they
    were measured."""
    image = np.ascontiguousarray(frame, dtype=np.float32)
    step = REFINE_STEP * diameter_px
    misfits: dict[int, float] = {}

    def misfit(offset: int) -> float:
        if offset not in misfits:
            value = quick_misfit(image, config, diameter_px + offset * step, iterations=REFINE_ITERATIONS)
            misfits[offset] = value if np.isfinite(value) else np.inf
        return misfits[offset]

    middle = 0
    for _ in range(REFINE_ROUNDS):
        left, centre, right = misfit(middle - 1), misfit(middle), misfit(middle + 1)
        if not np.isfinite(centre):
            return diameter_px
        if centre <= min(left, right):
            curvature = left - 2.0 * centre + right
            shift = 0.5 * (left - right) / curvature if 0 < curvature < np.inf else 0.0
            return float(diameter_px + (middle + shift) * step)
        middle += -1 if left < right else 1
    best = min(misfits, key=misfits.get)
    return float(diameter_px + best * step)


DISK_MIN_SPACINGS = 0.5
"""A bright-disk fit of at least this many spacings (:func:`spacing_px`) took the spheres themselves, not a feature
inside them (a specular highlight gives 0.13–0.16): near close packing, where neighbours touch all round, and where
spheres overlap out of the plane, their mean image's outline merges with the neighbours' and lies too far out."""

OUTLINE_DISAGREEMENT = 0.1
"""An outline D (:func:`estimate_outline_diameter`) further than this fraction from the
bright-disk fit's shows that the fit took a feature inside the spheres (a highlight) for them."""


def estimated_diameter(frame: np.ndarray, config: DetectConfig) -> tuple[float, str]:
    """D in px for a movie whose D is not known, and how it was found: the bright-disk fit
    (:func:`estimate_diameter`), unless the outline of the spheres' mean image
    (:func:`estimate_outline_diameter`) differs from it by more than :data:`OUTLINE_DISAGREEMENT` and the disk fit is
    narrower than :data:`DISK_MIN_SPACINGS` of the spheres' spacing — the specular look, whose highlight the disk fit
    takes for a small disk.

    Raises
    ------
    ValueError
        If the frame shows no sphere.
    """
    disk = estimate_diameter(frame, config)
    outline = estimate_outline_diameter(frame, config.separation_diameters, config.threshold)
    if outline is not None and abs(disk - outline) > OUTLINE_DISAGREEMENT * outline:
        spacing = spacing_px(frame)
        if spacing is None or disk < DISK_MIN_SPACINGS * spacing:
            return outline, f"the outline of the spheres' mean image; the bright-disk fit gave {disk:.2f} px"
        return (
            disk,
            f"{BRIGHT_DISK_FIT} (the spheres lie {spacing:.1f} px apart, too close for an outline of {outline:.1f})",
        )
    return disk, BRIGHT_DISK_FIT


BRIGHT_DISK_FIT = "the bright-disk fit"
"""How :func:`estimated_diameter` says D came from :func:`estimate_diameter` (the start of it)."""


def refined_estimate(frame: np.ndarray, config: DetectConfig, estimate: tuple[float, str]) -> tuple[float, str]:
    """:func:`estimated_diameter`'s ``estimate`` (D in px, how) for ``frame``, its D refined there by
    :func:`refine_diameter` where it came from the bright-disk fit. An outline's D is kept: the outline is taken
    where the disk model does not describe the spheres."""
    diameter, how = estimate
    if how.startswith(BRIGHT_DISK_FIT):
        return refine_diameter(frame, config, diameter), how
    return estimate


SPACING_TO_DIAMETER = 1.1
"""A first D from the spheres' typical spacing (:func:`spacing_px`): in a dense layer the spacing exceeds D by a few
to a few tens of per cent, and the outline's rounds correct the rest."""

OUTLINE_CONTRAST = 0.1
"""The outline is the outermost edge of the profile across which it changes by this fraction of its range."""

OUTLINE_SMOOTHING_PX = 0.5
"""σ of the Gaussian smoothing of |T′| before its maxima are looked for (a tanh edge of w = 1.5 px keeps one)."""

OUTLINE_MIN_PIXELS = 20

OUTLINE_GUARD_PX = 4.0
"""The outline's profile takes only pixels this much nearer to the sphere than to any other: beyond R, the edge of a
neighbour in contact would otherwise brighten (or darken) the profile and move the outline out by 0.3 px."""

OUTLINE_ROUNDS = 2

OUTLINE_MAX_SPACINGS = 1.25
"""An outline wider than this many spacings is not the spheres' (projections overlap down to 0.8 D, so D is at most
1.25 times their spacing): where the centres miss spheres (dim ones in a vignetted corner), their light joins their
neighbours' cells and shows an edge further out."""


def spacing_px(frame: np.ndarray) -> float | None:
    """The spheres' typical centre-to-centre distance in ``frame`` (px): the highest maximum, beyond its first
    minimum, of the frame's autocorrelation averaged over directions (each lag normalized by its overlap, lags up to
    a third of the frame's shorter side) — the nearest neighbours' ring; None where it has none."""
    image = np.asarray(frame, dtype=np.float64)
    image = image - image.mean()
    height, width = image.shape
    spectrum = np.fft.rfft2(image, s=(2 * height, 2 * width))
    correlation = np.fft.irfft2(spectrum * np.conj(spectrum), s=(2 * height, 2 * width))
    most = min(height, width) // 3
    lags_y = np.arange(0, most + 1)
    lags_x = np.arange(-most, most + 1)
    block = correlation[np.ix_(lags_y, lags_x % (2 * width))]
    overlap = (height - lags_y)[:, None] * (width - np.abs(lags_x))[None, :]
    distance = np.rint(np.hypot(lags_y[:, None], lags_x[None, :])).astype(np.int64)
    inside = distance <= most
    averaged = np.bincount(distance[inside], (block / overlap)[inside]) / np.bincount(distance[inside])
    slope = np.diff(averaged)
    minima = np.flatnonzero((slope[:-1] < 0) & (slope[1:] >= 0)) + 1
    if not len(minima) or not averaged[0] > 0:
        return None
    maxima = np.flatnonzero((slope[minima[0] : -1] > 0) & (slope[minima[0] + 1 :] <= 0)) + minima[0] + 1
    if not len(maxima):
        return None
    peak = int(maxima[np.argmax(averaged[maxima])])
    # Parabola through the maximum and its neighbours.
    left, middle, right = averaged[peak - 1 : peak + 2]
    curvature = left - 2.0 * middle + right
    return float(peak + (0.5 * (left - right) / curvature if curvature < 0 else 0.0))


def outline_radius(profile: RadialProfile) -> float | None:
    """The radius of the spheres' outline (px) from their profile measured out beyond it (where, beyond the outline,
    every pixel shows the plate): the outermost local maximum of |T′| (smoothed, :data:`OUTLINE_SMOOTHING_PX`) across
    which T changes, from 2 px inside to 2 px outside, by more than :data:`OUTLINE_CONTRAST` of its whole range,
    with a parabola through it and its neighbours — whatever the look, a bright disk's edge or a dark rim against
    the plate. None if that edge lies within 2 px of the profile's end (the plate beyond it not seen)."""
    from scipy.ndimage import gaussian_filter1d  # imported on use: scipy.ndimage takes 0.2 s to import

    r, brightness = profile.r_px, profile.brightness
    steepness = gaussian_filter1d(np.abs(np.gradient(brightness, r)), OUTLINE_SMOOTHING_PX / PROFILE_BIN_PX)
    inner = steepness[1:-1]
    peaks = np.flatnonzero((inner >= steepness[:-2]) & (inner > steepness[2:])) + 1
    step = np.abs(np.interp(r[peaks] + 2.0, r, brightness) - np.interp(r[peaks] - 2.0, r, brightness))
    edges = peaks[step > OUTLINE_CONTRAST * (brightness.max() - brightness.min())]
    if not len(edges) or r[edges[-1]] > r[-1] - 2.0:
        return None
    k = int(edges[-1])
    left, middle, right = steepness[k - 1 : k + 2]
    curvature = left - 2.0 * middle + right
    shift = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    return float(r[k] + shift * (r[k + 1] - r[k]))


def estimate_outline_diameter(frame: np.ndarray, separation_diameters: float, threshold: float) -> float | None:
    """D in px from the outline of the spheres' mean image, for looks other than a bright disk: a first D from
    their spacing (:func:`spacing_px` / :data:`SPACING_TO_DIAMETER`), then :data:`OUTLINE_ROUNDS` times the
    radial-symmetry centres for that D (:class:`pipeline.detect.symmetry.SymmetryLocator`), their profile out to 0.75 ×
    the spacing, and D = 2 × its :func:`outline_radius`. None where the frame shows no spacing or no outline, or one
    wider than :data:`OUTLINE_MAX_SPACINGS` spacings."""
    spacing = spacing_px(frame)
    if spacing is None:
        return None
    diameter = spacing / SPACING_TO_DIAMETER
    image = np.ascontiguousarray(frame, dtype=np.float64)
    for _ in range(OUTLINE_ROUNDS):
        if not diameter > 4:
            return None
        found = SymmetryLocator("radial-symmetry", diameter, separation_diameters, threshold).locate_array(image)
        if len(found) < 2:
            return None
        # Only spheres whose reach no sphere cut by the frame's edge enters (such a sphere may not be found, and its
        # pixels would join their cells).
        reach = 0.75 * spacing
        margin = reach + diameter
        height, width = image.shape
        x, y = found[:, 0], found[:, 1]
        clear = (x >= margin) & (x <= width - 1 - margin) & (y >= margin) & (y <= height - 1 - margin)
        if not clear.any():
            return None
        profile = profile_about(image, x.copy(), y.copy(), reach, OUTLINE_MIN_PIXELS, clear, OUTLINE_GUARD_PX)
        radius = outline_radius(profile) if profile is not None else None
        if radius is None or 2.0 * radius > OUTLINE_MAX_SPACINGS * spacing:
            return None
        diameter = 2.0 * radius
    return diameter
