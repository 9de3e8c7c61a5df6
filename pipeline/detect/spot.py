"""Small blurred spots — colloids under a microscope, tracers, particles far out of focus — found and centred as
Crocker & Grier do (J. C. Crocker & D. G. Grier, J. Colloid Interface Sci. 179, 298 (1996), §§ 2.1–2.3).

A spot of a few pixels has no outline for the ideal-particle fits to follow: its image is the optics' blur of the
particle, bright or dark on a plate whose texture is on the spot's own scale (out-of-focus neighbours, dust, uneven
light). The method:

* **band-pass** the frame: a Gaussian of σ = :data:`NOISE_LENGTH_PX` (the pixel noise's correlation length) minus the
  mean over a (2r + 1)² box (the plate's slow variations), r the centroid mask's radius;
* **candidates**: the band-passed frame's local maxima, none within r + 1 px of a higher one
  (:func:`pipeline.detect.frame_ops.peaks`), each at least r from the frame's edge so that its mask fits;
* **centroid** of the band-passed brightness (clipped at 0) under a disk of radius r about the candidate's pixel,
  moved a pixel towards the centroid while it is more than :data:`SHIFT_PX` off, at most :data:`CENTROID_STEPS`
  times; of two centres that end within r + 1 px of each other the less precise is dropped;
* **mass** threshold: the spot's band-passed brightness under its mask. The masses of a frame's candidates fall in
  two classes, the texture's maxima and the spots; the threshold between them is Otsu's (N. Otsu, IEEE Trans. Syst.
  Man Cybern. 9, 62 (1979)) on the logarithm of the masses, measured on the first frame and kept for the movie.

The first frame also tells the spots' size and which way their contrast runs (:func:`measure_spots`): r is the fixed
point of r = 2 R_g, R_g the spots' median radius of gyration in the band-passed frame under the mask of radius r (4 px
for Gaussian spots of σ = 2 px, 5 px for the bulk-water colloids of trackpy's walkthrough); the spots are dark when the
inverted frame's two classes stand further apart (the bright halo of a dark particle in bright-field light is a weaker
spot of the other sign). The method's D is the mask's diameter 2r + 1, trackpy's ``diameter``.

``ep`` is the first-order propagation of white pixel noise σ (:func:`clipped_step_noise`, measured on the first
frame and kept for the movie) through the band-pass and the centroid with the mask held fixed, σ ‖h ⋆ (x m)‖ / mass
(:func:`centroid_gain`).

Units: pixels, origin at the centre of pixel (0, 0), x to the right, y down; levels in the frame's digital numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from pipeline.detect.config import DetectConfig
from pipeline.detect.frame_ops import drop_duplicates, peaks, separation_kernel
from pipeline.detect.locator import DETECTION_COLUMNS, Locator
from pipeline.detect.look import ROBUST_SIGMA

NOISE_LENGTH_PX = 1.0
"""σ of the band-pass's Gaussian, Crocker & Grier's λ_n: the length over which pixel noise is correlated."""
SHIFT_PX = 0.6
"""The mask moves a pixel towards the centroid while the centroid is more than this off the mask's centre."""
CENTROID_STEPS = 10
MIN_RADIUS_PX = 2
MAX_RADIUS_PX = 30
START_RADIUS_PX = 5
SIZE_ROUNDS = 8
"""At most this many rounds of r = 2 R_g on the first frame (it settles in two or three)."""
MAX_ECCENTRICITY = 0.4
"""Spots whose median eccentricity exceeds this are not the round images of spheres (the colloids: 0.2; a bubble
movie's blobs: 0.6)."""
MIN_CLASS_RATIO = 5.0
"""A frame shows spots when the median mass of the candidates above the threshold is at least this many times that
of those below it (the bulk-water colloid frames: 13–14; rendered Gaussian spots: over 100; pure noise: about 1)."""
MIN_SPOTS = 10
HISTOGRAM_BINS = 128
CLIP_SIGMAS = 3.0
CLIP_ROUNDS = 5


def clipped_step_noise(frame: np.ndarray) -> float:
    """The frame's pixel noise σ from the differences of neighbouring pixels along rows, σ = s / √2: s their
    standard deviation within :data:`CLIP_SIGMAS` s of their median, iterated (the spots' edges are few). The median
    absolute deviation of :func:`pipeline.detect.look.pixel_noise` is 0 for a frame whose noise is under its
    quantization step, so that most neighbours are equal, as 8-bit microscope frames often are; this stays finite."""
    steps = np.diff(np.asarray(frame, dtype=np.float32), axis=1).ravel()
    if not steps.size:
        return math.nan
    middle = float(np.median(steps))
    spread = ROBUST_SIGMA * float(np.median(np.abs(steps - middle))) or float(np.std(steps))
    for _ in range(CLIP_ROUNDS):
        kept = steps[np.abs(steps - middle) <= CLIP_SIGMAS * spread]
        if not kept.size:
            break
        spread = float(np.std(kept))
    return spread / math.sqrt(2.0)


