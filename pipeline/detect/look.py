"""How a movie's spheres look, and which method fits them: the share of bright pixels in the disks found, and the
light the ideal-particle model leaves unexplained.

The fits of the ideal particle assume bright disks in the focal plane. A specular sphere's highlight ring, a gaussian
spot or spheres moving out of the plane look otherwise; the first frame tells, and the default method follows it
(:func:`method_for_look`) or a note says what to try (:func:`look_note`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.detect.background import FlatFielded
from pipeline.detect.config import DetectConfig
from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.frame_ops import disk_mask, levels
from pipeline.detect.joint_fit import quick_misfit
from pipeline.detect.locator import Locator

DISK_LOOK_MIN_BRIGHT = 0.5
"""Below this bright share of the disks found, the spheres do not look like the bright disks the fits assume (such
disks give about 0.9, a specular sphere's highlight ring far less)."""
DISK_MODEL_MAX_UNEXPLAINED = 4.0
"""Above this :func:`unexplained_ratio`, the ideal-particle model does not describe the frame (bright disks in the
focal plane stay near 1, within the pixel noise; the bench report lists the ratio of each rendered look)."""
ROBUST_SIGMA = 1.4826
"""The standard deviation of a normal distribution in units of its median absolute deviation."""


def bright_share(frame: np.ndarray, table: np.ndarray, diameter_px: float) -> float:
    """The share of the pixels within D/2 of the centres found (rows of :data:`pipeline.detect.locator.COLUMNS`)
    that are brighter than halfway between the frame's plate and sphere levels, in the frame averaged over a square
    of about D/8 (odd; a dim frame's single pixels straddle halfway by noise, and a wider square would blur small
    disks into their gaps): about 0.9 for the bright disks the ideal-particle fits assume, far less for a specular
    sphere's highlight ring or a gaussian spot; NaN without a sphere."""
    inside = disk_mask(frame.shape, table[:, 0], table[:, 1], 0.5 * diameter_px)
    if not inside.any():
        return float("nan")
    box = 2 * int(diameter_px / 16.0) + 1
    averaged = cv2.blur(np.asarray(frame, dtype=np.float32), (box, box))
    low, high = levels(averaged)
    return float(np.mean(averaged[inside] > 0.5 * (low + high)))


def pixel_noise(frame: np.ndarray, valid: np.ndarray | None = None) -> float:
    """The frame's pixel noise σ (its levels' units), from the median absolute deviation of the differences of
    neighbouring pixels along rows, σ² = (1.4826 MAD)² / 2 (the spheres' edges are too few to move it); only pairs
    of ``valid`` pixels where given (a saturated pixel shows no noise); NaN for none."""
    steps = np.diff(np.asarray(frame, dtype=np.float32), axis=1)
    if valid is not None:
        steps = steps[valid[:, 1:] & valid[:, :-1]]
    if not steps.size:
        return math.nan
    mad = float(np.median(np.abs(steps - np.median(steps))))
    return ROBUST_SIGMA * mad / math.sqrt(2.0)


def unexplained_ratio(frame: np.ndarray, config: DetectConfig, valid: np.ndarray | None = None) -> float:
    """The ideal-particle fit's mean squared residual over one frame
    (:meth:`pipeline.detect.joint_fit.JointFitLocator.misfit`, spheres of ``config.diameter_px``) over the frame's
    pixel noise variance σ² (:func:`pipeline.detect.look.pixel_noise`), over the ``valid`` pixels only where given
    (saturated pixels, whose true level is unknown, left out). About 1 where the model describes the frame; NaN for a
    frame without noise to compare with."""
    image = np.ascontiguousarray(frame, dtype=np.float32)
    noise = pixel_noise(image, valid) ** 2
    if not noise > 0:
        return float("nan")
    return quick_misfit(image, config, config.diameter_px, valid) / noise


def method_for_look(frame: np.ndarray | None, config: DetectConfig) -> tuple[str, float]:
    """The method that fits ``frame``'s spheres, and the share of bright pixels that chose it: the fast default
    becomes the profile method when under :data:`DISK_LOOK_MIN_BRIGHT` of the pixels within D/2 of the centres it
    finds are bright (:func:`bright_share`). Other methods, and a frame without spheres (NaN), keep theirs."""
    if config.method != "fast" or frame is None:
        return config.method, float("nan")
    share = bright_share(frame, FastLocator(config).locate_array(frame), config.diameter_px)
    return ("profile" if share < DISK_LOOK_MIN_BRIGHT else "fast"), share


def look_note(
    frame: np.ndarray, locator: Locator | FlatFielded, config: DetectConfig, unexplained: float | None = None
) -> str | None:
    """What to say of the spheres (``may not be …``) when the first frame's spheres do not look like the bright
    disks in the focal plane that the fast and accurate methods fit: too few bright pixels within D/2 of the centres
    found (:func:`bright_share`), or too much light the model leaves unexplained (:func:`unexplained_ratio`; not
    judged with ``fit_size``, whose model differs from the one measured; given as ``unexplained`` where it is known
    already). None when they do."""
    prepare, inner = (locator.flat, locator.locator) if isinstance(locator, FlatFielded) else (np.asarray, locator)
    image = prepare(frame)
    share = bright_share(image, inner.locate_array(image), config.diameter_px)
    if unexplained is None:
        unexplained = float("nan") if config.fit_size else unexplained_ratio(frame, config)
    if not (share < DISK_LOOK_MIN_BRIGHT or unexplained > DISK_MODEL_MAX_UNEXPLAINED):
        return None
    seen = f"{share:.0%} of the disks found is bright (over 90 % for such disks)"
    hints = "for a specular highlight or a gaussian spot try --method profile"
    if not config.fit_size:
        if math.isinf(unexplained):
            seen += " and the model fits no sphere"
        elif math.isfinite(unexplained):  # NaN: a frame without noise to compare with
            seen += f" and the model leaves {unexplained:.1f} times the pixel noise unexplained (1-2)"
        if config.method != "accurate":
            hints += (
                ", for spheres moving out of the focal plane --method accurate (it finds the most of those partly"
                " hidden) or --set fit_size=true"
            )
    return (
        f"may not be the bright disks in the focal plane that --method {config.method} fits: {seen}; {hints} "
        "(grainpipe annotate MOVIE RUN.h5 -o frame.png draws what was found)"
    )
