"""Detection parameters, read from ``configs/detect.toml`` and validated when they are loaded."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pipeline.config import bounded

METHODS = ("fast", "accurate", "profile", "centroid", "radial-symmetry", "spot")


@dataclass(frozen=True)
class DetectConfig:
    """Detection parameters (defaults in ``configs/detect.toml``).

    ``polarity`` says whether the spheres are brighter than the plate (``bright``), darker (``dark``, back-lit), or that
    the first frame decides (``auto``; :mod:`pipeline.detect.appearance`).

    ``method`` is one of :data:`METHODS` (:mod:`pipeline.detect`; the model-free methods use only D,
    ``separation_diameters`` and ``threshold``, the profile method ``edge_width_px`` too, to keep its fit 2w inside the
    outline; the spot method only D, its centroid mask's diameter, and ``polarity``). ``diameter_px`` and
    ``edge_width_px`` describe the ideal particle fitted, [1 − tanh((r − D/2)/w)]/2 (``diameter_px`` 0: estimate D from
    the movie, :func:`pipeline.detect.diameter.estimated_diameter`). The fast method takes ``fast_steps`` Gauss–Newton
    steps, the last two on every ``fast_last_stride``-th row (its accuracy knob), fitting each sphere's apparent size
    too with ``fit_size`` (out-of-plane movies); the accurate one steps until no centre moves by more than
    ``tolerance_px``, or for at most ``iterations`` steps, from plate and sphere levels read on the frame as it is or,
    with ``averaged_levels`` (set for a dim movie, whose single pixels straddle the levels by noise), on the frame
    averaged over 5 × 5 pixels (:func:`pipeline.detect.frame_ops.mean_levels`). With ``flat_field``, frames are divided
    by the illumination estimated from the first one (:func:`pipeline.detect.background.estimate_illumination`); with
    ``plate_map``, the fast method fits against the plate's static texture estimated from the movie
    (:func:`pipeline.detect.background.estimate_plate`). With ``refuse_unusable``, a movie whose first frame shows no
    layer of spheres (:mod:`pipeline.detect.quality`) is refused; without, it is detected and its run marked unusable.
    """

    method: Literal["fast", "accurate", "profile", "centroid", "radial-symmetry", "spot"]
    polarity: Literal["auto", "bright", "dark"]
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
    averaged_levels: bool
    tolerance_px: float = bounded(gt=0, le=0.5)
    supersample: int = bounded(ge=1, le=16)
    refuse_unusable: bool

    def problems(self):
        if 0 < self.diameter_px <= 4:
            yield "diameter_px", "must exceed 4 px (or be 0 to estimate D from the movie)"
