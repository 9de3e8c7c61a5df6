"""The locator of each detection method, built from the detection parameters."""

from __future__ import annotations

import numpy as np

from pipeline.detect.config import DetectConfig
from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.joint_fit import JointFitLocator
from pipeline.detect.locator import Locator
from pipeline.detect.profile_fit import ProfileLocator
from pipeline.detect.spot import SpotLocator
from pipeline.detect.symmetry import SymmetryLocator


def make_locator(config: DetectConfig, first_frame: np.ndarray | None = None) -> Locator:
    """The locator of ``config.method``; the profile method measures the spheres' profile on ``first_frame``, the
    spot method its mass threshold (frames prepared so that the spots are bright).

    Raises
    ------
    ValueError
        If D is not known, or the profile or spot method has no first frame or finds no sphere in it.
    """
    if config.method == "fast":
        return FastLocator(config)
    if config.method == "accurate":
        return JointFitLocator(config)
    if config.method == "profile":
        return ProfileLocator.measured_on(first_frame, config)
    if config.method == "spot":
        return SpotLocator.measured_on(first_frame, config)
    return SymmetryLocator.from_config(config)
