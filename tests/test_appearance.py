"""Which way the spheres' contrast runs and the back-light behind them: back-lit renders found from the movie and
measured against their truth and CRLB; 12-bit data in the high bits of 16-bit words."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pipeline
from pipeline.detect.appearance import Appearance, darker_than_plate, inverted
from pipeline.store import open_run
from synthetic.validate import figures, match

BACKLIT = (
    "optics.particle_e=150",
    "optics.background_e=2300",
    "optics.gradient=0.25",
    "optics.vignetting=0.4",
    "effects.illumination=true",
)
"""The camera of ``configs/scenes/backlit.toml`` on the small cell's truth."""


@pytest.fixture(scope="module")
def backlit_movie(movie, tmp_path_factory):
    """The 6-frame truth of the ``movie`` fixture (φ = 0.72) rendered back-lit, with the CRLB."""
    from pipeline.cli import main

    folder = tmp_path_factory.mktemp("backlit")
    truth, avi = folder / "truth.h5", folder / "backlit.avi"
    shutil.copyfile(movie[0], truth)
    arguments = ["render", str(truth), "-o", str(avi), "--quiet"]
    for override in BACKLIT:
        arguments += ["--set", override]
    assert main(arguments) == 0
    return truth, avi


def test_backlit_spheres_are_found_by_the_default_against_their_truth_and_crlb(backlit_movie):
    truth_path, avi = backlit_movie
    found = pipeline.detect_movie(avi, frames=(0, 3), workers=2)
    assert found.attrs["polarity"] == "dark"
    assert [note.topic for note in found.notes][:2] == ["polarity", "diameter"]
    assert found.diameter_px == pytest.approx(40.6528, rel=0.005)
    run = open_run(truth_path)
    diameter = float(run.attrs["diameter_px"])
    truth = run.table("truth")
    truth = truth[truth.frame < 3]
    result = figures(match(found.table, truth, diameter, (512, 512)), diameter, (512, 512))
    assert result["recall"] == 1.0 and result["precision"] == 1.0
    # Away from the frame's edge (the edge's own tail is measured in the bench report).
    inner = truth[np.minimum.reduce([truth.x, truth.y, 511 - truth.x, 511 - truth.y]) >= 1.5 * diameter]
    inner_result = figures(match(found.table, inner, diameter, (512, 512)), diameter, (512, 512))
    for axis in ("x", "y"):
        assert inner_result[f"sigma_over_crlb_robust_{axis}"] < 1.5
        assert inner_result[f"sigma_over_crlb_rms_{axis}"] < 1.8


def test_the_same_movie_front_lit_is_not_inverted(movie):
    found = pipeline.detect_movie(movie[1], frames=(0, 1), workers=1)
    assert found.attrs["polarity"] == "bright" and "polarity" not in [note.topic for note in found.notes]


def test_a_back_lit_frame_divided_by_its_light_and_inverted_is_the_evenly_lit_inverse():
    yy, xx = np.mgrid[0:64, 0:96]
    light = (1.0 + 0.3 * xx / 95).astype(np.float32)
    transmission = np.where(np.hypot(xx - 40, yy - 30) < 12, 0.05, 1.0)
    frame = (200 * light * transmission).astype(np.float32)
    prepared = Appearance(True, light / light.mean(), 255.0).prepare(frame)
    expected = 255.0 - 200 * light.mean() * transmission
    assert np.allclose(prepared, expected, atol=1e-3)


def test_dark_middles_and_a_bright_plate_make_dark_spheres_and_not_otherwise():
    frame = np.full((64, 96), 200, np.uint8)
    cv2.circle(frame, (40, 30), 12, 10, thickness=-1)
    table = np.array([[40.0, 30.0]])
    assert darker_than_plate(frame, table, 24.0)
    assert not darker_than_plate(inverted(frame), table, 24.0)


