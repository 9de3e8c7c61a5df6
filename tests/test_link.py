"""Linking: exact answers on simulated trajectories, hard cases, the CLI and its bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.link import SPACING_SHARE, Tracker, assign, link_detections
from pipeline.store import open_run, write_stage
from synthetic.validate import link_figures


def _link_table(table: pd.DataFrame, search_range: float, memory: int) -> pd.DataFrame:
    tracker = Tracker(search_range=search_range, memory=memory)
    ids = [tracker.link(int(frame), part[["x", "y"]].to_numpy()) for frame, part in table.groupby("frame")]
    return table.assign(particle=np.concatenate(ids))


def _truth_in_px(run) -> tuple[pd.DataFrame, float]:
    _, simulation = run
    truth = simulation.truth
    return truth[["frame", "particle", "x", "y"]].copy(), float(simulation.attrs["diameter_px"])


def _noisy(truth: pd.DataFrame, sigma_px: float, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    noisy = truth[["frame", "x", "y"]].copy()
    noisy["x"] += rng.normal(0, sigma_px, len(noisy))
    noisy["y"] += rng.normal(0, sigma_px, len(noisy))
    return noisy


@pytest.mark.parametrize("fixture", ["dense_run", "fluid_run"])
def test_every_link_is_correct_on_simulated_layers(fixture, request):
    truth, diameter = _truth_in_px(request.getfixturevalue(fixture))
    tracks = _link_table(_noisy(truth, 0.05, seed=3), search_range=0.5 * diameter, memory=2)
    # every true sphere keeps one track id for the whole run, and no id is shared by two spheres
    per_sphere = tracks.assign(sphere=truth.particle.to_numpy()).groupby("sphere").particle.nunique()
    per_track = tracks.assign(sphere=truth.particle.to_numpy()).groupby("particle").sphere.nunique()
    assert (per_sphere == 1).all() and (per_track == 1).all()
    assert tracks.particle.nunique() == truth.particle.nunique()


def test_a_search_range_of_three_diameters_still_links_correctly(dense_run):
    """Where trackpy's subnetworks grow without bound (every track has ~30 candidates), the global assignment links."""
    truth, diameter = _truth_in_px(dense_run)
    truth = truth[truth.frame < 20]
    tracks = _link_table(_noisy(truth, 0.05, seed=4), search_range=3.0 * diameter, memory=0)
    assert np.array_equal(tracks.particle.to_numpy(), truth.particle.to_numpy())


