"""What every detection method gives: a locator built once per movie that finds and fits the spheres of one frame.

A locator's rows follow :data:`COLUMNS`, trackpy's names: the centre ``x, y`` (px, origin at the centre of pixel
(0, 0), x to the right, y down), ``mass`` (the sphere's integrated brightness above the plate), ``size`` (radius of
gyration, px), ``ecc`` (eccentricity), ``signal`` (peak above the plate) and ``ep`` (standard error of the centre,
px). Detections of a movie add ``frame`` in front.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import pandas as pd

from pipeline.detect.config import DetectConfig

COLUMNS = ("x", "y", "mass", "size", "ecc", "signal", "ep")
DETECTION_COLUMNS = len(COLUMNS)
"""The number of columns of a locator's rows (a compile-time constant of the compiled kernels)."""
MIN_DIAMETER_PX = 4.0


class Locator(ABC):
    """Finds and fits every sphere of a frame of one movie; built once per movie from the detection parameters.

    Parameters
    ----------
    config
        The detection parameters, with D known (``diameter_px`` above :data:`MIN_DIAMETER_PX`).

    Raises
    ------
    ValueError
        If D is not known.
    """

    def __init__(self, config: DetectConfig) -> None:
        if not config.diameter_px > MIN_DIAMETER_PX:
            raise ValueError(
                f"a locator needs D in px, not {config.diameter_px} (see pipeline.detect.diameter.estimated_diameter)"
            )
        self.config = config

    @abstractmethod
    def locate_array(self, frame: np.ndarray) -> np.ndarray:
        """Every sphere of one grey frame as rows in the order of :data:`COLUMNS`; all finite."""

    def locate(self, frame: np.ndarray) -> pd.DataFrame:
        """Every sphere of one grey frame; a table with the columns of :data:`COLUMNS`."""
        return pd.DataFrame(self.locate_array(frame), columns=list(COLUMNS))