def bandpass(frame: np.ndarray, radius: int) -> np.ndarray:
    """The frame smoothed with a Gaussian of σ = :data:`NOISE_LENGTH_PX` minus its mean over a (2 ``radius`` + 1)²
    box (float32, levels of the frame; edges replicated)."""
    image = np.asarray(frame, dtype=np.float32)
    smooth = cv2.GaussianBlur(image, (0, 0), NOISE_LENGTH_PX, borderType=cv2.BORDER_REPLICATE)
    box = cv2.blur(image, (2 * radius + 1, 2 * radius + 1), borderType=cv2.BORDER_REPLICATE)
    return cv2.subtract(smooth, box)


def centroid_gain(radius: int) -> float:
    """‖h ⋆ (x m)‖: how white pixel noise of σ 1 reaches a centroid's x times its mass, h the band-pass kernel and
    m the mask of radius r (the centroid is linear in the band-passed pixels, c = Σ_p w_p x_p / M, w = h ⋆ I, so
    ∂(M c)/∂I_q = Σ_p x_p m_p h(p − q)); taken at a centroid in the mask's middle with every pixel of the mask
    weighted."""
    mask, dx, _ = _mask(radius)
    # h is symmetric, so h ⋆ (x m) is the band-passed ramp; the zeros around it hold the box's and the Gaussian's reach.
    margin = 2 * radius + 4 * math.ceil(NOISE_LENGTH_PX) + 1
    ramp = np.zeros((2 * margin + 1, 2 * margin + 1), np.float32)
    ramp[margin - radius : margin + radius + 1, margin - radius : margin + radius + 1] = dx * mask
    return float(np.sqrt(np.sum(bandpass(ramp, radius).astype(np.float64) ** 2)))


