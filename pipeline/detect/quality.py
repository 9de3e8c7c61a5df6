"""Whether what detection found in a movie's first frame is a layer of spheres at all: the quality record a run
file keeps for the stages after it, and the refusal that keeps a movie without spheres (noise, a uniform frame,
bubbles, a laser spot) from ending in a confident table of garbage.

A layer of spheres in the camera's window shows many spheres wholly inside the frame, each much smaller than the
frame, and — for the fits of the ideal particle — leaves little light unexplained. The first frame, prepared as the
method sees it, is judged on four figures:

* ``spheres_inside``: spheres found with their centre at least D/2 inside the frame, at least
  :data:`MIN_SPHERES_INSIDE` (the structure measures need neighbours);
* ``coverage``: their projected area over the area their centres may take, (π D²/4) n / ((W − D)(H − D)), at most
  :data:`MAX_COVERAGE` (projections of spheres in one layer overlap little);
* ``contrast``: the median over those spheres of how far their middles (within R/2) stand out of the plate, in
  units of the noise of that mean, (mean − plate) √n / σ, n the pixels averaged, σ the pixel noise
  (:func:`pipeline.detect.look.pixel_noise`) and the plate the median of the pixels beyond 1.1 R of every sphere
  found: at least :data:`MIN_CONTRAST` (the paper's camera gives several hundred, the dim hard scene 34; noise
  fitted as spheres by the accurate method gives 1–2);
* ``unexplained``: :func:`pipeline.detect.look.unexplained_ratio` for the fast and accurate methods, at most
  :data:`MAX_UNEXPLAINED` (1.0 for rendered bright disks, 4.7 back-lit, 5.8 moving out of the focal plane, 57 with
  every optical effect at once — blur, depth, uneven light and a textured plate; a specular sphere fitted as a disk
  gives about 60, the dust and bubble outlines of a real back-lit bubble movie 120); NaN for the other methods,
  which fit no model of the whole sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import disc_mean, disk_mask, mean_levels, saturation
from pipeline.detect.look import pixel_noise, unexplained_ratio

MIN_LIGHT_CONTRAST = 4.0
"""Spheres must stand this many times the pixel noise out of the plate (:func:`light_contrast`) for the candidates
and fits of the methods that find each sphere on its own to find every one: below it, noise moves the thresholded
outlines by pixels and splits or joins spheres (the fast method finds 80 % of the dim hard scene's at 2.1 times,
15 times the CRLB off)."""
SATURATED_NOTE = 0.01
"""A first frame with more than this share of its pixels saturated is said to be (a note, and ``quality_saturated``)."""
MAX_SATURATED_ESTIMATE = 0.2
"""Above this share of saturated pixels the spheres' images are clipped flat and their gaps closed: D is not
estimated from such a frame (the outline the estimates read is the clip's), it must be given."""
MIN_SPHERES_INSIDE = 10
MIN_CONTRAST = 10.0
MAX_COVERAGE = 1.0
MAX_UNEXPLAINED = 90.0


@dataclass(frozen=True)
class Quality:
    """The first frame's figures (module docstring) and what is wrong with them, in words (empty: usable)."""

    spheres_inside: int
    coverage: float
    contrast: float
    unexplained: float
    saturated: float
    problems: tuple[str, ...]

    @property
    def usable(self) -> bool:
        return not self.problems

    def attrs(self) -> dict[str, Any]:
        """The run file's record of it (root attributes ``quality_*``)."""
        return {
            "quality_usable": self.usable,
            "quality_spheres_inside": self.spheres_inside,
            "quality_coverage": self.coverage,
            "quality_contrast": self.contrast,
            "quality_unexplained": self.unexplained,
            "quality_saturated": self.saturated,
            "quality_problems": "; ".join(self.problems),
        }


def unsaturated(frame: np.ndarray) -> np.ndarray | None:
    """The pixels of a frame as read that are below the sensor's saturation (the integer type's maximum); None for
    floating-point frames, which do not saturate."""
    top = saturation(frame.dtype)
    return np.asarray(frame) < top if math.isfinite(top) else None


def saturated_share(frame: np.ndarray) -> float:
    """The share of a frame's pixels (as read) at the sensor's saturation; 0 for floating-point frames."""
    valid = unsaturated(frame)
    return 0.0 if valid is None else float(1.0 - np.mean(valid))


def _light_and_noise(frame: np.ndarray) -> tuple[float, float]:
    """The sphere level minus the plate level of the frame averaged over a few pixels
    (:func:`pipeline.detect.frame_ops.mean_levels`), and the pixel noise σ (:func:`pipeline.detect.look.pixel_noise`,
    saturated pixels left out)."""
    image = np.asarray(frame, dtype=np.float32)
    low, high = mean_levels(image)
    return float(high - low), pixel_noise(image, unsaturated(frame))


def light_contrast(frame: np.ndarray) -> float:
    """How far the spheres stand out of the plate, in units of the pixel noise (:func:`_light_and_noise`). The
    paper's camera gives 25, back-lit 68, with four times its noise 6.9, the dim camera of
    ``configs/scenes/hard/dim.toml`` 2.1; inf without noise."""
    light, noise = _light_and_noise(frame)
    return light / noise if noise > 0 else math.inf


def too_dim(frame: np.ndarray) -> str | None:
    """What is wrong with a first frame (as read) whose spheres stand too little out of the noise for the methods
    that find each sphere on its own, in words; None when they stand out enough (:data:`MIN_LIGHT_CONTRAST`), and
    for a frame with more than :data:`SATURATED_NOTE` of its pixels saturated (light enough; its unclipped pixels are
    mostly edges, whose steps would be taken for noise). The model of the whole frame still finds such spheres
    (:mod:`pipeline.detect.joint_fit`)."""
    if saturated_share(frame) > SATURATED_NOTE:
        return None
    light, noise = _light_and_noise(frame)
    contrast = light / noise if noise > 0 else math.inf
    if contrast >= MIN_LIGHT_CONTRAST:
        return None
    return (
        f"the spheres stand {light:.3g} out of the plate over {noise:.3g} of pixel noise ({contrast:.1f} times it, "
        f"under the {MIN_LIGHT_CONTRAST:g} that the methods finding each sphere on its own need)"
    )


def too_saturated(frame: np.ndarray) -> str | None:
    """What stops D from being estimated on a first frame (as read) of which more than
    :data:`MAX_SATURATED_ESTIMATE` is saturated, and the way on, in words; None otherwise."""
    share = saturated_share(frame)
    if share <= MAX_SATURATED_ESTIMATE:
        return None
    return (
        f"{share:.0%} of the pixels are saturated (at {saturation(frame.dtype):g}): the spheres are clipped flat and "
        "their gaps closed, so D cannot be told from them: give --diameter-px D, and the spheres are fitted with "
        "the model of the whole frame, which leaves out the clipped pixels it explains (--method accurate, chosen "
        "for such frames), or shorten the exposure or lower the gain"
    )


def assess(
    frame: np.ndarray,
    table: np.ndarray,
    config: DetectConfig,
    judge_model: bool = True,
    valid: np.ndarray | None = None,
) -> Quality:
    """The quality of the detections ``table`` (rows of :data:`pipeline.detect.locator.COLUMNS`) of ``frame``, the
    first frame as the method sees it, for D and the method of ``config``; ``valid`` marks the pixels below
    saturation (:func:`unsaturated` of the frame as read), the only ones whose noise and misfit are judged. Without
    ``judge_model`` (a method the user named, kept whatever the spheres look like) the light left unexplained is
    recorded but not held against the movie."""
    height, width = frame.shape
    diameter = config.diameter_px
    x, y = table[:, 0], table[:, 1]
    radius = 0.5 * diameter
    whole = (x >= radius) & (x <= width - 1 - radius) & (y >= radius) & (y <= height - 1 - radius)
    inside = int(np.sum(whole))
    contrast = _contrast(np.asarray(frame, dtype=np.float64), x[whole], y[whole], 0.5 * radius, valid, (x, y), radius)
    room = (width - diameter) * (height - diameter)
    coverage = inside * math.pi * diameter**2 / 4.0 / room if room > 0 else math.inf
    fits_model = config.method in ("fast", "accurate") and not config.fit_size
    unexplained = unexplained_ratio(frame, config, valid) if fits_model else math.nan
    saturated = 0.0 if valid is None else float(1.0 - np.mean(valid))
    problems = []
    if inside < MIN_SPHERES_INSIDE:
        problems.append(
            f"{inside} sphere{'s' if inside != 1 else ''} of D = {diameter:.1f} px wholly inside the "
            f"{width} × {height} px frame (a layer shows at least {MIN_SPHERES_INSIDE})"
        )
    if inside and contrast < MIN_CONTRAST:
        problems.append(
            f"the spheres found stand out of the noise by {contrast:.1f} standard errors (a layer's by tens or more)"
        )
    if coverage > MAX_COVERAGE:
        problems.append(f"the spheres found would cover {coverage:.1f} times the frame")
    if judge_model and unexplained > MAX_UNEXPLAINED:
        problems.append(
            f"the ideal-particle model leaves {unexplained:.0f} times the pixel noise unexplained (1-2 for bright "
            "disks in the focal plane; for spheres moving out of it try --method accurate or --set fit_size=true)"
        )
    return Quality(inside, float(coverage), float(contrast), float(unexplained), saturated, tuple(problems))


def _contrast(
    image: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    reach: float,
    valid: np.ndarray | None,
    everywhere: tuple[np.ndarray, np.ndarray],
    radius: float,
) -> float:
    """The median (mean within ``reach`` − plate) √n / σ over the centres given (module docstring), the plate the
    median of the pixels beyond 1.1 ``radius`` of ``everywhere`` a sphere was found (the frame's 5th percentile where
    no pixel lies beyond them); NaN for no centre."""
    if not len(xs):
        return math.nan
    noise = pixel_noise(image, valid)
    beyond = ~disk_mask(image.shape, *everywhere, 1.1 * radius)
    plate = float(np.median(image[beyond])) if beyond.any() else float(np.percentile(image, 5))
    pixels = max(1, int(np.sum(np.hypot(*np.mgrid[-reach : reach + 1, -reach : reach + 1]) <= reach)))
    middles = np.array([disc_mean(image, x, y, reach) for x, y in zip(xs, ys, strict=True)])
    if not noise > 0:
        return math.inf
    return float(np.median((middles - plate) * math.sqrt(pixels) / noise))
