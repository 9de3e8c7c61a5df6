"""No preferred axis: the detections of a transposed frame are the transposed detections, to a fraction of the
Cramér–Rao bound, for every method on the look it is made for."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

import pipeline
from pipeline.store import open_run
from synthetic.cli import render_scene
from synthetic.render import Camera, frame_inputs

D = 40.6528


def _frame_and_bound(avi, truth_path, index=0):
    """Frame ``index`` of a rendered movie and the median CRLB (px) of its spheres, from the scene it records."""
    with pipeline.open_movie(avi) as reader:
        frame = next(iter(reader.read(index, index + 1)))[1]
    run = open_run(truth_path)
    scene = render_scene(run, None, [])
    camera = Camera(scene)
    _, inputs = frame_inputs(run.table("truth"), scene)
    crlb_x, crlb_y = camera.crlb(inputs[index], camera.expected(inputs[index]))
    return frame, float(np.nanmedian(np.concatenate([crlb_x, crlb_y])))


def _transposition_differences(frame, method, margin):
    """|detections of the frame − transposed detections of the transposed frame| (px), for spheres at least
    ``margin`` px inside."""
    straight = pipeline.detect_movie(frame[None], method=method, diameter_px=D, workers=1).table
    turned = pipeline.detect_movie(np.ascontiguousarray(frame.T)[None], method=method, diameter_px=D, workers=1).table
    here = straight[["x", "y"]].to_numpy()
    height, width = frame.shape
    inside = (here[:, 0] >= margin) & (here[:, 0] <= width - 1 - margin)
    inside &= (here[:, 1] >= margin) & (here[:, 1] <= height - 1 - margin)
    distance, _ = cKDTree(turned[["y", "x"]].to_numpy()).query(here[inside])
    return distance


@pytest.fixture(scope="module")
def specular_with_bounds(movie, tmp_path_factory):
    import shutil

    from pipeline.cli import main

    folder = tmp_path_factory.mktemp("specular_crlb")
    truth, avi = folder / "truth.h5", folder / "specular.avi"
    shutil.copyfile(movie[0], truth)
    assert main(["render", str(truth), "-o", str(avi), "--set", "camera.look=specular", "--quiet"]) == 0
    return _frame_and_bound(avi, truth)


@pytest.fixture(scope="module")
def disk_with_bounds(movie, tmp_path_factory):
    import shutil

    from pipeline.cli import main

    folder = tmp_path_factory.mktemp("disk_crlb")
    truth, avi = folder / "truth.h5", folder / "disk.avi"
    shutil.copyfile(movie[0], truth)
    assert main(["render", str(truth), "-o", str(avi), "--quiet"]) == 0
    return _frame_and_bound(avi, truth)


@pytest.mark.parametrize("method", ["accurate", "centroid", "radial-symmetry"])
def test_transposing_a_frame_transposes_the_detections(disk_with_bounds, method):
    frame, bound = disk_with_bounds
    distance = _transposition_differences(frame, method, D / 2)
    assert np.percentile(distance, 99) <= 0.5 * bound


def test_transposing_a_specular_frame_transposes_the_profile_fits(specular_with_bounds):
    frame, bound = specular_with_bounds
    distance = _transposition_differences(frame, "profile", D / 2)
    assert np.percentile(distance, 99) <= 0.5 * bound


def test_the_fast_method_has_no_preferred_axis_away_from_the_frame_edge(disk_with_bounds):
    """Spheres at least 1.5 D inside the frame. Nearer the edge, the caps of spheres the edge cuts still make the
    fast method's fits of their neighbours depend on the order they are fitted in (the bench report measures it)."""
    frame, bound = disk_with_bounds
    distance = _transposition_differences(frame, "fast", 1.5 * D)
    assert np.percentile(distance, 99) <= 0.5 * bound
