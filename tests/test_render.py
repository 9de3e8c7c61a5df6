"""The synthetic camera: each effect's signature, sub-pixel exactness, the Cramér–Rao bound, movies and bad input."""

from __future__ import annotations

import math

import cv2
import h5py
import numpy as np
import pandas as pd
import pytest
import tifffile

import synthetic.render as render
from pipeline.cli import main
from pipeline.particle_model import Look, build_templates, draw_sphere
from pipeline.store import open_run, write_stage
from synthetic.render import Camera, FrameInput, illumination_map
from tests.conftest import simulate_truth, small_scene

QUIET = ("effects.shot_noise=false", "effects.read_noise=false", "optics.background_e=0")
FLOAT = ("effects.quantization=false", "effects.saturation=false")


def frame(*spheres, z=None):
    """A FrameInput from (x, y) or (x, y, vx, vy) tuples, in px and px/s."""
    rows = np.array([tuple(s) + (0.0,) * (4 - len(s)) for s in spheres], dtype=float).reshape(-1, 4)
    return FrameInput(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], None if z is None else np.asarray(z, float))


def centroid(image):
    rows, cols = np.indices(image.shape)
    total = image.sum()
    return (image * cols).sum() / total, (image * rows).sum() / total


@pytest.mark.parametrize("look", ["disk", "gaussian", "specular"])
def test_isolated_noise_free_particle_has_no_centroid_bias(look):
    camera = Camera(small_scene(f'camera.look="{look}"', "optics.spot_sigma_diameters=0.15", *QUIET))
    rng = np.random.default_rng(3)
    for _ in range(25):
        x, y = 200 + rng.random(), 150 + rng.random()
        cx, cy = centroid(camera.expected(frame((x, y))).astype(np.float64))
        assert abs(cx - x) <= 0.002 and abs(cy - y) <= 0.002


def test_templates_match_the_pixel_area_integral():
    """Interpolated templates against a brute-force 32 × 32-sample integral over each pixel, at a random phase."""
    look = Look(
        "disk", radius_px=8.0, edge_width_px=1.0, sigma_px=1.0, ring_radius_px=0.0, highlight_width_px=1.0, diffuse=0.3
    )
    templates = build_templates(look, 8)
    x, y = 30.37, 40.81
    image = draw_sphere(templates, x, y, (60, 60))
    fine = (np.arange(32) + 0.5) / 32 - 0.5
    rows, cols = np.indices((60, 60))
    sy = rows[..., None, None] + fine[:, None]
    sx = cols[..., None, None] + fine[None, :]
    exact = look.profile(np.hypot(sx - x, sy - y))[0].mean(axis=(2, 3))
    assert np.abs(image - exact).max() < 2e-3


LOOKS = {
    "disk": Look("disk", 8.0, 1.0, 1.0, 0.0, 1.0, 0.0),
    "specular": Look("specular", 8.0, 1.0, 1.0, 5.0, 1.2, 0.4),
    "gaussian": Look("gaussian", 0.0, 1.0, 2.5, 0.0, 1.0, 0.0),
}


@pytest.mark.parametrize("kind", LOOKS)
def test_templates_hold_each_pixel_s_mean_of_the_look_and_its_derivatives(kind):
    """Every template at a sub-pixel phase against the same s × s samples of each pixel summed directly: f and α,
    and their derivatives in the centre against central differences of those means (a disk's α is its f; a specular
    sphere's is not)."""
    look, samples, phases = LOOKS[kind], 3, 4
    templates = build_templates(look, samples, phases)
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    rows, cols = np.indices(templates.f.shape[2:])
    sy, sx = rows[..., None, None] + offsets[:, None], cols[..., None, None] + offsets[None, :]

    def means(cx, cy):
        f, alpha = look.profile(np.hypot(sx - cx, sy - cy))
        return f.mean(axis=(2, 3)), alpha.mean(axis=(2, 3))

    step = 1e-4
    for b, a in ((0, 0), (1, 3), (4, 2)):
        cx, cy = templates.centre + a / phases, templates.centre + b / phases
        f, alpha = means(cx, cy)
        (fx1, ax1), (fx0, ax0) = means(cx + step, cy), means(cx - step, cy)
        (fy1, ay1), (fy0, ay0) = means(cx, cy + step), means(cx, cy - step)
        expected = {
            "f": f,
            "alpha": alpha,
            "dfdx": (fx1 - fx0) / (2 * step),
            "dfdy": (fy1 - fy0) / (2 * step),
            "dadx": (ax1 - ax0) / (2 * step),
            "dady": (ay1 - ay0) / (2 * step),
        }
        for name, values in expected.items():
            scale = max(float(np.abs(values).max()), 1e-3)
            assert np.abs(getattr(templates, name)[b, a] - values).max() <= 1e-5 * scale, (name, b, a)


