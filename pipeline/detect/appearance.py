"""Which way the spheres' contrast runs, and the uneven plate behind them: every frame turned into bright disks on
a dark, even plate before any method sees it.

The fits describe bright spheres on a darker plate (a lit steel sphere against the plate it stands on). Most
quasi-2D cells are filmed back-lit instead: a shadowgraph, where opaque spheres are dark disks on the bright light
that the bare plate lets through. Such a frame is I = L(x)·T(x), the back-light L times the transmission T (1 through
the plate, nearly 0 through a sphere), so it is prepared as ``top`` − I / L, L relative (mean 1): divided by the
back-light and inverted, the frame an inverted camera would give under even light (``top`` the pixel type's full
scale). L is the polynomial that the signals of the spheres found in the inverted frame follow
(:func:`pipeline.detect.background.signal_illumination`: each is the light behind the sphere times its opacity), or
even where they show none. (A grey closing of the frame, even smoothed, follows the packing on the scale of D, and
dividing by it moved the fitted centres by more than the CRLB.)

A front-lit plate may also vary additively (a plate lit apart from the spheres, or glowing): where its level P(x)
changes across the frame by more than :data:`PLATE_UNEVEN` of the spheres' contrast while the spheres' signals stay
even (a light that falls on both moves both, and the flat field of :mod:`pipeline.detect.background` divides it
out), the frame is prepared as I − P + median(P).

P comes from the first frame: a grey opening with a disk of :data:`MORPHOLOGY_DIAMETERS` D, which no sphere's image
fits inside, so that it takes every pixel to the level of the plate nearby, then a smooth polynomial fitted to it
(R. C. Gonzalez & R. E. Woods, *Digital Image Processing*, 4th ed., §9.6, the morphological top-hat).

Which way the contrast runs, when the configuration leaves it to the movie (``polarity = "auto"``): the first frame
and its inverse are each detected with the fast method, and the spheres are taken to be dark when the disks found in
the inverse are the brighter (:func:`pipeline.detect.look.bright_share`: about 0.9 where the disks are spheres, far
less where they are the gaps between them) and their middles are darker than the plate in the frame as it is (the
body of a specular sphere inside its highlight ring is a bright disk in the inverse too, but not darker than the
plate).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.detect.background import signal_illumination
from pipeline.detect.config import DetectConfig
from pipeline.detect.diameter import estimated_diameter
from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.frame_ops import disk_mask, levels
from pipeline.detect.look import bright_share
from pipeline.parallel import default_workers, ordered_map

MORPHOLOGY_DIAMETERS = 1.25
"""The opening's disk, in D: wider than any sphere's image, so that it reaches the plate beside each."""
LEVEL_DEGREE = 3
"""Degree of the polynomial in x and y fitted to the opened frame: a gradient times a quadratic fall-off, as the
illumination's (:data:`pipeline.detect.background.ILLUMINATION_DEGREE`)."""
SIZES_DECIDE_RATIO = 1.5
"""D estimated on the frame and on its inverse this far apart tells the spheres (the larger) from their gaps."""
SIZES_DECIDE_MIN_SHARE = 0.5
"""... where both polarities' disks are at least this bright (:func:`pipeline.detect.look.bright_share`)."""
PLATE_UNEVEN = 0.1
"""A front-lit plate whose level's 1st–99th percentile range exceeds this fraction of the spheres' contrast, under
spheres whose signals are even, is subtracted."""


@dataclass(frozen=True)
class Appearance:
    """How the frames of a movie are prepared for the fits (module docstring).

    Attributes
    ----------
    dark
        The spheres are darker than the plate (back-lit): frames are divided by the back-light and inverted.
    level
        The back-light L (dark) or the plate's level P (bright, where uneven), float32, the frame's shape; None for a
        bright-sphere movie whose plate is even enough to be left as it is.
    top
        What the frame is inverted from (dark): the pixel type's full scale, or the first frame's maximum for
        floating-point frames.
    """

    dark: bool
    level: np.ndarray | None = field(default=None, repr=False)
    top: float = 0.0
    _term: np.ndarray | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        if self.level is None:
            return
        # dark: frames are divided by the relative back-light L (mean 1); bright: P − median(P) is subtracted.
        term = 1.0 / self.level if self.dark else self.level - np.float32(np.median(self.level))
        object.__setattr__(self, "_term", term.astype(np.float32))

    @property
    def changes_frames(self) -> bool:
        return self.level is not None

    def prepare(self, frame: np.ndarray) -> np.ndarray:
        """The frame as bright disks on a dark, even plate (float32; the frame itself where nothing changes)."""
        if self._term is None:
            return frame
        if frame.shape != self._term.shape:
            raise ValueError(f"a frame of {frame.shape} against a plate map of {self._term.shape}")
        if self.dark:
            out = cv2.multiply(frame, self._term, dtype=cv2.CV_32F)
            return np.subtract(np.float32(self.top), out, out=out)
        return cv2.subtract(frame, self._term, dtype=cv2.CV_32F)