def test_memory_rejoins_gaps_from_dropped_detections(dense_run):
    truth, diameter = _truth_in_px(dense_run)
    rng = np.random.default_rng(5)
    kept = truth.drop(index=rng.choice(len(truth), len(truth) // 100, replace=False))
    tracks = _link_table(_noisy(kept, 0.05, seed=6), search_range=0.5 * diameter, memory=2)
    spheres = kept.particle.to_numpy()
    assert (tracks.assign(sphere=spheres).groupby("sphere").particle.nunique() == 1).mean() >= 0.99
    assert (tracks.assign(sphere=spheres).groupby("particle").sphere.nunique() == 1).all()


def test_link_figures_count_a_swap_a_break_and_a_rejoined_gap():
    frames = np.repeat(np.arange(4), 2)
    truth = pd.DataFrame(
        {"frame": frames, "particle": np.tile([0, 1], 4), "x": np.tile([100.0, 200.0], 4), "y": 100.0 + frames}
    )
    tracks = truth.copy()
    tracks["particle"] = [0, 1, 1, 0, 1, 0, 1, 0]  # a swap between frames 0 and 1, then steady
    figures = link_figures(tracks, truth, diameter_px=20.0, shape=(300, 300), memory=1)
    assert figures["true_links"] == 6 and figures["correct_links"] == pytest.approx(4 / 6)
    assert figures["wrong_links"] == 2 and figures["swaps"] == 1 and figures["broken_links"] == 2
    gapped = tracks.drop(index=[4])  # sphere 0 missed in frame 2
    figures = link_figures(gapped, truth, diameter_px=20.0, shape=(300, 300), memory=1)
    assert figures["gaps"] == 1 and figures["gaps_rejoined"] == 1.0


def test_hard_cases():
    tracker = Tracker(search_range=5.0, memory=1)
    assert tracker.link(0, np.zeros((0, 2))).tolist() == []  # an empty first frame
    assert tracker.link(1, np.array([[10.0, 10.0]])).tolist() == [0]  # a single particle
    assert tracker.link(2, np.zeros((0, 2))).tolist() == []  # everything vanishes for a frame ...
    assert tracker.link(3, np.array([[11.0, 10.0]])).tolist() == [0]  # ... and is re-joined
    assert tracker.link(4, np.array([[11.5, 10.0], [11.5, 10.0]])).tolist() in ([0, 1], [1, 0])  # same spot twice
    assert tracker.link(5, np.array([[40.0, 10.0]])).tolist() == [2]  # a jump beyond the search range: a new track
    assert tracker.link(20, np.array([[11.5, 10.0]])).tolist() == [3]  # long gone: a new track
    assert tracker.active == 1  # tracks older than memory + 1 frames are dropped
    with pytest.raises(ValueError, match="NaN"):
        tracker.link(21, np.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="increase"):
        tracker.link(20, np.zeros((0, 2)))
    with pytest.raises(ValueError, match="positive"):
        Tracker(search_range=-1.0)


def test_a_slow_camera_keeps_the_search_range_under_half_the_spacing():
    """Spots 10 px apart on a square lattice, each moving 2 px a frame, at 24 frames/s: the speed limit for
    vibrated spheres (420 D/s) would reach 192 px a frame; the range derived is half the spacing, 5 px, and every
    spot keeps its own track."""
    grid = np.array([(10.0 * i, 10.0 * j) for i in range(8) for j in range(8)])
    frames = [grid + np.array([2.0 * t, 0.0]) for t in range(4)]
    table = pd.DataFrame(
        {
            "frame": np.repeat(np.arange(4), len(grid)),
            "x": np.concatenate(frames)[:, 0],
            "y": np.concatenate(frames)[:, 1],
        }
    )
    tracks = link_detections(table, diameter_px=11.0, fps=24.0)
    assert tracks.attrs["search_range_px"] == pytest.approx(SPACING_SHARE * 10.0)
    ids = tracks.table.sort_values(["frame", "x", "y"]).particle.to_numpy().reshape(4, -1)
    assert len(np.unique(ids[0])) == len(grid) and np.all(ids == ids[0])


def test_a_camera_at_840_hz_keeps_the_speed_limit():
    """The same lattice at 840 Hz with D = 8 px: the speed limit, 0.5 D = 4 px a frame, is under half the spacing
    and is the range."""
    grid = np.array([(10.0 * i, 10.0 * j) for i in range(8) for j in range(8)])
    table = pd.DataFrame({"frame": np.zeros(len(grid), int), "x": grid[:, 0], "y": grid[:, 1]})
    assert link_detections(table, diameter_px=8.0, fps=840.0).attrs["search_range_px"] == pytest.approx(4.0)


def test_assignment_is_globally_optimal_not_greedy():
    # track 0 is nearest to detection 0, but taking it would leave track 1 unlinked
    predicted = np.array([[0.0, 0.0], [2.0, 0.0]])
    detected = np.array([[1.5, 0.0], [-1.0, 0.0]])
    assert assign(predicted, detected, search_range=1.8).tolist() == [1, 0]


def test_a_track_seen_in_the_last_frame_wins_over_a_stale_one():
    predicted = np.array([[0.0, 0.0], [4.0, 0.0]])  # track 0 seen in the last frame, track 1 three frames ago
    detected = np.array([[3.0, 0.0]])
    assert assign(predicted, detected, search_range=10.0, elapsed=np.array([1, 3])).tolist() == [0]
    assert assign(predicted[1:], detected, search_range=10.0, elapsed=np.array([3])).tolist() == [0]


def test_active_tracks_stay_bounded_over_a_long_movie():
    rng = np.random.default_rng(7)
    tracker = Tracker(search_range=2.0, memory=2)
    most = 0
    for frame in range(500):  # 50 new particles each frame, all gone the next: nothing ever links
        tracker.link(frame, rng.uniform(0, 1e4, (50, 2)) + np.array([1e5 * frame, 0.0]))
        most = max(most, tracker.active)
    assert tracker.started == 25_000 and most <= 50 * 4


def _run_with_detections(path: Path, table: pd.DataFrame) -> Path:
    write_stage(path, "truth", {"truth": table.assign(particle=0)}, attrs={"diameter_px": 20.0, "fps": 840.0})
    write_stage(path, "detections", {"detections": table})
    return path


def test_cli_links_a_run_file_and_a_csv_table_alike(tmp_path):
    rng = np.random.default_rng(8)
    start = rng.uniform(0, 1000, (60, 2))
    frames = [pd.DataFrame({"frame": f, "x": start[:, 0] + f, "y": start[:, 1]}) for f in range(30)]
    table = pd.concat(frames, ignore_index=True)
    run = _run_with_detections(tmp_path / "run.h5", table)
    assert main(["link", str(run), "--quiet"]) == 0
    tracks = open_run(run).table("tracks")
    assert list(tracks.columns) == ["frame", "particle", "x", "y", "length"]
    assert tracks.particle.nunique() == 60 and (tracks.length == 30).all()
    assert open_run(run).attrs["search_range_px"] == pytest.approx(420.0 * 20.0 / 840.0)
    table.to_csv(tmp_path / "detections.csv", index=False)
    assert main(["link", str(tmp_path / "detections.csv"), "-o", str(tmp_path / "csv.h5"), "--search-range", "5"]) == 0
    assert open_run(tmp_path / "csv.h5").table("tracks").equals(tracks)


def test_tracks_are_written_chunk_by_chunk(tmp_path, monkeypatch):
    import pipeline.link

    monkeypatch.setattr(pipeline.link, "ROWS_PER_CHUNK", 7)
    table = pd.DataFrame({"frame": np.repeat(np.arange(40), 3), "x": np.tile([0.0, 50.0, 100.0], 40), "y": 1.0})
    run = _run_with_detections(tmp_path / "run.h5", table)
    assert main(["link", str(run), "--quiet", "--search-range", "5"]) == 0
    tracks = open_run(run).table("tracks")
    assert tracks.particle.tolist() == [0, 1, 2] * 40 and (tracks.length == 40).all()


def _cli(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", "from pipeline.cli import entry; entry()", *args]
    return subprocess.run(command, capture_output=True, text=True)


def test_bad_input_exits_2_with_one_line(tmp_path):
    write_stage(tmp_path / "truth.h5", "truth", {"truth": pd.DataFrame({"frame": [0], "x": [1.0], "y": [1.0]})})
    pd.DataFrame({"frame": [0], "x": [1.0]}).to_csv(tmp_path / "no_y.csv", index=False)
    pd.DataFrame({"frame": [0, 1], "x": [1.0, np.nan], "y": [1.0, 1.0]}).to_csv(tmp_path / "nan.csv", index=False)
    table = pd.DataFrame({"frame": [0, 1], "x": [1.0, 2.0], "y": [1.0, 1.0]})
    run = _run_with_detections(tmp_path / "run.h5", table)
    before = run.read_bytes()
    cases = [
        ([str(tmp_path / "truth.h5")], "has no detections"),
        ([str(tmp_path / "no_y.csv"), "-o", str(tmp_path / "out.h5")], "has no column y"),
        ([str(tmp_path / "nan.csv"), "-o", str(tmp_path / "out.h5"), "--search-range", "5"], "frame 1: position 0"),
        ([str(tmp_path / "nan.csv"), "-o", str(tmp_path / "out.h5")], "needs D in px and the fps"),
        ([str(run), "--search-range", "-3"], "positive"),
        ([str(run), "--set", "memory=-1"], "memory"),
        ([str(tmp_path / "missing.csv"), "-o", str(tmp_path / "out.h5")], "no such file"),
    ]
    for args, problem in cases:
        result = _cli("link", *args)
        assert result.returncode == 2, (args, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and problem in lines[0] and "grainpipe link" in lines[0], (args, result.stderr)
    assert not (tmp_path / "out.h5").exists()
    assert run.read_bytes() == before
