"""A movie of any length rendered frame by frame as it is read, never stored: the bench's test of memory.

The spheres sit on a triangular lattice at filling fraction φ, each displaced from its site by a sum of
:data:`JITTER_MODES` sinusoids of random frequency and phase (a crystal's rattling in its cages, bounded by
``jitter_diameters`` · D); frame n's positions follow from n alone, so any frame range renders without the ones
before it. The scene's camera (:class:`synthetic.render.Camera`) renders them with its noise, frame n's from its own
seed. Run as ``python -m synthetic.long_movie FRAMES RUN.h5`` it streams the movie through detection, linking and
measuring (:func:`pipeline.chain.run_into`) with D given, as a user's long recording would go.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.readers import MovieReader
from synthetic.render import Camera, FrameInput
from synthetic.scene import Scene, load_scene, scene_path

JITTER_MODES = 3
"""Sinusoids summed in each coordinate's displacement."""
PERIOD_FRAMES = (12.0, 240.0)
"""Range of the sinusoids' periods, in frames."""


def lattice_sites(scene: Scene, phi: float) -> np.ndarray:
    """Sites (px) of the triangular lattice of area fraction ``phi`` that cover the camera's window with a
    diameter to spare; spacing a = D √(π / (2√3 φ))."""
    diameter = scene.diameter_px
    spacing = diameter * math.sqrt(math.pi / (2.0 * math.sqrt(3.0) * phi))
    width, height = scene.camera.sensor_px
    rows = np.arange(-1, math.ceil(height / (spacing * math.sqrt(3) / 2)) + 2)
    columns = np.arange(-1, math.ceil(width / spacing) + 2)
    row, column = np.meshgrid(rows, columns, indexing="ij")
    x = spacing * (column + 0.5 * (row % 2))
    y = spacing * math.sqrt(3) / 2 * row
    return np.column_stack([x.ravel(), y.ravel()])


class LatticeMovie(MovieReader):
    """``frames`` frames of the scene's camera on a jittered triangular lattice at ``phi`` (module docstring),
    rendered as they are read.

    Parameters
    ----------
    scene
        The scene whose camera, optics and effects render the frames (its simulation settings are not used).
    frames
        The movie's length.
    phi
        The lattice's area fraction.
    jitter_diameters
        The largest displacement from a site along each axis, in D.
    """

    def __init__(self, scene: Scene, frames: int, phi: float = 0.75, jitter_diameters: float = 0.06) -> None:
        self.camera = Camera(scene)
        self.sites = lattice_sites(scene, phi)
        rng = np.random.default_rng([scene.seed, 7])
        count = len(self.sites)
        self.amplitude = jitter_diameters * scene.diameter_px / JITTER_MODES
        self.frequency = 2.0 * math.pi / rng.uniform(*PERIOD_FRAMES, size=(count, 2, JITTER_MODES))
        self.phase = rng.uniform(0.0, 2.0 * math.pi, size=(count, 2, JITTER_MODES))
        width, height = scene.camera.sensor_px
        super().__init__(Path(f"a {frames}-frame lattice movie"), frames, (height, width), self.camera.dtype, False)
        self.attrs["fps"] = scene.camera.fps

    def positions(self, frame: int) -> np.ndarray:
        """The spheres' centres (px) in frame ``frame``, shape (N, 2)."""
        displacement = self.amplitude * np.sin(self.frequency * frame + self.phase).sum(axis=2)
        return self.sites + displacement

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        still = np.zeros(len(self.sites))
        for index in range(start, stop):
            xy = self.positions(index)
            spheres = FrameInput(xy[:, 0], xy[:, 1], still, still, None)
            yield index, self.camera.digitize(self.camera.expected(spheres), index)


MEMORY_SCENE = "small.toml"
MEMORY_OVERRIDES = ("camera.sensor_px=[128, 128]",)
"""The memory test's camera: the paper's 15 mm window on 128 × 128 px (D ≈ 10 px, about 120 spheres a frame), so that
a 100 000-frame movie goes through in minutes."""


def memory_scene() -> Scene:
    return load_scene(scene_path(MEMORY_SCENE), overrides=MEMORY_OVERRIDES)


def main(argv: list[str] | None = None) -> int:
    """``python -m synthetic.long_movie FRAMES RUN.h5``: the lattice movie streamed through the chain into RUN.h5."""
    from pipeline.chain import run_into

    frames, target = (argv or sys.argv[1:])[:2]
    scene = memory_scene()
    movie = LatticeMovie(scene, int(frames))
    result = run_into(movie, target, diameter_px=scene.diameter_px)
    row = result.movie_metrics.iloc[0]
    print(f"{int(row.frames)} frames measured: psi6 = {row.psi6:.4f}, gamma_m = {row.gamma_m:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