def full_scale(frame: np.ndarray) -> float:
    """The pixel type's largest value (integers), or the frame's largest (floating point)."""
    return float(np.iinfo(frame.dtype).max) if frame.dtype.kind in "ui" else float(np.max(frame))


def inverted(frame: np.ndarray) -> np.ndarray:
    """``full_scale − frame``, in the frame's pixel type."""
    top = full_scale(frame)
    return (top - frame).astype(frame.dtype) if frame.dtype.kind in "ui" else (top - frame).astype(np.float32)


def plate_level(frame: np.ndarray, diameter_px: float) -> np.ndarray:
    """The smooth level of the plate beside bright spheres (float32, px by px): the grey opening of the frame with a
    disk of :data:`MORPHOLOGY_DIAMETERS` D, then a polynomial of degree :data:`LEVEL_DEGREE` in x and y fitted to it
    by least squares. The polynomial, not a local smoothing: the opening still follows the packing on the scale of
    D, and a map that varies across one sphere by a thousandth of its level moves the fitted centre by more than
    the CRLB."""
    size = 2 * int(np.ceil(0.5 * MORPHOLOGY_DIAMETERS * diameter_px)) + 1
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    image = np.asarray(frame, dtype=np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)  # the extreme of raw pixels would follow the noise's tail
    level = cv2.morphologyEx(image, cv2.MORPH_OPEN, disk, borderType=cv2.BORDER_REFLECT)
    height, width = level.shape
    step = max(1, int(diameter_px // 4))
    rows, columns = np.arange(0, height, step), np.arange(0, width, step)
    u, v = _scaled(columns, width)[None, :], _scaled(rows, height)[:, None]
    powers = [(i, j) for i in range(LEVEL_DEGREE + 1) for j in range(LEVEL_DEGREE + 1 - i)]
    design = np.stack([np.broadcast_to(u**i * v**j, (len(rows), len(columns))).ravel() for i, j in powers], axis=1)
    coefficients = np.linalg.lstsq(design, level[np.ix_(rows, columns)].ravel().astype(np.float64), rcond=None)[0]
    u, v = _scaled(np.arange(width), width)[None, :], _scaled(np.arange(height), height)[:, None]
    fitted = np.zeros((height, width))
    for (i, j), coefficient in zip(powers, coefficients, strict=True):
        fitted += coefficient * (u**i * v**j)
    return fitted.astype(np.float32)


def _scaled(pixels: np.ndarray, size: int) -> np.ndarray:
    """Pixel coordinates mapped onto [−1, 1] across the frame."""
    return 2.0 * pixels / max(size - 1, 1) - 1.0


@dataclass(frozen=True)
class Polarity:
    """Which way the first frame's contrast runs (:func:`decide_polarity`): ``dark`` spheres or bright ones, the
    bright shares of the disks found in the frame as it is and in its inverse, and D where it was estimated for the
    choice, with how (:func:`pipeline.detect.diameter.estimated_diameter`), on the frame of the polarity chosen."""

    dark: bool
    share_as_is: float
    share_inverted: float
    diameter: tuple[float, str] | None


def _reading(image: np.ndarray, config: DetectConfig) -> tuple[float, tuple[float, str] | None, str | None, np.ndarray]:
    """What one polarity of the first frame shows (:func:`decide_polarity`): the bright share of the fast method's
    disks (−1 where it is not finite), D as estimated there (None where D is given), why D could not be estimated
    (None where it could; the share is then −1), and the disks (x, y, …)."""
    estimate = None
    if not config.diameter_px:
        try:
            estimate = estimated_diameter(image, config)
        except ValueError as error:
            return -1.0, None, str(error), np.zeros((0, 2))
    diameter = estimate[0] if estimate else config.diameter_px
    table = FastLocator(dataclasses.replace(config, method="fast", diameter_px=diameter)).locate_array(image)
    share = bright_share(image, table, diameter)
    return (share if np.isfinite(share) else -1.0), estimate, None, table


def decide_polarity(frame: np.ndarray, config: DetectConfig, workers: int | None = None) -> Polarity:
    """Whether the spheres of ``frame`` are darker than the plate: the fast method's disks in the frame and in its
    inverse (:func:`inverted`), each with D as given or estimated on that frame, and the bright share of each
    (:func:`pipeline.detect.look.bright_share`); the spheres are dark when the inverse's is the higher and the
    middles of its disks are darker than the plate in the frame as it is (:func:`darker_than_plate`). Where D is
    estimated on both and both show disks (bright shares of at least :data:`SIZES_DECIDE_MIN_SHARE`) of sizes more
    than :data:`SIZES_DECIDE_RATIO` apart, the larger are the spheres: the smaller are the gaps of a dense layer,
    which in a layer of bright spheres moving out of the plane show as round as the spheres do. The two polarities
    are read on up to two of ``workers`` threads (default one per core): their fits release the GIL.

    Raises
    ------
    ValueError
        If D is not given and cannot be estimated on either frame.
    """
    images = (frame, inverted(frame))
    threads = min(2, workers or default_workers())
    readings = list(ordered_map(lambda image: _reading(image, config), images, workers=threads, batch=1))
    shares = [share for share, _, _, _ in readings]
    diameters = [estimate for _, estimate, _, _ in readings]
    problems = [problem for _, _, problem, _ in readings if problem is not None]
    if len(problems) == 2:
        raise ValueError(problems[0])
    if problems:  # D is estimated on one polarity only: the other shows nothing like spheres
        dark = shares[1] > shares[0]
        return Polarity(dark, shares[0], shares[1], diameters[int(dark)])
    if diameters[0] and diameters[1] and min(shares) >= SIZES_DECIDE_MIN_SHARE:
        as_is, inverse = diameters[0][0], diameters[1][0]
        if max(as_is, inverse) > SIZES_DECIDE_RATIO * min(as_is, inverse):
            # Both polarities show disks: one the spheres, the other the gaps between them, which are far smaller.
            dark = inverse > as_is
            return Polarity(dark, shares[0], shares[1], diameters[int(dark)])
    dark = shares[1] > shares[0] and darker_than_plate(
        frame, readings[1][3], diameters[1][0] if diameters[1] else config.diameter_px
    )
    return Polarity(dark, shares[0], shares[1], diameters[int(dark)])


def darker_than_plate(frame: np.ndarray, table: np.ndarray, diameter_px: float) -> bool:
    """Whether the middles (within R/2) of the disks of ``table`` are dark in ``frame`` and the plate beyond 1.1 R
    of every disk bright: the median of each on its side of halfway between the frame's plate and sphere levels
    (:func:`pipeline.detect.frame_ops.levels`). So are back-lit spheres; the inverse of a specular sphere's frame
    shows the plate inside the spheres' dark rims as disks, and beyond them lie the spheres, dark rims and
    highlights, whose median is not bright."""
    if not len(table):
        return False
    middles = disk_mask(frame.shape, table[:, 0], table[:, 1], 0.25 * diameter_px)
    beyond = ~disk_mask(frame.shape, table[:, 0], table[:, 1], 0.55 * diameter_px)
    if not middles.any() or not beyond.any():
        return False
    low, high = levels(np.asarray(frame))
    half = 0.5 * (low + high)
    return float(np.median(frame[middles])) < half < float(np.median(frame[beyond]))


def decide_appearance(frame: np.ndarray, config: DetectConfig, dark: bool, diameter_px: float) -> Appearance:
    """How frames like ``frame`` are prepared (module docstring), the spheres ``dark`` or not, of about
    ``diameter_px``. The back-light is the polynomial that the signals of the spheres found in the inverted frame
    follow (:func:`pipeline.detect.background.signal_illumination`: each is L times the sphere's opacity), or even
    where they show none."""
    if dark:
        top = full_scale(frame)
        image = inverted(frame)
        located = FastLocator(dataclasses.replace(config, method="fast", diameter_px=diameter_px)).locate_array(image)
        light = signal_illumination(located, frame.shape, 0.5 * diameter_px)
        return Appearance(True, np.ones(frame.shape, np.float32) if light is None else light, top)
    plate = plate_level(frame, diameter_px)
    low, high = levels(np.asarray(frame))
    spread = np.subtract(*np.percentile(plate, [99, 1]))
    if not (high > low and spread > PLATE_UNEVEN * (high - low)):
        return Appearance(False, None)
    # A plate under uneven light varies with it, and so do the spheres' signals: the flat field divides that out.
    located = FastLocator(dataclasses.replace(config, method="fast", diameter_px=diameter_px)).locate_array(frame)
    if signal_illumination(located, frame.shape, 0.5 * diameter_px) is not None:
        return Appearance(False, None)
    return Appearance(False, plate)
