"""Detection: fitting the ideal particle to rendered frames with known truth, and the hard cases."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from pipeline.cli import main
from pipeline.config import build, read_toml
from pipeline.detect import COLUMNS, DetectConfig, estimate_diameter, estimated_diameter, make_locator
from pipeline.detect.frame_ops import levels
from pipeline.detect.movie import detect_movie
from pipeline.readers import ArrayMovie
from pipeline.store import open_run
from synthetic.bench import hard_scene
from synthetic.render import Camera, FrameInput, frame_inputs
from synthetic.simulate import simulate
from synthetic.validate import figures, match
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


METHODS = ("fast", "accurate")
"""The model fits, held to the Cramér–Rao bound and to overlapping pairs."""
ALL_METHODS = (*METHODS, "centroid", "radial-symmetry")
"""Every method, held to the hard cases."""


@pytest.mark.parametrize("method", METHODS)
def test_finds_every_sphere_and_reaches_the_cramer_rao_bound(rendered, method):
    scene, frames = rendered
    locator = make_locator(config(method=method, diameter_px=scene.diameter_px))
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
    # An efficient estimator has median |error| = 0.674 σ; both fits reach about 0.8 σ_CRLB here.
    assert np.all(np.median(np.concatenate(ratios), axis=0) < 1.2), method


@pytest.mark.parametrize("method", ALL_METHODS)
def test_uniform_and_empty_frames_give_no_detection(method):
    locator = make_locator(config(method=method, diameter_px=40.65))
    assert len(locator.locate(np.full((64, 64), 37, dtype=np.uint8))) == 0
    assert len(locator.locate(np.zeros((64, 64), dtype=np.uint16))) == 0


@pytest.mark.parametrize("method", ALL_METHODS)
def test_a_sphere_beside_one_cut_by_the_frame_edge_is_fitted(rendered, method):
    scene, _ = rendered
    camera = Camera(small_scene("effects.shot_noise=false", "effects.read_noise=false"))
    spheres = FrameInput(np.array([100.3, 8.0]), np.array([200.6, 300.0]), np.zeros(2), np.zeros(2))
    image = camera.digitize(camera.expected(spheres), 0)
    table = make_locator(config(method=method, diameter_px=scene.diameter_px)).locate(image)
    assert np.isfinite(table.to_numpy()).all()
    centre = table[(table.x - 100.3).abs() < 1]
    assert len(centre) == 1 and abs(centre.x.iloc[0] - 100.3) < 0.05 and abs(centre.y.iloc[0] - 200.6) < 0.05


def test_detect_adds_detections_beside_the_truth(movie, tmp_path):
    truth, avi = movie
    run_file = tmp_path / "run.h5"
    run_file.write_bytes(truth.read_bytes())
    assert main(["detect", str(avi), "-o", str(run_file), "--frames", "1:5", "--quiet"]) == 0
    run = open_run(run_file)
    detections = run.table("detections")
    assert list(detections.columns) == ["frame", *COLUMNS]
    assert sorted(detections.frame.unique()) == [1, 2, 3, 4] and np.isfinite(detections.to_numpy()).all()
    assert run.has_table("truth") and run.attrs["fps"] == 840.0
    per_frame = detections.groupby("frame").size()
    assert per_frame.between(100, 250).all()


def test_detect_keeps_the_frames_before_a_truncation(movie, tmp_path, capsys):
    _, avi = movie
    cut = tmp_path / "cut.avi"
    data = avi.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "run.h5"
    assert main(["detect", str(cut), "-o", str(out), "--quiet"]) == 2
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and str(cut) in message[0] and "at frame" in message[0]
    frames = open_run(out).table("detections").frame.unique()
    broken_at = int(re.search(r"at frame (\d+)", message[0]).group(1))
    assert f"the detections of the {broken_at} frames before it are in {out}" in message[0]
    assert sorted(frames) == list(range(broken_at)) and broken_at >= 1


@pytest.mark.parametrize(
    ("content", "extra", "problem"),
    [
        (b"", [], "is empty (0 bytes)"),
        (b"not a movie" * 100, [], "is not a video"),
        (None, ["--frames", "4:99"], "has 6 frames"),
        ("int32-stack", [], "holds int32 pixels"),
        ("no-frames", [], "holds no frames"),
    ],
)
def test_detect_bad_input_exits_2_and_leaves_the_output(movie, tmp_path, capsys, content, extra, problem):
    _, avi = movie
    source = avi
    if content in ("int32-stack", "no-frames"):
        source = tmp_path / "bad.h5"
        with h5py.File(source, "w") as handle:
            handle["frames"] = np.zeros((3, 16, 16) if content == "int32-stack" else (0, 16, 16), dtype=np.int32)
    elif content is not None:
        source = tmp_path / "bad.avi"
        source.write_bytes(content)
    out = tmp_path / "run.h5"
    out.write_bytes(b"")  # an existing file that must stay as it is
    assert main(["detect", str(source), "-o", str(out), *extra]) == 2
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and problem in message[0]
    assert out.read_bytes() == b""


def _render(spheres: FrameInput, *overrides: str) -> np.ndarray:
    camera = Camera(small_scene("effects.shot_noise=false", "effects.read_noise=false", *overrides))
    return camera.digitize(camera.expected(spheres), 0)


def _pairs(xs, ys) -> FrameInput:
    return FrameInput(np.asarray(xs, float), np.asarray(ys, float), np.zeros(len(xs)), np.zeros(len(xs)))


def _nearest(table, x, y):
    distance = np.hypot(table.x - x, table.y - y)
    return table.iloc[int(np.argmin(distance))], float(distance.min())


@pytest.mark.parametrize(
    ("overrides", "label"),
    [
        ((), "8-bit"),
        (("camera.bit_depth=12", "camera.gain_dn_per_e=1.5"), "16-bit (12 bits used)"),
        (("optics.particle_e=6000",), "saturated"),
    ],
)
@pytest.mark.parametrize("method", ALL_METHODS)
def test_one_sphere_is_found_where_it_is_in_8_bit_16_bit_and_saturated_frames(rendered, overrides, label, method):
    scene, _ = rendered
    image = _render(_pairs([200.3], [150.7]), *overrides)
    if label.startswith("16"):
        assert image.dtype == np.uint16 and image.max() > 255
    if label == "saturated":
        assert (image == 255).sum() > 500  # the whole disk is clipped
    table = make_locator(config(method=method, diameter_px=scene.diameter_px)).locate(image)
    assert len(table) == 1 and np.isfinite(table.to_numpy()).all(), label
    assert abs(table.x[0] - 200.3) < 0.02 and abs(table.y[0] - 150.7) < 0.02, (label, table)


def test_an_overexposed_movie_with_d_given_is_fitted_with_its_clipped_pixels_censored():
    # configs/scenes/hard/overexposed.toml: φ = 0.80, a sphere's peak three times the 8-bit range, 87 % of the
    # pixels at 255. Its plate (an even 40 DN) and light cannot be read between spheres whose clipped edges meet: the
    # frames are fitted as read, by the whole frame's model, which censors the clipped pixels. With the frames
    # prepared and the clipped pixels fitted as data, the errors were 24 (robust) and 28 (RMS) times the bound. With
    # the caps beyond the frame's edge whose halo shows only a column or two left out of the model, the RMS was 2.4
    # (the bench's 40 frames) and 3.2 here; with them started, and the neighbours of a cap start that came to nothing
    # fitted again without it, 1.4 and 1.2.
    scene, truth, images = hard_scene("overexposed", 3)
    found = detect_movie(ArrayMovie(images, fps=840.0), diameter_px=scene.diameter_px)
    topics = [note.topic for note in found.notes]
    assert found.method == "accurate" and "method" in topics and "saturation" in topics
    assert "plate" not in topics and "light" not in topics
    shape = images[0].shape
    result = figures(match(found.table, truth, scene.diameter_px, shape), scene.diameter_px, shape)
    assert result["recall"] == 1.0 and result["precision"] == 1.0, result
    for axis in ("x", "y"):
        assert result[f"sigma_over_crlb_robust_{axis}"] < 1.5 and result[f"sigma_over_crlb_rms_{axis}"] < 1.5, result


def test_a_dim_movie_is_fitted_by_the_whole_frames_model_from_nothing_given():
    # configs/scenes/hard/dim.toml: φ = 0.80, the spheres two digital numbers over the plate under one of noise. A
    # single pixel's levels are the noise's, so the thresholded outlines fall apart: the fast method found 80 % at 15
    # times the bound, and D could not be estimated. The frame averaged over 5 × 5 pixels gives the levels, the
    # spheres' spacing the first D, and the whole frame's model every sphere near the bound.
    scene, truth, images = hard_scene("dim", 3)
    found = detect_movie(ArrayMovie(images, fps=840.0))
    assert found.method == "accurate" and any("model of the whole frame" in note.text for note in found.notes)
    assert found.diameter_px == pytest.approx(scene.diameter_px, rel=0.005)
    shape = images[0].shape
    result = figures(match(found.table, truth, scene.diameter_px, shape), scene.diameter_px, shape)
    assert result["recall"] == 1.0 and result["precision"] == 1.0, result
    for axis in ("x", "y"):
        assert result[f"sigma_over_crlb_robust_{axis}"] < 1.3 and result[f"sigma_over_crlb_rms_{axis}"] < 1.3, result
    assert bool(found.attrs["quality_usable"]) and found.attrs["quality_contrast"] > 20


@pytest.mark.parametrize(
    ("method", "separation_d"),
    [(method, 1.0) for method in ALL_METHODS] + [(method, 0.8) for method in METHODS],
)
def test_two_spheres_at_d_and_overlapping_at_0_8_d_are_both_found(rendered, separation_d, method):
    scene, _ = rendered
    d = scene.diameter_px
    xs, ys = [250.2, 250.2 + separation_d * d], [260.4, 260.4]
    table = make_locator(config(method=method, diameter_px=d)).locate(_render(_pairs(xs, ys)))
    assert len(table) == 2 and np.isfinite(table.to_numpy()).all()
    for x, y in zip(xs, ys, strict=True):
        _, distance = _nearest(table, x, y)
        assert distance < 0.05 * d, (separation_d, table)


def test_the_accurate_method_starts_the_spheres_its_model_lacks_where_they_are():
    # A sphere at the bottom of the gap behind one at the top (projections 0.82 D apart), and a cap whose centre lies
    # 0.4 R beyond the frame's edge. With only the upper sphere in the model, the gain map starts one sphere on each.
    d = small_scene().diameter_px
    xs, ys, zs = (
        np.array([250.3, 250.3 + 0.82 * d, -0.2 * d]),
        np.array([260.7, 262.1, 120.4]),
        np.array([1.3, 0.6, 1.0]),
    )
    image = _render(FrameInput(xs, ys, np.zeros(3), np.zeros(3), zs), "effects.out_of_plane=true")
    locator = make_locator(config(method="accurate", diameter_px=d))
    plate, top = levels(image.astype(np.float32))
    found = np.column_stack(
        locator.missing(image.astype(np.float32), None, plate, top, xs[:1], ys[:1], np.array([top]))
    )
    assert len(found) == 2
    assert np.hypot(*(found[np.argmin(found[:, 0])] - [xs[2], ys[2]])) < 2.0
    assert np.hypot(*(found[np.argmax(found[:, 0])] - [xs[1], ys[1]])) < 2.0
    table = locator.locate(image)
    assert len(table) == 3
    for x, y in zip(xs, ys, strict=True):
        assert _nearest(table, x, y)[1] < 0.5


@pytest.mark.slow
def test_the_accurate_method_finds_the_overlapping_projections_out_of_the_plane():
    """Out of the focal plane, projections overlap down to 0.8 D and the lower spheres are partly hidden. Over 84
    frames of the small cell at φ = 0.72 the accurate method finds 99.97 % of the 10 704 spheres, with no spurious
    one; before the gain map (:meth:`JointFitLocator.missing`) it found 99.83 %."""
    scene = small_scene("particles.phi=0.72", "run.frames=84", "effects.out_of_plane=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    locator = make_locator(config(method="accurate", diameter_px=scene.diameter_px))
    found, truth = [], []
    for index, spheres in enumerate(inputs):
        found.append(locator.locate(camera.digitize(camera.expected(spheres), index)).assign(frame=index))
        truth.append(pd.DataFrame({"frame": index, "x": spheres.x, "y": spheres.y}))
    shape = (scene.camera.sensor_px[1], scene.camera.sensor_px[0])
    pairs = match(pd.concat(found, ignore_index=True), pd.concat(truth, ignore_index=True), scene.diameter_px, shape)
    result = figures(pairs, scene.diameter_px, shape)
    assert result["recall"] >= 0.999 and result["precision"] >= 0.999, result


def test_a_cine_of_the_same_frames_gives_the_same_detections(movie, tmp_path):
    from pipeline.readers import open_movie
    from tests.cine_files import write_cine

    _, avi = movie
    with open_movie(avi) as reader:
        frames = np.stack([frame for _, frame in reader])
    cine = write_cine(tmp_path / "movie.cine", frames[:3], fps=840)
    for source, out in ((avi, tmp_path / "avi.h5"), (cine, tmp_path / "cine.h5")):
        assert main(["detect", str(source), "-o", str(out), "--frames", "0:3", "--quiet"]) == 0
    from_avi, from_cine = open_run(tmp_path / "avi.h5"), open_run(tmp_path / "cine.h5")
    assert from_avi.table("detections").equals(from_cine.table("detections"))
    assert from_cine.attrs["fps"] == 840.0


def test_the_diameter_is_estimated_from_a_frame_within_half_a_percent(rendered):
    scene, frames = rendered
    estimate = estimate_diameter(frames[0][0], config())
    assert abs(estimate / scene.diameter_px - 1.0) < 0.005, (estimate, scene.diameter_px)
    with pytest.raises(ValueError, match="uniform"):
        estimate_diameter(np.full((64, 64), 9, dtype=np.uint8), config())


def test_uneven_light_does_not_pass_for_a_wider_outline():
    # Under vignetting the centres behind the outline estimate missed the dim spheres, whose light then showed an
    # edge 32 px from their neighbours' centres: D came out 63.8 px. An outline wider than 1.25 spacings is refused
    # and the bright-disk fit is kept.
    scene = small_scene("particles.phi=0.72", "run.frames=1", "effects.illumination=true")
    camera = Camera(scene)
    _, inputs = frame_inputs(simulate(scene).truth, scene)
    diameter, how = estimated_diameter(camera.digitize(camera.expected(inputs[0]), 0), config())
    assert how == "the bright-disk fit" and abs(diameter / scene.diameter_px - 1.0) < 0.005, (diameter, how)


def test_detect_estimates_d_when_the_movie_does_not_say_it(movie, tmp_path, capsys):
    _, avi = movie
    out = tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(out), "--frames", "0:1"]) == 0
    note = [line for line in capsys.readouterr().err.splitlines() if "estimated" in line]
    assert len(note) == 1 and "give --diameter-px" in note[0]
    run = open_run(out)
    assert run.attrs["diameter_estimated"] and abs(run.attrs["diameter_px"] / 40.6528 - 1.0) < 0.005
