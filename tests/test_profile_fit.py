"""The profile method: each sphere fitted with its movie's measured radial profile, on the specular look."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline.cli import main
from pipeline.detect import (
    COLUMNS,
    FlatFielded,
    estimate_illumination,
    estimated_diameter,
    make_locator,
    method_for_look,
)
from pipeline.detect.diameter import estimate_outline_diameter, spacing_px
from pipeline.detect.profile_fit import measure_profile, savitzky_golay
from pipeline.store import open_run
from synthetic.render import Camera, FrameInput, frame_inputs
from synthetic.simulate import simulate
from tests.conftest import small_scene
from tests.test_detect import _nearest, _pairs, config, rendered  # noqa: F401 - the shared rendered frames
from tests.test_symmetry import specular_frames  # noqa: F401 - the specular frames

D = 40.65
QUIET = ("effects.shot_noise=false", "effects.read_noise=false")


def _specular(spheres: FrameInput, *overrides: str, seed: int = 0) -> np.ndarray:
    camera = Camera(small_scene("camera.look=specular", *overrides))
    return camera.digitize(camera.expected(spheres), seed)


def _locator(first_frame: np.ndarray):
    return make_locator(config(method="profile", diameter_px=D), first_frame)


def test_the_measured_profile_has_the_highlight_ring_where_the_light_puts_it():
    """The ring light at θ = 30° reflects as a ring of radius (D/2) sin(θ/2) (paper scene) over the diffuse body:
    the measured profile's half-height crossings about the ring lie symmetric about that radius, and the rim between
    0.7 R and R is dark."""
    image = _specular(_pairs([200.3, 300.8], [150.7, 320.2]), *QUIET)
    profile = measure_profile(image, D, 0.6, 0.5, 1.5)
    ring = 0.5 * D * math.sin(math.radians(15.0))
    body = np.interp(2 * ring, profile.r_px, profile.brightness)
    above = profile.r_px[(profile.brightness > 0.5 * (body + profile.brightness.max())) & (profile.r_px < 2 * ring)]
    assert abs(0.5 * (above.min() + above.max()) - ring) < 0.1, (above.min(), above.max(), ring)
    rim = (profile.r_px > 0.75 * 0.5 * D) & (profile.r_px < 0.5 * D - 3)
    assert profile.brightness[rim].max() < 0.2 * profile.brightness.max()


def test_a_noise_free_specular_sphere_is_found_where_it_is():
    image = _specular(_pairs([200.3], [150.7]), *QUIET)
    table = _locator(image).locate(image)
    assert len(table) == 1 and list(table.columns) == list(COLUMNS)
    assert abs(table.x[0] - 200.3) < 0.003 and abs(table.y[0] - 150.7) < 0.003, table


def test_ep_matches_the_scatter_over_noise_draws():
    """ep, the sandwich covariance of the fit, against the standard deviation of 120 noisy frames of one sphere."""
    spheres = _pairs([200.3], [150.7])
    locator = _locator(_specular(spheres))
    rows = np.array([locator.locate_array(_specular(spheres, seed=index))[0] for index in range(120)])
    scatter = np.sqrt(0.5 * (rows[:, 0].var() + rows[:, 1].var()))
    assert 1 / 1.5 < rows[:, 6].mean() / scatter < 1.5, (rows[:, 6].mean(), scatter)


def test_the_dense_specular_layer_is_fitted_below_the_radial_symmetry_error(specular_frames):  # noqa: F811
    """Every sphere of the specular layer at φ = 0.72 found, at a median 0.87 / 0.93 × the Cramér–Rao bound here
    (radial symmetry: 1.17); the fit ignores the outline and the neighbours, which carry little of the information."""
    locator = _locator(specular_frames[0][0])
    ratios, found, total = [], 0, 0
    for image, spheres, crlb_x, crlb_y in specular_frames:
        table = locator.locate_array(image)
        assert np.isfinite(table).all()
        inside = (spheres.x >= D / 2) & (spheres.x <= 511 - D / 2) & (spheres.y >= D / 2) & (spheres.y <= 511 - D / 2)
        truth = np.column_stack([spheres.x, spheres.y])
        distance, match = cKDTree(table[:, :2]).query(truth, distance_upper_bound=D / 2)
        hit = inside & np.isfinite(distance)
        found, total = found + hit.sum(), total + inside.sum()
        ratios.append(np.abs(table[match[hit], :2] - truth[hit]) / np.column_stack([crlb_x, crlb_y])[hit])
        extra = cKDTree(truth).query(table[:, :2], distance_upper_bound=D / 2)[0]
        assert np.isfinite(extra).all()
    assert found == total
    median = np.median(np.concatenate(ratios), axis=0)
    assert np.all(median < 1.0), median


def test_d_is_estimated_from_the_outline_on_the_specular_and_the_disk_looks(rendered, specular_frames):  # noqa: F811
    """The outline of the spheres' mean image gives D within 0.1 px on both looks (φ = 0.72, D = 40.65 px); only on
    the specular one does the bright-disk fit disagree, so only there is the outline's D taken."""
    _, frames = rendered
    for image in (frames[0][0], specular_frames[0][0]):
        outline = estimate_outline_diameter(image, 0.6, 0.5)
        assert abs(outline - D) < 0.1, outline
    disk, how = estimated_diameter(frames[0][0], config())
    assert how == "the bright-disk fit" and abs(disk - D) < 0.1
    specular, how = estimated_diameter(specular_frames[0][0], config())
    assert how.startswith("the outline") and abs(specular - D) < 0.1