def test_crlb_of_a_gaussian_spot_matches_the_closed_form():
    """σ_x = (σ_n / A) √(2/π) for a Gaussian spot of amplitude A under uniform Gaussian noise σ_n."""
    scene = small_scene(
        'camera.look="gaussian"',
        "optics.spot_sigma_diameters=0.15",
        "effects.shot_noise=false",
        "optics.read_noise_e=40",
        "optics.background_e=300",
        *FLOAT,
    )
    camera = Camera(scene)
    spheres = frame((100.3, 120.6), (300.8, 310.1))
    crlb_x, crlb_y = camera.crlb(spheres, camera.expected(spheres))
    amplitude = scene.optics.particle_e
    expected = 40.0 / amplitude * math.sqrt(2 / math.pi)
    assert crlb_x == pytest.approx(expected, rel=0.02) and crlb_y == pytest.approx(expected, rel=0.02)


def test_crlb_grows_with_noise_and_is_undefined_outside_the_frame():
    low = Camera(small_scene("optics.read_noise_e=5"))
    high = Camera(small_scene("optics.read_noise_e=50"))
    spheres = frame((100.2, 100.7), (-200.0, 50.0))
    quiet_bound = low.crlb(spheres, low.expected(spheres))[0]
    noisy_bound = high.crlb(spheres, high.expected(spheres))[0]
    assert noisy_bound[0] > quiet_bound[0] > 0
    assert np.isnan(quiet_bound[1])


def test_shot_noise_variance_is_proportional_to_intensity():
    for level in (400.0, 1600.0):
        camera = Camera(small_scene(f"optics.background_e={level}", "effects.read_noise=false", *FLOAT))
        image = camera.digitize(camera.expected(frame()), 0) / camera.gain
        assert image.mean() == pytest.approx(level, rel=0.002)
        assert image.var() == pytest.approx(level, rel=0.03)


def test_shot_noise_is_exactly_poisson_at_low_light():
    camera = Camera(small_scene("optics.background_e=20", "effects.read_noise=false", *FLOAT))
    electrons = camera.digitize(camera.expected(frame()), 0) / camera.gain
    assert np.allclose(electrons, np.round(electrons), atol=1e-3)
    assert electrons.mean() == pytest.approx(20, rel=0.01) and electrons.var() == pytest.approx(20, rel=0.03)


def test_read_noise_is_gaussian_with_the_configured_spread():
    camera = Camera(
        small_scene("optics.background_e=500", "effects.shot_noise=false", "optics.read_noise_e=30", *FLOAT)
    )
    electrons = camera.digitize(camera.expected(frame()), 0) / camera.gain - 500
    assert electrons.std() == pytest.approx(30, rel=0.01)
    skew = np.mean(electrons**3) / electrons.std() ** 3
    assert abs(skew) < 0.02


def test_illumination_gradient_and_vignetting_follow_the_formula():
    scene = small_scene(
        "effects.illumination=true",
        "optics.gradient=0.2",
        "optics.vignetting=0.3",
        *QUIET[:2],
        "optics.background_e=1000",
    )
    image = Camera(scene).expected(frame())
    assert np.allclose(image, 1000 * illumination_map(512, 512, 0.2, 0.3), rtol=1e-6)
    centre_row = image[255:257].mean(axis=0)
    assert centre_row[-1] / centre_row[0] == pytest.approx(1.1 / 0.9 * 1.0, rel=0.02)  # ramp from 0.9 to 1.1
    assert image[0, 0] / image[255:257, 255:257].mean() == pytest.approx((1 - 0.3) * 0.9, rel=0.01)


def test_background_texture_has_its_contrast_and_stays_put():
    scene = small_scene(
        "effects.background=true", "optics.texture_contrast=0.08", *QUIET[:2], "optics.background_e=1000"
    )
    camera = Camera(scene)
    first, second = camera.expected(frame()), camera.expected(frame())
    assert np.array_equal(first, second)
    assert first.std() / first.mean() == pytest.approx(0.08, rel=0.05)
    scale_px = scene.optics.texture_scale_mm / scene.mm_per_px
    shifted = np.corrcoef(first[:, :-1].ravel(), first[:, 1:].ravel())[0, 1]
    assert shifted == pytest.approx(math.exp(-1 / (4 * scale_px**2)), abs=0.05)  # Gaussian-filtered white noise


