"""The spot method: small blurred spots (colloids under a microscope) found by the default, against rendered truth
and its Cramér–Rao bound, and against trackpy's answer on real colloid frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile
from scipy.spatial import cKDTree

from pipeline.cli import main
from pipeline.detect import detect_movie
from pipeline.detect.spot import MAX_ECCENTRICITY, bandpass, centroids, measure_spots
from synthetic.render import Camera, FrameInput
from tests.conftest import small_scene

REAL = Path(__file__).parent / "data" / "real"
SPOT_SIGMA_DIAMETERS = 0.05
"""The rendered spots' σ over the scene's D of 40.65 px: σ = 2.0 px, about the bulk-water colloids' blur."""


def _spots(count: int = 300, seed: int = 1) -> FrameInput:
    """``count`` spot centres in the 512 × 512 window, at least 14 px apart (the method resolves spots a mask
    apart; nearer pairs are a different test)."""
    rng = np.random.default_rng(seed)
    kept: list[np.ndarray] = []
    while len(kept) < count:
        point = rng.uniform(6.0, 505.0, 2)
        if all(np.hypot(*(point - other)) > 14.0 for other in kept):
            kept.append(point)
    points = np.array(kept)
    return FrameInput(points[:, 0], points[:, 1], np.zeros(count), np.zeros(count))


@pytest.fixture(scope="module")
def spot_movie(tmp_path_factory):
    """Four frames of 300 Gaussian spots (σ = 2 px) on the plate, with read and shot noise, as bright and as dark
    spots (the frames inverted), written as TIFF stacks; the truth and its Cramér–Rao bounds."""
    camera = Camera(small_scene('camera.look="gaussian"', f"optics.spot_sigma_diameters={SPOT_SIGMA_DIAMETERS}"))
    spheres = [_spots(seed=seed) for seed in range(4)]
    expected = [camera.expected(s) for s in spheres]
    frames = np.stack([camera.digitize(e, index) for index, e in enumerate(expected)])
    bounds = [camera.crlb(s, e) for s, e in zip(spheres, expected, strict=True)]
    folder = tmp_path_factory.mktemp("spots")
    paths = {"bright": folder / "bright.tif", "dark": folder / "dark.tif"}
    tifffile.imwrite(paths["bright"], frames, photometric="minisblack")
    tifffile.imwrite(paths["dark"], (255 - frames).astype(np.uint8), photometric="minisblack")
    return paths, spheres, bounds


@pytest.mark.parametrize("polarity", ["bright", "dark"])
def test_the_default_finds_every_rendered_spot_near_the_bound(spot_movie, polarity):
    """The default, given nothing, turns to the spot method, tells the polarity, and finds every spot at σ within
    1.5 × the CRLB (robust and RMS; 1.27–1.33 here)."""
    paths, spheres, bounds = spot_movie
    found = detect_movie(paths[polarity], fps=840.0)
    assert found.config.method == "spot" and found.attrs["polarity"] == polarity
    assert found.attrs["quality_usable"]
    radius = (found.config.diameter_px - 1) / 2
    errors, hits, total, extra = [], 0, 0, 0
    for index, (truth, (crlb_x, crlb_y)) in enumerate(zip(spheres, bounds, strict=True)):
        table = found.table[found.table.frame == index][["x", "y"]].to_numpy()
        points = np.column_stack([truth.x, truth.y])
        inside = np.all((points >= radius) & (points <= 511 - radius), axis=1)
        distance, match = cKDTree(table).query(points)
        hit = inside & (distance < 1.0)
        hits, total = hits + hit.sum(), total + inside.sum()
        extra += int(np.sum(cKDTree(points).query(table)[0] >= 1.0))
        errors.append((table[match[hit]] - points[hit]) / np.column_stack([crlb_x, crlb_y])[hit])
    assert hits == total and extra == 0
    ratios = np.concatenate(errors)
    robust = 1.4826 * np.median(np.abs(ratios), axis=0)
    rms = np.sqrt(np.mean(ratios**2, axis=0))
    assert np.all(robust <= 1.5) and np.all(rms <= 1.5), (robust, rms)