def test_the_profile_smoothing_is_savitzky_and_golay_s():
    """The quadratic's weights over five points are Savitzky & Golay's table, (−3, 12, 17, 12, −3) / 35; a parabola
    comes through unchanged, its ends included; a window it cannot smooth is refused."""
    impulse = np.zeros(11)
    impulse[5] = 35.0
    assert np.allclose(savitzky_golay(impulse, 5)[3:8], [-3, 12, 17, 12, -3], atol=1e-12)
    r = np.linspace(0.0, 3.0, 31)
    parabola = 2.0 - 0.7 * r + 0.3 * r**2
    assert np.abs(savitzky_golay(parabola, 7) - parabola).max() < 1e-12
    with pytest.raises(ValueError, match="odd window of 4"):
        savitzky_golay(parabola, 4)


def test_the_spacing_of_a_square_lattice_is_its_pitch():
    pitch = 61.0
    xs, ys = np.meshgrid(40.3 + pitch * np.arange(8), 35.8 + pitch * np.arange(8))
    image = _specular(_pairs(xs.ravel(), ys.ravel()), *QUIET)
    assert abs(spacing_px(image) - pitch) < 1.0


def test_the_fast_default_picks_the_profile_method_for_specular_spheres_only(rendered, specular_frames):  # noqa: F811
    _, frames = rendered
    assert method_for_look(frames[0][0], config(diameter_px=D))[0] == "fast"
    assert method_for_look(specular_frames[0][0], config(diameter_px=D))[0] == "profile"
    assert method_for_look(specular_frames[0][0], config(method="accurate", diameter_px=D))[0] == "accurate"


