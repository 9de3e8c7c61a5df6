"""The fast method's own parts: its opacity tables, the per-sphere size for out-of-plane pairs, the flat field for
uneven light, the plate map for a textured plate, and the CLI's choice of method, threads and region."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

import pipeline
from pipeline.cli import main
from pipeline.detect import FlatFielded, estimate_illumination, estimate_plate, make_locator
from pipeline.detect.edge_fit import FastLocator
from pipeline.detect.edge_model import bottom_first, opacity_tables
from pipeline.detect.frame_ops import (
    TABLE_STEP_PX2,
    TRANSMITTANCE_REACH_PX,
    levels,
    median,
    neighbours,
    shrink,
    shrink_factor,
    stable_order,
)
from pipeline.detect.hidden import uncovered_starts
from synthetic.render import Camera, FrameInput, frame_inputs
from synthetic.simulate import simulate
from tests.conftest import small_scene
from tests.test_detect import _pairs, _render, config


def test_the_opacity_table_is_the_ideal_particle_averaged_over_a_pixel():
    radius, width = 20.3, 1.5
    transparency, slope = opacity_tables(radius, width)
    inner, outer = TRANSMITTANCE_REACH_PX
    # The exact pixel average at a centre-to-pixel offset along x, by 64 × 64 samples of the ideal particle.
    samples = (np.arange(64) + 0.5) / 64 - 0.5
    for r in (radius - 3.0, radius - 1.0, radius, radius + 0.7, radius + 2.5):
        u, v = np.meshgrid(r + samples, samples)
        exact = np.mean(1.0 / (1.0 + np.exp(2.0 * (np.hypot(u, v) - radius) / width)))
        index = r * r / TABLE_STEP_PX2
        lower = int(index)
        tabulated = transparency[lower] + (transparency[lower + 1] - transparency[lower]) * (index - lower)
        assert abs((1.0 - tabulated) - exact) < 2e-4, r
    r = np.sqrt(np.arange(len(transparency)) * TABLE_STEP_PX2)
    assert np.all(transparency[r < radius - inner] == 0.0) and np.all(transparency[r > radius + outer] == 1.0)
    assert np.all(slope[(r > radius - 3) & (r < radius + 3)] < 0)  # the profile falls through the edge


@pytest.mark.parametrize("dtype, top", [(np.uint8, 256), (np.uint16, 4096), (np.uint8, 3)])
def test_the_levels_of_an_integer_frame_are_its_5th_and_99_5th_percentiles(dtype, top):
    # The lowest value whose cumulative count reaches 5 % and 99.5 % of the pixels, counted here with numpy.
    rng = np.random.default_rng(7)
    for shape in ((1, 1), (7, 13), (128, 128)):
        image = rng.integers(0, top, shape).astype(dtype)
        cumulative = np.cumsum(np.bincount(image.ravel()))
        expected = np.searchsorted(cumulative, [0.05 * image.size, 0.995 * image.size], side="left")
        assert levels(image) == (float(expected[0]), float(expected[1]))
    assert levels(np.full((5, 5), 9, dtype=dtype)) == (9.0, 9.0)
    assert levels(np.zeros((0, 4), dtype=dtype)) == (0.0, 0.0)


def test_fitting_each_size_places_an_overlapping_pair_at_different_heights():
    # Spheres at the bottom and the top of the gap look 1.4 % different in size and 11 % in brightness, and the upper
    # hides part of the lower; their projections overlap at 0.82 D. With each size fitted, the sizes also tell which
    # lies in front, and the pair is composited in that order.
    d = small_scene().diameter_px
    xs, ys = np.array([250.3, 250.3 + 0.82 * d]), np.array([260.7, 262.1])
    image = _render(FrameInput(xs, ys, np.zeros(2), np.zeros(2), np.array([0.6, 1.3])), "effects.out_of_plane=true")
    errors = {}
    for fit_size in (False, True):
        table = make_locator(config(method="fast", diameter_px=d, fit_size=fit_size)).locate(image)
        assert len(table) == 2
        found = table.sort_values("x")[["x", "y"]].to_numpy()
        errors[fit_size] = np.abs(found - np.column_stack([xs, ys])).max()
    assert errors[True] < 0.01 and errors[False] > 3.0 * errors[True], errors


def test_saturated_pixels_are_left_out_of_the_fit():
    # A sphere whose whole disk is clipped at 255: fitting the clipped pixels as if they were the model's biased the
    # centre by up to 0.02 px (0.06 with every second row in the last step), by the centre's phase; without them the
    # fit is within 0.001 px at every phase.
    d = small_scene().diameter_px
    for stride in (1, 2):
        locator = make_locator(config(method="fast", diameter_px=d, fast_last_stride=stride))
        for y in np.linspace(150.0, 151.0, 6):
            image = _render(_pairs([200.3], [y]), "optics.particle_e=6000")
            assert (image == 255).sum() > 500
            table = locator.locate(image)
            assert len(table) == 1
            assert abs(table.x[0] - 200.3) < 1e-3 and abs(table.y[0] - y) < 1e-3, (stride, y, table)


@pytest.mark.parametrize(
    "depth_radii",
    [
        pytest.param(
            0.3,
            marks=pytest.mark.xfail(
                strict=True, reason="a cap less than R/2 deep whose chords fail is fitted pixels off (border_caps)"
            ),
        ),
        0.6,
        0.9,
    ],
)
def test_a_cap_beyond_the_edge_touching_a_sphere_inside_is_fitted_and_spares_it(depth_radii):
    # The cap's centre lies depth · R beyond the top edge, the sphere inside touches it from below: along the columns
    # between them the light never falls to half, so the chords cannot place the cap, and the sphere inside lies
    # near the mirror image of the cap's centre, where it took the cap's run along the edge for its own chord. A cap
    # left out, or fitted pixels off, biases the sphere inside (here 0.03 px before the fix).
    d = small_scene().diameter_px
    xs = np.array([200.3, 200.3, 200.3 + 1.02 * d])
    ys = np.array([-depth_radii * d / 2, -depth_radii * d / 2 + d, 80.6])
    image = _render(_pairs(xs, ys))
    table = make_locator(config(method="fast", diameter_px=d)).locate(image)
    found = table[["x", "y"]].to_numpy()
    distance, nearest = cKDTree(found).query(np.column_stack([xs, ys]))
    assert len(table) == 3 and len(set(nearest)) == 3, table
    assert distance[0] < 0.05 and distance[1] < 0.005 and distance[2] < 0.005, distance


EDGE_PATCHES = {
    "a cap showing a column": (
        [
            [30.40, 234.50], [54.82, 301.74], [64.74, 259.64], [-26.39, 333.95], [10.85, 315.40], [88.25, 335.49],
            [9.33, 357.25], [-9.29, 247.78], [106.29, 246.97], [-0.18, 206.95], [20.62, 275.90], [39.38, 193.85],
            [-19.43, 287.13], [48.13, 342.63], [76.24, 216.83], [95.37, 291.05],
        ],
        10,
        12,
    ),
    "a cap whose candidate the chords move inside": (
        [
            [-14.52, 340.38], [-22.83, 450.17], [-35.43, 375.77], [-12.86, 410.20], [18.99, 448.72], [24.72, 392.70],
            [43.62, 356.18], [54.85, 428.01], [88.73, 347.90], [74.81, 386.99], [99.22, 467.26], [106.11, 426.59],
            [55.37, 470.06],
        ],
        5,
        3,
    ),
}  # fmt: skip
"""Spheres near the left edge of the bench's back-lit φ = 0.72 movie (px), with the index of a sphere beside a cap
beyond the edge and of the cap. Frame 746: the sphere at (20.62, 275.90) is 0.29 px from touching the edge, and the
cap at (−19.43, 287.13) shows about one column. Frame 347: the cap at (−12.86, 410.20), 0.63 R beyond the edge."""


@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("case", list(EDGE_PATCHES))
def test_a_cap_beyond_the_edge_is_fitted_and_spares_the_sphere_beside_it(case, noise):
    # "a cap showing a column": along the edge the cap's light and the sphere's run together above the half level,
    # and the run was taken for the sphere's own chord; with the cap left out, the sphere was fitted 1.43 px off
    # (1.58 px with noise), 300 times its CRLB. "a cap whose candidate the chords move inside": the chords moved the
    # cap's candidate, on the edge, to 4.3 px inside, where it was fitted as a second sphere beside the cap found along
    # the edge; the one kept of the two lay 18 px from the cap's centre, and the neighbour 0.09 px off (0.13 px with
    # noise). The rest of the frame is a lattice 1.08 D apart; the back-lit look's uneven light lies over all of it.
    from tests.test_appearance import BACKLIT

    patch, beside, cap = EDGE_PATCHES[case]
    patch = np.array(patch)
    d = small_scene().diameter_px
    pitch = 1.08 * d
    lattice = np.array(
        [
            (x, y)
            for row, y in enumerate(np.arange(d / 2, 512 + d / 2, pitch * np.sqrt(3) / 2))
            for x in np.arange((row % 2) * pitch / 2 + 0.3 * d, 512 + d / 2, pitch)
        ]
    )
    spheres = np.vstack([patch, lattice[cKDTree(patch).query(lattice)[0] > 1.05 * d]])
    quiet = () if noise else ("effects.shot_noise=false", "effects.read_noise=false")
    camera = Camera(small_scene(*quiet, *BACKLIT))
    image = camera.digitize(camera.expected(_pairs(spheres[:, 0], spheres[:, 1])), 0)
    found = pipeline.detect_movie(np.stack([image, image]), diameter_px=d, workers=1)
    assert found.method == "fast" and found.attrs["polarity"] == "dark"
    table = found.table[found.table.frame == 0]
    distance = cKDTree(table[["x", "y"]].to_numpy()).query(spheres)[0]
    # Every sphere whose edge shows is found once (those centred more than R beyond the edge do not show).
    shows = (spheres > -d / 2).all(axis=1) & (spheres < 511 + d / 2).all(axis=1)
    assert len(table) == shows.sum() and np.all(distance[shows] < 0.5), distance[shows].max()
    assert distance[beside] < 0.02 and distance[cap] < 0.5, (distance[beside], distance[cap])


def test_light_no_kept_fit_explains_becomes_a_start():
    # Three spheres; the fits kept account for two of them. One start appears, on the third, and none elsewhere;
    # with the third overlapping a kept sphere at 0.85 D, the start lies on its visible crescent.
    d = small_scene().diameter_px
    r = d / 2
    factor = shrink_factor(d)
    for gap in (1.3, 0.85):
        xs = np.array([150.0, 150.0 + 1.3 * d, 150.0 + (1.3 + gap) * d])
        ys = np.array([200.0, 201.0, 199.5])
        image = _render(_pairs(xs, ys)).astype(np.float64)
        small = shrink(image, factor)
        level = 0.5 * (float(small.min()) + float(small.max()))
        keep = np.array([True, True])
        none = np.zeros(0)
        found_x, found_y = uncovered_starts(small, level, factor, xs[:2], ys[:2], keep, none, none, r)
        assert len(found_x) == 1, (gap, found_x, found_y)
        if gap > 1.0:  # free: the start lies on the sphere, to the shrunk frame's pixel
            assert np.hypot(found_x[0] - xs[2], found_y[0] - ys[2]) < factor
        else:  # on the visible crescent, at least 0.9 D from the kept sphere that hides part of it
            assert np.hypot(found_x[0] - xs[1], found_y[0] - ys[1]) >= 0.9 * d - 1e-9
            assert np.hypot(found_x[0] - xs[2], found_y[0] - ys[2]) < 0.15 * d
        # A start already taken there, or a kept fit on the third sphere, leaves nothing to start.
        taken = uncovered_starts(small, level, factor, xs[:2], ys[:2], keep, xs[2:], ys[2:], r)[0]
        explained = uncovered_starts(small, level, factor, xs, ys, np.ones(3, dtype=bool), none, none, r)[0]
        assert len(taken) == 0 and len(explained) == 0


def test_the_shared_median_and_sort_are_numpy_s():
    keys = np.array([2.0, -1.0, 2.0, 0.5, -1.0, 2.0])
    assert list(stable_order(keys)) == [1, 4, 3, 0, 2, 5]  # equal keys keep their order
    assert median(keys) == 1.25 and median(keys[:5]) == 0.5
    rng = np.random.default_rng(4)
    values = rng.normal(size=101)
    assert median(values) == np.median(values) and median(values[:100]) == np.median(values[:100])
    tied = rng.integers(0, 5, 300).astype(float)  # numba's quicksort would reorder these ties
    assert np.array_equal(stable_order(tied), np.argsort(tied, kind="stable"))


def test_neighbours_are_ordered_from_the_farthest_from_the_camera():
    rng = np.random.default_rng(3)
    xs, ys = rng.uniform(0, 100, 60), rng.uniform(0, 100, 60)
    sizes = rng.uniform(0.85, 1.2, 60)  # q = (R / R_sphere)²: the larger q, the smaller the image, the farther
    starts, near = neighbours(xs, ys, 30.0)
    before = [sorted(near[starts[m] : starts[m + 1]]) for m in range(60)]
    bottom_first(starts, near, sizes)
    for m in range(60):
        listed = near[starts[m] : starts[m + 1]]
        assert sorted(listed) == before[m]
        assert np.all(np.diff(sizes[listed]) <= 0)


def test_detect_runs_the_chosen_method_on_the_chosen_threads(movie, tmp_path):
    _, avi = movie
    runs = {}
    choices = {"fast1": ["--workers", "1"], "fast2": ["--workers", "2"], "accurate": ["--method", "accurate"]}
    for name, extra in choices.items():
        out = tmp_path / f"{name}.h5"
        assert main(["detect", str(avi), "-o", str(out), "--frames", "0:3", "--quiet", *extra]) == 0
        with h5py.File(out, "r") as run:
            runs[name] = (run.attrs["detect_method"], {key: run["detections"][key][:] for key in ("frame", "x", "y")})
    assert runs["fast1"][0] == "fast" and runs["accurate"][0] == "accurate"
    for key in ("frame", "x", "y"):  # threads change nothing but the speed
        assert np.array_equal(runs["fast1"][1][key], runs["fast2"][1][key])
    # The two methods agree on the spheres at least D/2 inside the frame (they treat the frame's edge differently).
    d = small_scene().diameter_px
    inside = [
        np.count_nonzero((t["x"] > d / 2) & (t["x"] < 511 - d / 2) & (t["y"] > d / 2) & (t["y"] < 511 - d / 2))
        for t in (runs["fast1"][1], runs["accurate"][1])
    ]
    assert inside[0] == inside[1] > 0


def test_a_region_keeps_positions_in_the_whole_frame(movie, tmp_path):
    _, avi = movie
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    assert main(["detect", str(avi), "-o", str(whole), "--frames", "0:1", "--quiet"]) == 0
    assert main(["detect", str(avi), "-o", str(part), "--frames", "0:1", "--region", "100:400,50:450", "--quiet"]) == 0
    with h5py.File(whole, "r") as a, h5py.File(part, "r") as b:
        x, y = a["detections/x"][:], a["detections/y"][:]
        px, py = b["detections/x"][:], b["detections/y"][:]
        assert list(b.attrs["region_px"]) == [100, 400, 50, 450]
    d = small_scene().diameter_px
    # Centres lie in the region, or within D/2 of it for spheres its edge cuts.
    assert np.all((px > 100 - d / 2) & (px < 400 + d / 2) & (py > 50 - d / 2) & (py < 450 + d / 2))
    # Spheres well inside the region are found where the whole frame finds them.
    deep = (x > 100 + d) & (x < 400 - d) & (y > 50 + d) & (y < 450 - d)
    for cx, cy in zip(x[deep], y[deep], strict=True):
        assert np.min(np.hypot(px - cx, py - cy)) < 0.05


@pytest.mark.parametrize(("extra", "problem"), [(["--workers", "0"], "--workers"), (["--region", "5:5,0:9"], "empty")])
def test_bad_threads_or_region_exit_2(movie, tmp_path, capsys, extra, problem):
    _, avi = movie
    out = tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(out), "--quiet", *extra]) == 2
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and problem in message[0] and not out.exists()


def test_uneven_light_is_fitted_and_divided_out():
    scene = small_scene("particles.phi=0.72", "run.frames=2", "effects.illumination=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    spheres = inputs[1]
    expected = camera.expected(spheres)
    image = camera.digitize(expected, 1)
    crlb_x, _ = camera.crlb(spheres, expected)
    locator = make_locator(config(method="fast", diameter_px=scene.diameter_px))
    light = estimate_illumination(camera.digitize(camera.expected(inputs[0]), 0), locator)
    truth = camera.light / camera.light.mean()
    assert light is not None and np.max(np.abs(light / truth - 1.0)) < 0.03  # 0.69–1.13 across the frame
    d = scene.diameter_px
    inside = (spheres.x > d / 2) & (spheres.x < 511 - d / 2) & (spheres.y > d / 2) & (spheres.y < 511 - d / 2)
    medians = {}
    for name, chosen in (("raw", locator), ("flat", FlatFielded(locator, light))):
        table = chosen.locate(image)
        distance, match = cKDTree(table[["x", "y"]].to_numpy()).query(np.column_stack([spheres.x, spheres.y]))
        assert np.all(distance[inside] < 1.0)
        errors = np.abs(table.x.to_numpy()[match] - spheres.x)[inside] / crlb_x[inside]
        medians[name] = np.median(errors)
    assert medians["flat"] < 1.2 < 3.0 < medians["raw"], medians
    # Evenly lit frames are left alone.
    assert (
        estimate_illumination(
            _render(FrameInput(np.array([200.0]), np.array([200.0]), np.zeros(1), np.zeros(1))), locator
        )
        is None
    )


def test_uneven_light_is_found_on_a_textured_plate_too():
    # On this frame a cap beyond the bottom edge, 7 px deep, is fitted a few pixels off; the plate test, which would
    # take its light for plate, looks only at pixels at least R inside the frame.
    scene = small_scene("particles.phi=0.72", "run.frames=1", "effects.illumination=true", "effects.background=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    image = camera.digitize(camera.expected(inputs[0]), 0)
    light = estimate_illumination(image, make_locator(config(method="fast", diameter_px=scene.diameter_px)))
    truth = camera.light / camera.light.mean()
    assert light is not None and np.max(np.abs(light / truth - 1.0)) < 0.05  # 3.1 %


@pytest.mark.slow  # it simulates 0.9 s of an out-of-plane layer (two minutes here)
def test_a_brightness_that_follows_the_heights_is_not_taken_for_light():
    """Out of the focal plane the spheres' brightness follows their height, which a cubic in x and y can fit beyond
    chance (it does on this frame); the plate between them stays flat, so no flat field is applied."""
    scene = small_scene("particles.phi=0.72", "run.frames=1", "effects.out_of_plane=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    image = camera.digitize(camera.expected(inputs[0]), 0)
    locator = make_locator(config(method="fast", diameter_px=scene.diameter_px))
    assert estimate_illumination(image, locator) is None


@pytest.fixture(scope="module")
def textured():
    """48 frames of the small cell's window at φ = 0.72 on the sand-blasted plate (``background``), with the CRLB of
    the last four."""
    scene = small_scene("particles.phi=0.72", "run.frames=48", "effects.background=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    frames, checked = [], []
    for index, spheres in enumerate(inputs):
        expected = camera.expected(spheres)
        frames.append(camera.digitize(expected, index))
        if index >= len(inputs) - 4:
            checked.append((frames[-1], spheres, camera.crlb(spheres, expected)[0]))
    return scene, camera, inputs, frames, checked


def test_the_plate_map_is_the_rendered_texture(textured):
    """From 48 frames: correlation 0.94 with the rendered plate a diameter from the frame's edge, RMS 0.028."""
    scene, camera, _, frames, _ = textured
    locator = FastLocator(config(method="fast", diameter_px=scene.diameter_px))
    plate = estimate_plate(lambda: iter(frames), locator)
    truth = camera.plate / np.median(camera.plate)  # 8 % texture
    margin = int(scene.diameter_px)
    inner = (slice(margin, -margin), slice(margin, -margin))
    assert plate is not None and plate.shape == truth.shape
    assert np.corrcoef(plate[inner].ravel(), truth[inner].ravel())[0, 1] > 0.9
    assert np.sqrt(np.mean((plate[inner] - truth[inner]) ** 2)) < 0.04


