"""The bench's movie of any length, rendered as it is read: any frame range renders as in a whole read, the spheres
stay within their jitter of a lattice of the φ asked for, and it streams through the chain with every sphere found."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.chain import run_into
from pipeline.store import open_run
from synthetic.long_movie import LatticeMovie, lattice_sites, memory_scene


def test_a_frame_renders_alike_alone_and_within_the_whole_movie():
    movie = LatticeMovie(memory_scene(), 12)
    whole = dict(movie.read(0, 12))
    assert [index for index, _ in movie.read(7, 9)] == [7, 8]
    assert all(np.array_equal(frame, whole[index]) for index, frame in movie.read(7, 9))
    assert not np.array_equal(whole[3], whole[4])


def test_the_lattice_has_the_area_fraction_asked_for_and_the_jitter_its_bound():
    scene = memory_scene()
    sites = lattice_sites(scene, 0.75)
    spacing = np.sort(np.hypot(*(sites[1:] - sites[0]).T))[0]
    cell_area = spacing**2 * math.sqrt(3) / 2
    assert math.pi * scene.diameter_px**2 / 4 / cell_area == pytest.approx(0.75, rel=1e-12)
    movie = LatticeMovie(scene, 1000, jitter_diameters=0.06)
    displacement = np.stack([movie.positions(frame) - sites for frame in range(0, 1000, 7)])
    assert np.abs(displacement).max() <= 0.06 * scene.diameter_px
    assert np.abs(displacement).max() > 0.03 * scene.diameter_px


def test_the_movie_streams_through_the_chain_with_every_sphere_tracked(tmp_path):
    scene = memory_scene()
    movie = LatticeMovie(scene, 40)
    result = run_into(movie, tmp_path / "run.h5", diameter_px=scene.diameter_px)
    run = open_run(tmp_path / "run.h5")
    sites = lattice_sites(scene, 0.75)
    width, height = scene.camera.sensor_px
    inside = (sites[:, 0] > 0) & (sites[:, 0] < width - 1) & (sites[:, 1] > 0) & (sites[:, 1] < height - 1)
    detections = run.table("detections")
    assert len(detections) / 40 >= inside.sum() - 2 * math.ceil(width / scene.diameter_px)
    assert run.table("tracks").particle.nunique() < 1.2 * len(detections) / 40
    assert result.movie_metrics.psi6.iloc[0] > 0.9 and int(result.movie_metrics.frames.iloc[0]) == 40