def test_ep_follows_the_scatter_over_noise_draws():
    """ep against the standard deviation of 60 frames of the same spots under read noise alone (ep propagates the
    plate's pixel noise; the shot noise of a spot's own light is not in it): within 20 %."""
    camera = Camera(
        small_scene(
            'camera.look="gaussian"',
            f"optics.spot_sigma_diameters={SPOT_SIGMA_DIAMETERS}",
            "effects.shot_noise=false",
            "optics.read_noise_e=30",
        )
    )
    spheres = _spots(count=40, seed=7)
    expected = camera.expected(spheres)
    found = detect_movie(np.stack([camera.digitize(expected, index) for index in range(60)]), method="spot")
    points = np.column_stack([spheres.x, spheres.y])
    distance, match = cKDTree(points).query(found.table[["x", "y"]].to_numpy())
    table = found.table.assign(spot=match)[distance < 1.0]
    counts = table.groupby("spot").size()
    table = table[table.spot.isin(counts.index[counts == 60])]
    scatter = table.groupby("spot")[["x", "y"]].std()
    ratio = table.groupby("spot").ep.mean() / np.sqrt(0.5 * (scatter.x**2 + scatter.y**2))
    assert len(ratio) >= 30 and 0.8 < float(np.median(ratio)) < 1.25, ratio.describe()


def test_a_spot_centroid_is_exact_on_a_symmetric_spot():
    """A noise-free Gaussian spot at a sub-pixel position, sampled at pixel centres: the band-passed centroid is
    at its centre, by symmetry, to well under a hundredth of a pixel."""
    yy, xx = np.mgrid[0:64, 0:64]
    centre = (31.3, 30.8)
    image = (200.0 * np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * 2.0**2)) + 20.0).astype(np.float32)
    rows = centroids(bandpass(image, 5), np.array([31]), np.array([31]), 5)
    assert abs(rows[0, 0] - centre[0]) < 0.01 and abs(rows[0, 1] - centre[1]) < 0.01


def test_disks_are_not_taken_for_spots(tmp_path, capsys):
    """A layer of the paper's disks asked for as spots: the blobs grow with the mask, and the method says so in one
    line, exit 2."""
    camera = Camera(small_scene())
    frames = np.stack([camera.digitize(camera.expected(_spots(count=60, seed=3)), 0)] * 2)
    path = tmp_path / "disks.tif"
    tifffile.imwrite(path, frames, photometric="minisblack")
    assert main(["detect", str(path), "-o", str(tmp_path / "run.h5"), "--method", "spot", "--fps", "840"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "larger than spots" in lines[0], lines


def test_a_bubble_movie_is_not_taken_for_spots():
    """The real bubble movie: its blobs grow with the mask, and given a mask they are not round."""
    from pipeline.readers import movie_of

    frame = movie_of(REAL / "cine_781.cine").first_frame()
    with pytest.raises(ValueError, match="larger than spots"):
        measure_spots(frame)
    with pytest.raises(ValueError, match=f"not round .*under {MAX_ECCENTRICITY:g}"):
        measure_spots(frame, radius=14)


@pytest.fixture(scope="module")
def bulk_water(tmp_path_factory):
    """The default command on the real colloid frames, and trackpy's walkthrough answer for them."""
    out = tmp_path_factory.mktemp("bulk") / "run.h5"
    assert main(["detect", str(REAL / "bulk_water"), "-o", str(out), "--fps", "24", "--quiet"]) == 0
    from pipeline.store import open_run

    run = open_run(out)
    return run.attrs, run.table("detections"), pd.read_csv(REAL / "bulk_water_trackpy.csv")


def test_the_default_finds_the_real_colloids_as_dark_spots(bulk_water):
    attrs, _, _ = bulk_water
    assert attrs["detect_method"] == "spot" and attrs["polarity"] == "dark" and attrs["diameter_px"] == 11.0
    assert attrs["quality_usable"]


def test_the_real_colloids_agree_with_trackpy(bulk_water):
    """Of trackpy's 10 359 features, 87.6 % have a detection within 1 px (median distance 0.11 px); the rest are
    features below the spots' mass threshold (3.0 %), placed 1–3 px apart (4.1 %), at the frame's edge (0.2 %) and
    trackpy's maxima on faint haze where the band-pass shows no spot (5.1 %). Of the 71 % that trackpy finds again
    when its band-pass is computed exactly, 99.5 % are matched (the bench's ``detect_colloids_background``; trackpy
    is not a test dependency). Bounds a little below what is measured, so that a change of the method that loses
    agreement fails."""
    _, found, reference = bulk_water
    matched, distances = 0, []
    for frame, theirs in reference.groupby("frame"):
        ours = found[found.frame == frame][["x", "y"]].to_numpy()
        distance = cKDTree(ours).query(theirs[["x", "y"]].to_numpy())[0]
        matched += int(np.sum(distance <= 1.0))
        distances.append(distance[distance <= 1.0])
    share = matched / len(reference)
    assert share >= 0.86, share
    assert float(np.median(np.concatenate(distances))) < 0.15