def test_motion_blur_length_is_speed_times_exposure():
    scene = small_scene(
        'camera.look="gaussian"',
        "optics.spot_sigma_diameters=0.1",
        "effects.motion_blur=true",
        "optics.blur_samples=16",
        *QUIET,
    )
    camera = Camera(scene)
    speed = 8000.0  # px/s
    moving = camera.expected(frame((250.0, 250.0, speed, 0.0))).astype(np.float64)
    still = camera.expected(frame((250.0, 250.0))).astype(np.float64)

    def spread_x(image):
        cx, _ = centroid(image)
        cols = np.indices(image.shape)[1]
        return (image * (cols - cx) ** 2).sum() / image.sum()

    exposure, count = scene.camera.exposure_s, scene.optics.blur_samples
    blur = (speed * exposure) ** 2 / 12 * (1 - 1 / count**2)  # variance of the evenly spaced instants
    assert spread_x(moving) - spread_x(still) == pytest.approx(blur, rel=0.02)
    assert centroid(moving)[0] == pytest.approx(250.0, abs=1e-3)


@pytest.mark.parametrize(("mean", "deviation"), [(100.0, 5.0), (250.0, 5.0), (254.0, 3.0), (262.0, 5.0), (2.0, 3.0)])
def test_clipped_pixel_information_is_that_of_the_censored_normal(mean, deviation):
    """κ, the share of a pixel's Fisher information about its mean that clipping to [0.5, 254.5] DN leaves, against
    E[score²] integrated numerically: the unclipped values' score (v − μ)/σ², and each limit's probability's."""
    from scipy import integrate, stats

    low, high = 0.5, 254.5
    interior = integrate.quad(
        lambda v: ((v - mean) / deviation**2) ** 2 * stats.norm.pdf(v, mean, deviation), low, high, points=[mean]
    )[0]

    def limit_part(log_probability):
        step = 1e-4
        score = (log_probability(mean + step) - log_probability(mean - step)) / (2 * step)
        return math.exp(log_probability(mean)) * score**2

    above = limit_part(lambda m: stats.norm.logsf(high, m, deviation))
    below = limit_part(lambda m: stats.norm.logcdf(low, m, deviation))
    expected = (interior + above + below) * deviation**2
    assert render._censored_information(mean, deviation, low, high) == pytest.approx(expected, rel=1e-4, abs=1e-9)


def test_saturated_spheres_have_a_larger_bound_than_the_unclipped_ones():
    """A pixel deep in saturation tells nothing: the bound of an overexposed sphere counts its edge alone."""
    spheres = frame((100.3, 120.6))
    bright = ("optics.particle_e=6000", "effects.shot_noise=false")
    clipped = Camera(small_scene(*bright))
    unclipped = Camera(small_scene(*bright, "effects.saturation=false"))
    clipped_x = clipped.crlb(spheres, clipped.expected(spheres))[0][0]
    unclipped_x = unclipped.crlb(spheres, unclipped.expected(spheres))[0][0]
    assert clipped_x > 1.2 * unclipped_x
    dim = ("optics.particle_e=1000", "effects.shot_noise=false")
    normal = Camera(small_scene(*dim)).crlb(spheres, Camera(small_scene(*dim)).expected(spheres))[0][0]
    free = Camera(small_scene(*dim, "effects.saturation=false"))
    assert normal == pytest.approx(free.crlb(spheres, free.expected(spheres))[0][0], rel=1e-6)


def test_saturation_and_quantization():
    camera = Camera(small_scene("optics.particle_e=5000", *QUIET[:2]))
    image = camera.digitize(camera.expected(frame((100.0, 100.0))), 0)
    assert image.dtype == np.uint8 and image.max() == 255 and image[100, 100] == 255
    unclipped = Camera(small_scene("optics.particle_e=5000", *QUIET[:2], *FLOAT))
    values = unclipped.digitize(unclipped.expected(frame((100.0, 100.0))), 0)
    assert values.dtype == np.float32 and values.max() == pytest.approx(500.0) and np.any(values % 1 != 0)
    twelve = Camera(small_scene("camera.bit_depth=12", "optics.particle_e=50000", *QUIET[:2]))
    assert twelve.digitize(twelve.expected(frame((100.0, 100.0))), 0).max() == 4095


def test_out_of_plane_upper_sphere_occludes_and_looks_bigger_and_brighter():
    scene = small_scene("effects.out_of_plane=true", *QUIET, "optics.depth_size_per_mm=0.1")
    camera = Camera(scene)
    low, high = 0.5 * 1.191, 1.1 * 1.191
    # Two spheres 0.8 D apart in projection: the overlap belongs to the upper one, whichever is listed first.
    d = 0.8 * scene.diameter_px
    for z in ([low, high], [high, low]):
        upper_at = 100.0 if z[0] == high else 100.0 + d
        image = camera.expected(frame((100.0, 100.0), (100.0 + d, 100.0), z=z))
        assert image[100, round(upper_at)] == pytest.approx(image.max(), rel=1e-3)
    single = [camera.expected(frame((100.0, 100.0), z=[height])) for height in (low, high)]
    assert single[1].sum() > single[0].sum() * 1.05  # bigger and brighter