def mask_radius(diameter_px: float) -> int:
    """The centroid mask's radius r for the method's D = 2r + 1 (px), at least :data:`MIN_RADIUS_PX`."""
    return max(MIN_RADIUS_PX, int((diameter_px - 1) // 2))


def candidates(band: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer (x, y) of the band-passed frame's positive local maxima, highest first, none within r + 1 px of a
    higher one, each at least ``radius`` from the frame's edge."""
    separation = radius + 1
    xs, ys = peaks(band, cv2.dilate(band, separation_kernel(separation)), 0.0, float(separation), 1)
    x, y = np.rint(xs).astype(np.int64), np.rint(ys).astype(np.int64)
    height, width = band.shape
    inside = (x >= radius) & (x < width - radius) & (y >= radius) & (y < height - radius)
    return x[inside], y[inside]


def _mask(radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The disk of radius r (pixels whose centres are within r of the middle) and the offsets of its box."""
    dy, dx = np.mgrid[-radius : radius + 1, -radius : radius + 1].astype(np.float32)
    return (dx * dx + dy * dy <= radius * radius).astype(np.float32), dx, dy


@numba.njit(nogil=True, cache=True)
def _centroid_rows(band, xs, ys, radius, rows):  # pragma: no cover - compiled
    """Fill ``rows`` (x, y, mass, size, ecc, signal) for the candidates at integer (xs, ys) (:func:`centroids`)."""
    height, width = band.shape
    reach2 = radius * radius
    for n in range(xs.shape[0]):
        cx, cy = xs[n], ys[n]
        mass = off_x = off_y = 0.0
        for step in range(CENTROID_STEPS):
            mass = sx = sy = 0.0
            for dy in range(-radius, radius + 1):
                for dx in range(-radius, radius + 1):
                    if dx * dx + dy * dy <= reach2:
                        w = max(band[cy + dy, cx + dx], 0.0)
                        mass += w
                        sx += w * dx
                        sy += w * dy
            off_x = sx / mass if mass > 0.0 else 0.0
            off_y = sy / mass if mass > 0.0 else 0.0
            step_x = 1 if off_x > SHIFT_PX else (-1 if off_x < -SHIFT_PX else 0)
            step_y = 1 if off_y > SHIFT_PX else (-1 if off_y < -SHIFT_PX else 0)
            moved_x = min(max(cx + step_x, radius), width - 1 - radius)
            moved_y = min(max(cy + step_y, radius), height - 1 - radius)
            if (moved_x == cx and moved_y == cy) or step == CENTROID_STEPS - 1:
                break
            cx, cy = moved_x, moved_y
        mxx = myy = mxy = peak = 0.0
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                if dx * dx + dy * dy <= reach2:
                    w = max(band[cy + dy, cx + dx], 0.0)
                    rx = dx - off_x
                    ry = dy - off_y
                    mxx += w * rx * rx
                    myy += w * ry * ry
                    mxy += w * rx * ry
                    peak = max(peak, w)
        total = mass if mass > 0.0 else 1.0
        second = (mxx + myy) / total
        rows[n, 0] = cx + off_x
        rows[n, 1] = cy + off_y
        rows[n, 2] = mass
        rows[n, 3] = math.sqrt(second)
        rows[n, 4] = math.sqrt((mxx - myy) ** 2 + 4.0 * mxy * mxy) / total / second if second > 0.0 else 0.0
        rows[n, 5] = peak


def centroids(band: np.ndarray, x: np.ndarray, y: np.ndarray, radius: int) -> np.ndarray:
    """Rows (x, y, mass, size, ecc, signal) of the spots whose candidates are at integer (x, y), at least
    ``radius`` inside the frame (module docstring): the centroid of the band-passed brightness (clipped at 0) under
    the disk of radius r about the pixel it settles on (moved a pixel towards the centroid while it is more than
    :data:`SHIFT_PX` off, at most :data:`CENTROID_STEPS` times); mass, that brightness's sum; size, its radius of
    gyration about the centroid; ecc, the eccentricity of its second moments; signal, its peak."""
    rows = np.empty((len(x), 6))
    band = np.ascontiguousarray(band, dtype=np.float32)
    _centroid_rows(band, np.asarray(x, np.int64), np.asarray(y, np.int64), int(radius), rows)
    return rows


def otsu_split(values: np.ndarray) -> float:
    """The threshold between two classes of ``values`` that maximizes the variance between them (Otsu 1979), on a
    histogram of :data:`HISTOGRAM_BINS` bins; the upper edge of the bin where the lower class ends."""
    counts, edges = np.histogram(values, HISTOGRAM_BINS)
    middles = 0.5 * (edges[1:] + edges[:-1])
    below = np.cumsum(counts)
    above = below[-1] - below
    first = np.cumsum(counts * middles)
    mean_below = first / np.maximum(below, 1)
    mean_above = (first[-1] - first) / np.maximum(above, 1)
    between = below * above * (mean_below - mean_above) ** 2
    return float(edges[1:][int(np.argmax(between[:-1]))])


@dataclass(frozen=True)
class SpotLook:
    """What the first frame tells of its spots (:func:`measure_spots`): ``dark`` spots or bright ones, the
    centroid mask's ``radius`` r (px), the ``min_mass`` a spot must exceed, and ``class_ratio``, the median mass above
    it over the median below (how far the spots stand from the plate's texture)."""

    dark: bool
    radius: int
    min_mass: float
    class_ratio: float

    @property
    def diameter_px(self) -> float:
        """The method's D: the mask's diameter, 2r + 1 px."""
        return float(2 * self.radius + 1)


def _classes(band: np.ndarray, radius: int) -> tuple[np.ndarray, float, float]:
    """The centroid rows of a band-passed frame's candidates, the mass threshold between the plate's texture and the
    spots, and the ratio of the two classes' median masses (1 where there are not two classes)."""
    rows = centroids(band, *candidates(band, radius), radius)
    masses = rows[:, 2]
    positive = masses[masses > 0]
    if positive.size < 2 * MIN_SPOTS or np.ptp(np.log(positive)) == 0:
        return rows, math.inf, 1.0
    threshold = math.exp(otsu_split(np.log(positive)))
    upper, lower = positive[positive > threshold], positive[positive <= threshold]
    if not (upper.size and lower.size):
        return rows, threshold, 1.0
    return rows, threshold, float(np.median(upper) / np.median(lower))


def measure_spots(frame: np.ndarray, radius: int | None = None, dark: bool | None = None) -> SpotLook:
    """The spots' polarity, mask radius and mass threshold on one frame (module docstring); ``radius`` and ``dark``
    where they are known.

    Raises
    ------
    ValueError
        If the frame shows no spots of either polarity: none that stand apart from the plate's texture
        (:data:`MIN_CLASS_RATIO`, :data:`MIN_SPOTS`), blobs that grow with the mask (r = 2 R_g has no fixed point:
        they are larger than it, as bubbles or disks are), or blobs that are not round (:data:`MAX_ECCENTRICITY`).
    """
    image = np.asarray(frame, dtype=np.float32)
    looks, problems = [], []
    for polarity in (False, True) if dark is None else (dark,):
        signed = -image if polarity else image
        size = radius if radius is not None else START_RADIUS_PX
        settled, tried, classes = radius is not None, [], {}
        while not settled and len(tried) < SIZE_ROUNDS:
            tried.append(size)
            classes[size] = _classes(bandpass(signed, size), size)
            rows, threshold, _ = classes[size]
            spots = rows[rows[:, 2] > threshold]
            if len(spots) < MIN_SPOTS:
                break
            following = int(np.clip(round(2.0 * float(np.median(spots[:, 3]))), MIN_RADIUS_PX, MAX_RADIUS_PX))
            settled = following in tried  # r itself, or a cycle of two sizes: the larger is taken
            size = max(following, size) if settled else following
        if not settled and len(tried) > 1:
            problems.append(
                f"the brightest blobs grow with the mask (r = {', '.join(map(str, tried))} px): they are larger than "
                "spots"
            )
            continue
        rows, threshold, ratio = classes[size] if size in classes else _classes(bandpass(signed, size), size)
        spots = rows[rows[:, 2] > threshold]
        if len(spots) < MIN_SPOTS or ratio < MIN_CLASS_RATIO:
            problems.append(
                f"no spots stand apart from the plate's texture ({len(spots)} candidates in the upper class of masses, "
                f"{ratio:.1f} times the lower's; spots give at least {MIN_SPOTS}, {MIN_CLASS_RATIO:g} times)"
            )
            continue
        roundness = float(np.median(spots[:, 4]))
        if roundness > MAX_ECCENTRICITY:
            problems.append(
                f"the spots are not round (median eccentricity {roundness:.2f}; a round particle's under "
                f"{MAX_ECCENTRICITY:g})"
            )
            continue
        looks.append(SpotLook(polarity, size, threshold, ratio))
    if not looks:
        raise ValueError(problems[0] if len(problems) == 1 else f"as it is, {problems[0]}; inverted, {problems[1]}")
    return max(looks, key=lambda look: look.class_ratio)


class SpotLocator(Locator):
    """The ``spot`` method (module docstring) for frames of one movie, prepared so that its spots are bright.

    Parameters
    ----------
    config
        The detection parameters; D is the centroid mask's diameter 2r + 1 (px).
    min_mass
        The mass a spot must exceed (the band-passed frame's levels times px²).
    noise
        The movie's pixel noise σ (:func:`clipped_step_noise` of its first frame), which ``ep`` propagates.
    """

    def __init__(self, config: DetectConfig, min_mass: float, noise: float) -> None:
        super().__init__(config)
        self.radius = mask_radius(config.diameter_px)
        self.min_mass = float(min_mass)
        self.ep_per_mass = float(noise) * centroid_gain(self.radius)

    @classmethod
    def measured_on(cls, first_frame: np.ndarray | None, config: DetectConfig) -> SpotLocator:
        """The spot method with the mass threshold and the pixel noise measured on ``first_frame`` for the mask of D.

        Raises
        ------
        ValueError
            Without a first frame, or if it shows no spots (:func:`measure_spots`).
        """
        if first_frame is None:
            raise ValueError("the spot method measures its threshold on the first frame; none was given")
        look = measure_spots(first_frame, radius=mask_radius(config.diameter_px), dark=False)
        return cls(config, look.min_mass, clipped_step_noise(first_frame))

    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every spot of one grey frame as rows (x, y, mass, size, ecc, signal, ep); all finite."""
        band = bandpass(frame, self.radius)
        rows = centroids(band, *candidates(band, self.radius), self.radius)
        rows = rows[rows[:, 2] > self.min_mass]
        if not len(rows):
            return np.zeros((0, DETECTION_COLUMNS))
        ep = self.ep_per_mass / rows[:, 2]
        rows = np.column_stack([rows, ep])
        keep = np.ones(len(rows), dtype=np.bool_)
        x, y = np.ascontiguousarray(rows[:, 0]), np.ascontiguousarray(rows[:, 1])
        drop_duplicates(x, y, np.ascontiguousarray(ep), keep, float(self.radius + 1))
        rows = rows[keep]
        return rows[np.all(np.isfinite(rows), axis=1)]