def test_fitting_against_the_plate_map_removes_the_texture_bias(textured):
    """Median |error| / CRLB in x: 2.32 against an even plate, 1.04 against the map."""
    scene, _, _, frames, checked = textured
    config_ = config(method="fast", diameter_px=scene.diameter_px)
    plate = estimate_plate(lambda: iter(frames), FastLocator(config_))
    d = scene.diameter_px
    medians = {}
    for name, locator in (("even", FastLocator(config_)), ("map", FastLocator(config_, plate))):
        ratios = []
        for image, spheres, crlb_x in checked:
            table = locator.locate_array(image)
            inside = (spheres.x > d / 2) & (spheres.x < 511 - d / 2) & (spheres.y > d / 2) & (spheres.y < 511 - d / 2)
            distance, match = cKDTree(table[:, :2]).query(np.column_stack([spheres.x, spheres.y]))
            assert np.all(distance[inside] < 1.0)
            ratios.append(np.abs(table[match, 0] - spheres.x)[inside] / crlb_x[inside])
        medians[name] = np.median(np.concatenate(ratios))
    assert medians["map"] < 1.2 < 2.0 < medians["even"], medians


def test_an_even_plate_gives_no_map(textured):
    scene, _, inputs, _, _ = textured
    even = Camera(small_scene("particles.phi=0.72", "run.frames=48"))
    frames = [even.digitize(even.expected(spheres), index) for index, spheres in enumerate(inputs)]
    assert (
        estimate_plate(lambda: iter(frames), FastLocator(config(method="fast", diameter_px=scene.diameter_px))) is None
    )