def test_uneven_light_on_specular_spheres_is_found_and_divided_out():
    """30 % vignetting dims the spheres in the corners below the candidates' threshold; the light is still fitted to
    the spheres found, the plate test looks at the frame divided by it (where the dim spheres are found), and the
    profile fitted to the flattened frame finds every sphere near the bound (without it: 93 % of them, 1.7 times
    the bound, on the validation movie)."""
    scene = small_scene("particles.phi=0.72", "run.frames=1", "camera.look=specular", "effects.illumination=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    spheres = inputs[0]
    expected = camera.expected(spheres)
    image = camera.digitize(expected, 0)
    crlb_x, _ = camera.crlb(spheres, expected)
    light = estimate_illumination(image, _locator(image))
    truth = camera.light / camera.light.mean()
    assert light is not None and np.max(np.abs(light / truth - 1.0)) < 0.03
    flat = FlatFielded(_locator((image / light).astype(np.float32)), light)
    table = flat.locate_array(image)
    inside = (spheres.x > D / 2) & (spheres.x < 511 - D / 2) & (spheres.y > D / 2) & (spheres.y < 511 - D / 2)
    distance, match = cKDTree(table[:, :2]).query(np.column_stack([spheres.x, spheres.y]))
    assert np.all(distance[inside] < 0.5)
    assert np.median(np.abs(table[match, 0] - spheres.x)[inside] / crlb_x[inside]) < 1.1


def test_uniform_and_empty_frames_give_no_detection():
    locator = _locator(_specular(_pairs([200.3], [150.7]), *QUIET))
    assert len(locator.locate(np.full((64, 64), 37, dtype=np.uint8))) == 0
    assert len(locator.locate(np.zeros((64, 64), dtype=np.uint16))) == 0


def test_no_profile_is_measured_on_a_frame_without_spheres():
    with pytest.raises(ValueError, match="no spheres"):
        _locator(np.full((64, 64), 37, dtype=np.uint8))
    with pytest.raises(ValueError, match="first frame"):
        make_locator(config(method="profile", diameter_px=D))


def test_a_sphere_beside_one_cut_by_the_frame_edge_is_fitted():
    image = _specular(_pairs([100.3, 8.0], [200.6, 300.0]), *QUIET)
    table = _locator(image).locate(image)
    assert np.isfinite(table.to_numpy()).all()
    _row, distance = _nearest(table, 100.3, 200.6)
    assert distance < 0.01, table


@pytest.mark.parametrize(
    ("overrides", "label"),
    [
        (("camera.bit_depth=12", "camera.gain_dn_per_e=1.5"), "16-bit (12 bits used)"),
        (("optics.particle_e=6000",), "saturated highlight"),
    ],
)
def test_one_sphere_is_found_where_it_is_in_16_bit_and_saturated_frames(overrides, label):
    image = _specular(_pairs([200.3], [150.7]), *QUIET, *overrides)
    if label.startswith("16"):
        assert image.dtype == np.uint16 and image.max() > 255
    else:
        assert (image == 255).sum() > 50  # the highlight ring is clipped
    table = _locator(image).locate(image)
    assert len(table) == 1 and np.isfinite(table.to_numpy()).all(), label
    assert abs(table.x[0] - 200.3) < 0.01 and abs(table.y[0] - 150.7) < 0.01, (label, table)


@pytest.mark.parametrize("separation_d", [1.0, 0.8])
def test_two_spheres_in_contact_and_overlapping_at_0_8_d_are_both_found(separation_d):
    """At 0.8 D one projection hides part of the other's disk; those pixels are left out of both fits (with them,
    the hidden sphere was placed 0.077 px off)."""
    xs, ys = [250.2, 250.2 + separation_d * D], [260.4, 260.4]
    image = _specular(_pairs(xs, ys), *QUIET)
    table = _locator(image).locate(image)
    assert len(table) == 2 and np.isfinite(table.to_numpy()).all()
    for x, y in zip(xs, ys, strict=True):
        assert _nearest(table, x, y)[1] < 0.01, table


def test_detect_fits_a_specular_movie_with_its_profile_by_default(specular_movie, tmp_path, capsys):
    """No option given: D from the spheres' outline (the disk fit takes the highlight for a small disk), then the
    profile method, which finds every sphere."""
    truth, specular = specular_movie
    out = tmp_path / "run.h5"
    assert main(["detect", str(specular), "-o", str(out), "--frames", "0:3"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len([line for line in err if "outline" in line and "bright-disk fit gave" in line]) == 1, err
    notes = [line for line in err if "radial profile" in line]
    assert len(notes) == 1 and "--method profile" in notes[0]
    run = open_run(out)
    assert run.attrs["detect_method"] == "profile" and run.attrs["diameter_estimated"]
    assert abs(run.attrs["diameter_px"] - D) < 0.2, run.attrs["diameter_px"]
    detections = run.table("detections")
    assert np.isfinite(detections.to_numpy()).all() and sorted(detections.frame.unique()) == [0, 1, 2]
    assert main(["validate", str(out), "--truth", str(truth)]) == 0
    report = dict(line.strip().split(": ") for line in capsys.readouterr().out.splitlines() if ": " in line)
    assert float(report["recall"]) == 1.0 and float(report["precision"]) == 1.0, report


def test_detect_with_the_profile_method_on_an_empty_first_frame_exits_2(tmp_path, capsys):
    import tifffile

    movie = tmp_path / "empty.tif"
    tifffile.imwrite(movie, np.full((3, 64, 64), 37, dtype=np.uint8), photometric="minisblack")
    out = tmp_path / "run.h5"
    arguments = ["detect", str(movie), "-o", str(out), "--method", "profile", "--diameter-px", "20"]
    assert main(arguments) == 2
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and str(movie) in message[0] and "frame 0" in message[0] and "no spheres" in message[0]
    assert not out.exists()