def test_an_effect_that_is_off_does_no_work(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("an effect that is off was computed")

    monkeypatch.setattr(render, "illumination_map", refuse)
    monkeypatch.setattr(render, "gaussian_filter", refuse)
    monkeypatch.setattr(np.random, "default_rng", refuse)
    camera = Camera(small_scene(*QUIET[:2]))
    assert len(camera.exposure_instants) == 1
    expected = camera.expected(frame((50.0, 50.0)))
    # Without noise no deviate enters: the frame is the rounded, clipped signal, whatever the frame's noise key.
    clean = np.clip(np.floor(expected * np.float32(camera.gain) + np.float32(0.5)), 0, 255)
    assert np.array_equal(camera.digitize(expected, 0), clean) and np.array_equal(camera.digitize(expected, 9), clean)


def test_same_seed_same_frames_other_frame_other_noise():
    camera = Camera(small_scene())
    expected = camera.expected(frame((100.0, 100.0)))
    assert np.array_equal(camera.digitize(expected, 3), Camera(small_scene()).digitize(expected, 3))
    assert not np.array_equal(camera.digitize(expected, 3), camera.digitize(expected, 4))


@pytest.fixture(scope="module")
def short_truth(tmp_path_factory):
    path = tmp_path_factory.mktemp("render") / "truth.h5"
    return simulate_truth(path, 4, "--phi", "0.5")


@pytest.mark.parametrize("suffix", [".avi", ".tif", ".h5"])
def test_render_writes_movies_and_adds_the_crlb_to_truth(short_truth, tmp_path, suffix):
    movie = tmp_path / f"movie{suffix}"
    assert main(["render", str(short_truth), "-o", str(movie), "--quiet"]) == 0
    if suffix == ".avi":
        capture = cv2.VideoCapture(str(movie))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
        ok, image = capture.read()
        assert ok and image.shape[:2] == (512, 512)
    elif suffix == ".tif":
        stack = tifffile.imread(movie)
        assert stack.shape == (4, 512, 512) and stack.dtype == np.uint8
    else:
        with h5py.File(movie) as handle:
            assert handle["frames"].shape == (4, 512, 512) and handle["frames"].attrs["fps"] == 840.0
    run = open_run(short_truth)
    truth = run.table("truth")
    inside = truth[(truth.x > 30) & (truth.x < 480) & (truth.y > 30) & (truth.y < 480)]
    assert inside.crlb_x.between(1e-4, 0.1).all() and inside.crlb_y.between(1e-4, 0.1).all()
    assert run.attrs["camera_look"] == "disk" and run.attrs["movie_frames"] == 4


def test_render_is_reproducible(short_truth, tmp_path):
    first, second = tmp_path / "a.h5", tmp_path / "b.h5"
    assert main(["render", str(short_truth), "-o", str(first), "--quiet"]) == 0
    assert main(["render", str(short_truth), "-o", str(second), "--quiet"]) == 0
    with h5py.File(first) as a, h5py.File(second) as b:
        assert np.array_equal(a["frames"][()], b["frames"][()])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "camera.center_mm=[40.0, 0.0]"], "outside the cell"),
        (["--set", "effects.sparkle=true"], "unknown key 'effects.sparkle'"),
        (["--set", "particles.phi=0.6"], "'particles' is fixed by the simulation"),
        (["--set", "camera.bit_depth=12"], "AVI holds 8-bit frames only"),
    ],
)
def test_render_bad_input_exits_2_and_leaves_no_movie(short_truth, tmp_path, capsys, args, message):
    movie = tmp_path / "movie.avi"
    assert main(["render", str(short_truth), "-o", str(movie), *args]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and message in error[0]
    assert not any(tmp_path.iterdir())


def test_render_refuses_a_file_without_truth_and_an_unwritable_output(tmp_path, capsys):
    empty = tmp_path / "run.h5"
    write_stage(empty, "detections", {"detections": pd.DataFrame({"frame": [0], "x": [1.0], "y": [1.0]})})
    assert main(["render", str(empty), "-o", str(tmp_path / "m.avi")]) == 2
    assert "has no ground truth" in capsys.readouterr().err
    assert main(["render", str(empty), "-o", str(tmp_path / "missing" / "m.avi")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]
