"""The model-free methods: the iterative centroid and the radial-symmetry centre, on the disk and specular looks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.cli import main
from pipeline.detect import COLUMNS, bright_share, estimate_diameter, make_locator, unexplained_ratio
from pipeline.detect.look import DISK_LOOK_MIN_BRIGHT, DISK_MODEL_MAX_UNEXPLAINED
from pipeline.store import open_run
from synthetic.render import Camera, FrameInput
from tests.conftest import small_scene
from tests.test_detect import config, rendered  # noqa: F401 - the shared rendered frames

METHODS = ("centroid", "radial-symmetry")
LOOKS = ("disk", "specular")


def _one_sphere(look: str, *overrides: str):
    camera = Camera(small_scene(f"camera.look={look}", *overrides))
    spheres = FrameInput(np.array([200.3]), np.array([150.7]), np.zeros(1), np.zeros(1))
    expected = camera.expected(spheres)
    return camera, spheres, expected


@pytest.mark.parametrize("look", LOOKS)
@pytest.mark.parametrize("method", METHODS)
def test_a_noise_free_sphere_is_found_where_it_is(look, method):
    camera, _, expected = _one_sphere(look, "effects.shot_noise=false", "effects.read_noise=false")
    table = make_locator(config(method=method, diameter_px=40.65)).locate(camera.digitize(expected, 0))
    assert len(table) == 1 and list(table.columns) == list(COLUMNS)
    assert abs(table.x[0] - 200.3) < 0.003 and abs(table.y[0] - 150.7) < 0.003, table


@pytest.mark.parametrize("look", LOOKS)
@pytest.mark.parametrize("method", METHODS)
def test_ep_matches_the_scatter_over_noise_draws(look, method):
    """ep, propagated from the pixel noise, against the standard deviation of 120 noisy frames of one sphere."""
    camera, _, expected = _one_sphere(look)
    locator = make_locator(config(method=method, diameter_px=40.65))
    rows = np.array([locator.locate_array(camera.digitize(expected, index))[0] for index in range(120)])
    scatter = np.sqrt(0.5 * (rows[:, 0].var() + rows[:, 1].var()))
    assert 1 / 1.5 < rows[:, 6].mean() / scatter < 1.5, (rows[:, 6].mean(), scatter)


@pytest.fixture(scope="module")
def specular_frames(rendered):  # noqa: F811 - the fixture imported above
    """The frames of ``rendered`` (φ = 0.72) drawn with the specular look, with their Cramér–Rao bounds."""
    _, frames = rendered
    camera = Camera(small_scene("particles.phi=0.72", "camera.look=specular"))
    drawn = []
    for index, (_, spheres, _, _) in enumerate(frames):
        expected = camera.expected(spheres)
        drawn.append((camera.digitize(expected, index), spheres, *camera.crlb(spheres, expected)))
    return drawn


def test_radial_symmetry_reaches_the_cramer_rao_bound_on_the_specular_look(specular_frames):
    """Every sphere of the dense specular layer found, at a median 1.17 × the bound here (1.2 allowed)."""
    locator = make_locator(config(method="radial-symmetry", diameter_px=40.65))
    d, ratios, found, total = 40.65, [], 0, 0
    for image, spheres, crlb_x, crlb_y in specular_frames:
        table = locator.locate_array(image)
        inside = (spheres.x >= d / 2) & (spheres.x <= 511 - d / 2) & (spheres.y >= d / 2) & (spheres.y <= 511 - d / 2)
        truth = np.column_stack([spheres.x, spheres.y])
        distance, match = cKDTree(table[:, :2]).query(truth, distance_upper_bound=d / 2)
        hit = inside & np.isfinite(distance)
        found, total = found + hit.sum(), total + inside.sum()
        errors = np.abs(table[match[hit], :2] - truth[hit])
        ratios.append(errors / np.column_stack([crlb_x, crlb_y])[hit])
    assert found == total
    median = np.median(np.concatenate(ratios), axis=0)
    assert np.all(median < 1.2), median


def test_detect_runs_a_model_free_method(movie, tmp_path):
    _, avi = movie
    out = tmp_path / "run.h5"
    arguments = ["--frames", "0:2", "--method", "radial-symmetry", "--diameter-px", "40.65", "--quiet"]
    assert main(["detect", str(avi), "-o", str(out), *arguments]) == 0
    run = open_run(out)
    assert run.attrs["detect_method"] == "radial-symmetry"
    detections = run.table("detections")
    assert sorted(detections.frame.unique()) == [0, 1] and np.isfinite(detections.to_numpy()).all()
    assert detections.groupby("frame").size().between(100, 250).all()


def test_a_model_free_method_estimates_d_when_not_given(movie, tmp_path):
    _, avi = movie
    out = tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(out), "--method", "centroid", "--frames", "0:1", "--quiet"]) == 0
    attrs = open_run(out).attrs
    assert attrs["diameter_estimated"] and abs(attrs["diameter_px"] - 40.65) < 0.2, attrs["diameter_px"]


def test_the_bright_share_tells_the_disk_look_from_the_specular_one(rendered, specular_frames):  # noqa: F811
    """Within D/2 of the centres the fast fit finds, 0.95 of the pixels are bright on the disk look, 0.15 on the
    specular one (its highlight ring), so ``grainpipe detect`` can suggest the model-free method."""
    _, frames = rendered
    locator = make_locator(config(method="fast", diameter_px=40.65))
    disk = bright_share(frames[0][0], locator.locate_array(frames[0][0]), 40.65)
    specular = bright_share(specular_frames[0][0], locator.locate_array(specular_frames[0][0]), 40.65)
    assert disk > 0.85 and specular < DISK_LOOK_MIN_BRIGHT < disk, (disk, specular)


def test_the_unexplained_light_tells_the_disk_look_from_the_specular_one_with_d_estimated(rendered, specular_frames):  # noqa: F811
    """With D estimated, the disk fit takes a specular sphere's highlight for a small bright disk, so the bright
    share cannot tell; the light the model leaves unexplained can (about 1 on the disk look, 20 and more here)."""
    _, frames = rendered
    disk = unexplained_ratio(frames[0][0], config(diameter_px=40.65))
    guess = estimate_diameter(specular_frames[0][0], config())
    specular = unexplained_ratio(specular_frames[0][0], config(diameter_px=guess))
    assert disk < 2.0 < DISK_MODEL_MAX_UNEXPLAINED < specular, (disk, guess, specular)


def test_detect_notes_a_specular_movie_fitted_with_the_disk_model(specular_movie, tmp_path, capsys):
    """Asked by name for the fast disk fit of specular spheres, ``grainpipe detect`` does it and names the method for
    their look."""
    _, specular = specular_movie
    out = tmp_path / "run.h5"
    arguments = ["--frames", "0:1", "--method", "fast", "--diameter-px", "40.65"]
    assert main(["detect", str(specular), "-o", str(out), *arguments]) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "may not be the bright disks" in line]
    assert len(notes) == 1 and "--method profile" in notes[0] and "bright" in notes[0]
    assert open_run(out).attrs["detect_method"] == "fast"


def test_detect_refuses_a_named_method_that_finds_no_layer(specular_movie, tmp_path, capsys):
    """The accurate fit of the whole frame finds no specular sphere at all: asked for by name, it says so in one
    line and writes nothing."""
    _, specular = specular_movie
    out = tmp_path / "run.h5"
    arguments = ["--frames", "0:1", "--method", "accurate", "--diameter-px", "40.65"]
    assert main(["detect", str(specular), "-o", str(out), *arguments]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "no layer of spheres" in lines[0] and str(specular) in lines[0]
    assert not out.exists()
