"""Detection: fitting the ideal particle to rendered frames with known truth, and the hard cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.config import build, read_toml
from pipeline.detect import COLUMNS, DetectConfig, Locator
from synthetic.render import Camera, FrameInput, frame_inputs
from synthetic.simulate import simulate
from tests.conftest import ROOT, small_scene


def config(**changes) -> DetectConfig:
    return build(DetectConfig, {**read_toml(ROOT / "configs" / "detect.toml"), **changes}, "detect.toml")


@pytest.fixture(scope="module")
def rendered():
    scene = small_scene("particles.phi=0.72", "run.frames=3")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    frames = []
    for index, spheres in enumerate(inputs):
        expected = camera.expected(spheres)
        frames.append((camera.digitize(expected, index), spheres, *camera.crlb(spheres, expected)))
    return scene, frames


def test_finds_every_sphere_and_reaches_the_cramer_rao_bound(rendered):
    scene, frames = rendered
    locator = Locator(config(diameter_px=scene.diameter_px))
    d = scene.diameter_px
    ratios, found, inside_total = [], 0, 0
    for image, spheres, crlb_x, crlb_y in frames:
        table = locator.locate(image)
        assert list(table.columns) == list(COLUMNS) and np.isfinite(table.to_numpy()).all()
        inside = (spheres.x >= d / 2) & (spheres.x <= 511 - d / 2) & (spheres.y >= d / 2) & (spheres.y <= 511 - d / 2)
        distance, match = cKDTree(table[["x", "y"]].to_numpy()).query(
            np.column_stack([spheres.x, spheres.y]), distance_upper_bound=d / 2
        )
        hit = inside & np.isfinite(distance)
        found += hit.sum()
        inside_total += inside.sum()
        error_x = table.x.to_numpy()[match[hit]] - spheres.x[hit]
        error_y = table.y.to_numpy()[match[hit]] - spheres.y[hit]
        ratios.append(np.column_stack([np.abs(error_x) / crlb_x[hit], np.abs(error_y) / crlb_y[hit]]))
    assert found == inside_total
    # An efficient estimator has median |error| = 0.674 σ; the fit reaches about 0.9 σ_CRLB here.
    assert np.all(np.median(np.concatenate(ratios), axis=0) < 1.2)


def test_uniform_and_empty_frames_give_no_detection():
    locator = Locator(config())
    assert len(locator.locate(np.full((64, 64), 37, dtype=np.uint8))) == 0
    assert len(locator.locate(np.zeros((64, 64), dtype=np.uint16))) == 0


def test_a_sphere_beside_one_cut_by_the_frame_edge_is_fitted(rendered):
    scene, _ = rendered
    camera = Camera(small_scene("effects.shot_noise=false", "effects.read_noise=false"))
    spheres = FrameInput(np.array([100.3, 8.0]), np.array([200.6, 300.0]), np.zeros(2), np.zeros(2))
    image = camera.digitize(camera.expected(spheres), 0)
    table = Locator(config(diameter_px=scene.diameter_px)).locate(image)
    assert np.isfinite(table.to_numpy()).all()
    centre = table[(table.x - 100.3).abs() < 1]
    assert len(centre) == 1 and abs(centre.x.iloc[0] - 100.3) < 0.05 and abs(centre.y.iloc[0] - 200.6) < 0.05