def test_twelve_bit_data_in_the_high_bits_is_detected_as_in_the_low_bits(movie):
    with pipeline.open_movie(movie[1]) as reader:
        frames = np.stack([frame for _, frame in reader.read(0, 2)]).astype(np.uint16) * 8  # 11 bits
    low = pipeline.detect_movie(frames, workers=1)
    high = pipeline.detect_movie(frames << 4, workers=1)  # values in steps of 16
    assert low.diameter_px == pytest.approx(high.diameter_px, rel=1e-6)
    assert len(low.table) == len(high.table)
    # The fast method stops three Gauss-Newton steps from starts that the rounding of the shrunk frame moves: the same
    # within a tenth of the CRLB (about 0.01 px) away from the edge, and of half of it for caps cut by the edge.
    x, y = low.table.x, low.table.y
    inside = ((x >= 20) & (x <= 491) & (y >= 20) & (y <= 491)).to_numpy()
    difference = np.abs(low.table[["x", "y"]].to_numpy() - high.table[["x", "y"]].to_numpy())
    assert difference[inside].max() < 1e-3 and difference.max() < 5e-3


def test_a_plate_that_brightens_apart_from_the_spheres_is_subtracted(movie):
    """Bright spheres on a plate whose level rises by 60 DN across the frame while their own light stays even (a
    plate lit apart from them): the plate is subtracted, and the spheres are found where they are on the even plate."""
    with pipeline.open_movie(movie[1]) as reader:
        frames = np.stack([frame for _, frame in reader.read(0, 2)])
    ramp = np.linspace(0.0, 60.0, frames.shape[2])[None, None, :]
    lifted = np.clip(frames + ramp, 0, 255).astype(np.uint8)
    even = pipeline.detect_movie(frames, diameter_px=40.6528, workers=1)
    uneven = pipeline.detect_movie(lifted, diameter_px=40.6528, workers=1)
    assert uneven.attrs["plate_subtracted"] and not even.attrs["plate_subtracted"]
    assert "plate" in [note.topic for note in uneven.notes]
    distance, _ = cKDTree(uneven.table[["x", "y"]].to_numpy()).query(even.table[["x", "y"]].to_numpy())
    x, y = even.table.x.to_numpy(), even.table.y.to_numpy()
    inside = (x >= 20) & (x <= 491) & (y >= 20) & (y <= 491)
    # Left in, the ramp moved the centres by 0.055 px (median) and up to 0.21 px.
    assert np.median(distance[inside]) < 0.01 and np.all(distance[inside] < 0.03)


@pytest.mark.slow
@pytest.mark.parametrize("phi", [0.50, 0.72, 0.80])
def test_backlit_layers_are_found_by_the_default_at_the_crlb_bound(phi, tmp_path):
    """The back-lit look on the paper window, 40 frames, through an AVI and the default with nothing given: every
    sphere at least D/2 inside found, nothing else, at most 1.5 × the CRLB on either axis, robust and RMS (measured:
    φ = 0.50 1.17 / 1.12 and 1.20 / 1.19, φ = 0.72 1.24 / 1.21 and 1.28 / 1.28, φ = 0.80 1.29 / 1.28 and
    1.41 / 1.45; at φ = 0.80 the last step's 1-px annulus and a D 0.5 % low gave an RMS of 1.54 / 1.64)."""
    from synthetic.bench import BACKLIT as BACKLIT_CAMERA
    from synthetic.bench import bench_movie

    scene, truth, path = bench_movie((f"particles.phi={phi}", *BACKLIT_CAMERA), 40, tmp_path)
    found = pipeline.detect_movie(path)
    diameter = scene.diameter_px
    assert found.attrs["polarity"] == "dark"
    assert found.diameter_px == pytest.approx(diameter, rel=0.001)
    width, height = scene.camera.sensor_px
    result = figures(match(found.table, truth, diameter, (height, width)), diameter, (height, width))
    assert result["recall"] >= 0.999 and result["precision"] >= 0.999
    for axis in ("x", "y"):
        assert result[f"sigma_over_crlb_robust_{axis}"] <= 1.5
        assert result[f"sigma_over_crlb_rms_{axis}"] <= 1.5
