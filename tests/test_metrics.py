"""Structure measures against exact answers: lattices, Poisson points, invariances, the edge rule, bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.cli import main
from pipeline.config import build, read_toml
from pipeline.metrics import (
    MetricsConfig,
    Window,
    classify,
    contact_weights,
    henderson_contact,
    measure,
    pair_correlation,
    voronoi_cells,
)
from pipeline.store import open_run, write_stage
from tests.conftest import ROOT

CONFIG = build(MetricsConfig, read_toml(ROOT / "configs" / "metrics.toml"), source="metrics.toml")
HEXAGON = 6 * np.tan(np.pi / 6) / np.pi


def triangular(rows: int, cols: int, spacing: float = 1.0) -> np.ndarray:
    r, c = np.mgrid[0:rows, 0:cols]
    return spacing * np.column_stack([c.ravel() + 0.5 * (r.ravel() % 2), r.ravel() * np.sqrt(3) / 2])


def test_a_triangular_lattice_gives_hexagons_and_psi6_of_one():
    points = triangular(14, 14)
    cells = voronoi_cells(points, np.array([-0.5, -0.5, 14.0, 12.0]))
    kept = cells.kept
    assert kept.sum() > 80
    assert abs(abs(cells.psi6[kept].mean()) - 1.0) < 1e-12
    assert np.allclose(cells.zeta[kept], HEXAGON, rtol=0, atol=1e-12) and abs(HEXAGON - 1.10266) < 5e-6
    assert (classify(cells.zeta[kept], CONFIG.class_a_below, CONFIG.class_c_from) == 0).all()
    assert (cells.neighbours[kept] == 6).all()
    assert np.allclose(cells.bonds, 1.0)


def test_a_square_lattice_gives_squares_of_class_c():
    r, c = np.mgrid[0:10, 0:10]
    cells = voronoi_cells(np.column_stack([c.ravel(), r.ravel()]).astype(float), np.array([-0.5, -0.5, 9.5, 9.5]))
    kept = cells.kept
    assert kept.sum() == 64  # all but the outer ring, whose cells reach the edge
    assert np.allclose(cells.zeta[kept], 4 / np.pi, rtol=0, atol=1e-12)
    assert (classify(cells.zeta[kept], CONFIG.class_a_below, CONFIG.class_c_from) == 2).all()
    assert (cells.neighbours[kept] == 4).all()  # the zero-length ridges of four cocircular sites are no bonds


def test_poisson_points_give_g_of_one_with_the_edge_correction_only():
    rng = np.random.default_rng(0)
    window = np.array([0.0, 0.0, 20.0, 15.0])
    corrected, plain = [], []
    for _ in range(300):
        points = rng.uniform(0, 1, (300, 2)) * window[2:]
        edges, g = pair_correlation(points, window, 5.0, 0.25)
        corrected.append(g)
        plain.append(pair_correlation(points, window, 5.0, 0.25, corrected=False)[1])
    centres = 0.5 * (edges[1:] + edges[:-1])
    use = centres >= 1.0
    corrected, plain = np.array(corrected)[:, use], np.array(plain)[:, use]
    mean, error = corrected.mean(axis=0), corrected.std(axis=0, ddof=1) / np.sqrt(len(corrected))
    assert np.all(np.abs(mean - 1.0) < 4 * error + 1e-3)
    assert plain.mean(axis=0)[-1] < 0.75  # without the correction, pairs near the edge are missed: g falls with r


def test_the_contact_fit_extrapolates_a_straight_line_exactly():
    edges = np.arange(0, 2.0001, 0.02)
    centres = 0.5 * (edges[1:] + edges[:-1])
    g = 5.0 - 12.0 * (centres - 1.0)
    assert contact_weights(edges, 0.1) @ g == pytest.approx(5.0, abs=1e-12)
    assert henderson_contact(0.5) == pytest.approx(12.5 / 4)


def test_kept_cells_are_exactly_those_no_outside_sphere_can_change():
    """The empty-circle rule: every kept cell equals its cell in the tessellation of all points, inside and out."""
    rng = np.random.default_rng(1)
    everywhere = rng.uniform(-5, 25, (2000, 2))
    window = np.array([0.0, 0.0, 20.0, 20.0])
    seen = (everywhere >= 0).all(axis=1) & (everywhere <= 20).all(axis=1)
    inside = voronoi_cells(everywhere[seen], window)
    whole = voronoi_cells(everywhere, np.array([-5.0, -5.0, 25.0, 25.0]))
    kept = inside.kept
    assert kept.sum() > 200
    assert np.allclose(inside.zeta[kept], whole.zeta[seen][kept], rtol=1e-12)
    assert np.array_equal(inside.neighbours[kept], whole.neighbours[seen][kept])
    # the common "all vertices inside the window" rule would keep cells that the outside points change
    from scipy.spatial import Voronoi

    diagram = Voronoi(everywhere[seen])
    naive = np.zeros(seen.sum(), bool)
    for site, region in enumerate(diagram.point_region):
        vertices = diagram.regions[region]
        if vertices and -1 not in vertices:
            corners = diagram.vertices[vertices]
            naive[site] = ((corners >= 0) & (corners <= 20)).all()
    changed = naive & ~np.isclose(
        np.nan_to_num(voronoi_cells(everywhere[seen], np.array([-1e9, -1e9, 1e9, 1e9])).zeta), whole.zeta[seen]
    )
    assert changed.any() and not (kept & changed).any()


def test_degenerate_frames_are_masked_not_crashed():
    window = np.array([0.0, 0.0, 10.0, 10.0])
    assert voronoi_cells(np.zeros((0, 2)), window).masked == "no points"
    assert voronoi_cells(np.array([[1.0, 1.0], [2.0, 2.0]]), window).masked == "fewer than 3 distinct points"
    line = np.column_stack([np.arange(8.0), np.arange(8.0)])
    assert voronoi_cells(line, window).masked == "all points on one line"
    doubled = np.concatenate([triangular(8, 8), triangular(8, 8)[:5]])
    cells = voronoi_cells(doubled, np.array([-0.5, -0.5, 8.0, 7.0]))
    assert cells.duplicates == 5 and not cells.kept[64:].any() and cells.kept[:64].sum() > 20
    assert np.allclose(cells.zeta[cells.kept], HEXAGON)


def _frames(points: np.ndarray, frames: int, rng: np.random.Generator, amplitude: float) -> pd.DataFrame:
    rows = []
    for frame in range(frames):
        moved = points + rng.normal(0, amplitude, points.shape)
        rows.append(
            pd.DataFrame({"frame": frame, "particle": np.arange(len(points)), "x": moved[:, 0], "y": moved[:, 1]})
        )
    return pd.concat(rows, ignore_index=True)


@settings(max_examples=15, deadline=None)
@given(
    offset=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
    seed=st.integers(0, 2**16),
)
def test_results_do_not_depend_on_where_the_window_lies(offset, seed):
    rng = np.random.default_rng(seed)
    diameter = 20.0
    table = _frames(triangular(12, 12, spacing=22.0) + 30.0, 3, rng, 1.5)
    window = Window.of_frame(300, 250)
    moved = table.assign(x=table.x + offset[0], y=table.y + offset[1])
    shifted = Window(window.x0 + offset[0], window.y0 + offset[1], window.x1 + offset[0], window.y1 + offset[1])
    a = measure(table, diameter, window, CONFIG).movie_metrics
    b = measure(moved, diameter, shifted, CONFIG).movie_metrics
    pd.testing.assert_frame_equal(a, b, rtol=1e-8)


@settings(max_examples=15, deadline=None)
@given(angle=st.floats(0, 2 * np.pi), seed=st.integers(0, 2**16))
def test_local_measures_are_unchanged_by_a_rotation(angle, seed):
    rng = np.random.default_rng(seed)
    points = triangular(16, 16) + rng.normal(0, 0.08, (256, 2))
    centred = points - points.mean(axis=0)
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    big = np.array([-1e12, -1e12, 1e12, 1e12])  # so far away that no cell reaches it, whatever the angle
    before = voronoi_cells(centred, big)
    after = voronoi_cells(centred @ turn.T, big)
    assert np.array_equal(before.kept, after.kept)
    kept = before.kept
    assert np.allclose(before.zeta[kept], after.zeta[kept], rtol=1e-10)
    assert np.allclose(np.abs(before.psi6[kept]), np.abs(after.psi6[kept]), atol=1e-10)
    assert abs(abs(before.psi6[kept].mean()) - abs(after.psi6[kept].mean())) < 1e-10


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_float32_input_gives_the_shape_factors_of_float64(seed):
    rng = np.random.default_rng(seed)
    points = (triangular(12, 12) + rng.normal(0, 0.1, (144, 2))) * 40.0 + 100.0
    window = np.array([80.0, 80.0, 560.0, 480.0])
    single = points.astype(np.float32)
    a = voronoi_cells(single.astype(np.float64) / 40.0, window / 40.0)
    b = voronoi_cells(single / np.float32(40.0), (window / 40.0).astype(np.float32))
    assert np.array_equal(a.kept, b.kept)
    assert np.max(np.abs(a.zeta[a.kept] - b.zeta[b.kept])) < 1e-6


def test_lindemann_ratio_of_a_lattice_shaken_in_phase_is_amplitude_over_spacing():
    """Every sphere follows the same circle of radius A about its lattice site: <(r − <r>)²> = A², L = a exactly,
    and the cage-relative parameter is 0 (neighbours move together)."""
    spacing, amplitude, diameter = 24.0, 1.2, 20.0
    sites = triangular(12, 12, spacing) + 40.0
    rows = []
    for frame in range(120):
        phase = 2 * np.pi * frame / 40
        moved = sites + amplitude * np.array([np.cos(phase), np.sin(phase)])
        rows.append(
            pd.DataFrame({"frame": frame, "particle": np.arange(len(sites)), "x": moved[:, 0], "y": moved[:, 1]})
        )
    table = pd.concat(rows, ignore_index=True)
    result = measure(table, diameter, Window.of_frame(340, 300), CONFIG).movie_metrics.iloc[0]
    assert result.gamma_m == pytest.approx(amplitude / spacing, rel=1e-9)
    assert result.bond_length == pytest.approx(spacing / diameter, rel=1e-9)
    assert result.gamma_cage == pytest.approx(0.0, abs=1e-20)
    assert result.psi6 == pytest.approx(1.0, abs=1e-12) and result.frac_a == 1.0


def _segment_lindemann(table: pd.DataFrame, bond_length: float, min_frames: int, max_gap: int) -> float:
    """γ_m computed directly: each particle's rows cut at gaps beyond ``max_gap`` frames, each long enough segment's
    mean square about its own mean, weighted by its rows."""
    weighted, rows = 0.0, 0
    for _, part in table.sort_values(["particle", "frame"]).groupby("particle"):
        cuts = np.flatnonzero(np.diff(part.frame.to_numpy()) > max_gap) + 1
        for segment in np.split(part[["x", "y"]].to_numpy(), cuts):
            if len(segment) >= min_frames:
                weighted += ((segment - segment.mean(axis=0)) ** 2).sum()
                rows += len(segment)
    return float(np.sqrt(weighted / rows) / bond_length)


def test_lindemann_ratio_streamed_is_that_of_each_segment_computed_whole():
    """Tracks with gaps shorter and longer than max_gap, particles that leave and come back and ids far from 0, in a
    movie long enough for the stale segments to be released as it streams: the running sums give the direct γ_m."""
    rng = np.random.default_rng(11)
    sites = triangular(10, 10, 24.0) + 40.0
    parts = []
    for frame in range(700):
        present = rng.random(len(sites)) > 0.04
        present[:5] = (frame // 90) % 2 == 0  # five spheres gone for 90 frames at a time: new segments
        moved = sites + rng.normal(0.0, 0.8, sites.shape) + 0.002 * frame
        ids = 10**9 + 7 * np.arange(len(sites))
        parts.append(pd.DataFrame({"frame": frame, "particle": ids, "x": moved[:, 0], "y": moved[:, 1]})[present])
    table = pd.concat(parts, ignore_index=True)
    result = measure(table, 20.0, Window.of_frame(300, 270), CONFIG).movie_metrics.iloc[0]
    margin = CONFIG.edge_margin_diameters
    x, y = table.x / 20.0 + 0.5 / 20.0 - margin, table.y / 20.0 + 0.5 / 20.0 - margin
    width, height = 300 / 20.0 - 2 * margin, 270 / 20.0 - 2 * margin
    seen = table.assign(x=x, y=y)[(x >= 0) & (x <= width) & (y >= 0) & (y <= height)]
    expected = _segment_lindemann(seen, result.bond_length, CONFIG.min_track_frames, CONFIG.max_gap_frames)
    assert result.gamma_m == pytest.approx(expected, rel=1e-10)
    assert result.segments > len(sites)


def test_metrics_of_a_run_file_stream_with_the_answer_of_the_table_in_memory(tmp_path):
    """``grainpipe metrics`` reads the tracks frame by frame and writes the per-cell table in chunks; its tables are
    those :func:`measure` gives for the whole table at once."""
    table = _frames(triangular(12, 12, spacing=22.0) + 30.0, 60, np.random.default_rng(5), 1.5)
    run = tmp_path / "run.h5"
    write_stage(run, "truth", {"truth": table}, attrs={"diameter_px": 20.0, "sensor_px": [300, 250], "phi": 0.7})
    write_stage(run, "tracks", {"tracks": table})
    from pipeline.chain import measure_into

    frames = open_run(run).frames("tracks", ["particle", "x", "y"])
    measure_into(run, frames, 20.0, (300, 250), CONFIG, phi=0.7, rows_per_chunk=500)
    whole = measure(table, 20.0, (300, 250), CONFIG, phi=0.7)
    stored = open_run(run)
    for name, expected in whole.tables().items():
        pd.testing.assert_frame_equal(stored.table(name), expected, check_exact=True)


def _cli(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", "from pipeline.cli import entry; entry()", *args]
    return subprocess.run(command, capture_output=True, text=True)


def test_cli_measures_a_run_file_and_a_table_alike(tmp_path):
    table = _frames(triangular(12, 12, spacing=22.0) + 30.0, 20, np.random.default_rng(2), 1.0)
    run = tmp_path / "run.h5"
    write_stage(run, "truth", {"truth": table}, attrs={"diameter_px": 20.0, "sensor_px": [300, 250], "phi": 0.7})
    write_stage(run, "tracks", {"tracks": table})
    assert main(["metrics", str(run), "--quiet"]) == 0
    stored = open_run(run)
    for name in ("frame_metrics", "movie_metrics", "gofr", "zeta_hist", "cells"):
        assert stored.has_table(name)
    movie = stored.table("movie_metrics")
    assert list(movie.columns[:13]) == [
        "phi", "psi6", "psi6_err", "gamma_m", "gamma_m_err", "g_contact", "g_contact_err",
        "frac_a", "frac_a_err", "frac_b", "frac_b_err", "frac_c", "frac_c_err",
    ]  # fmt: skip
    assert movie.phi[0] == 0.7 and stored.attrs["metrics_source"] == "tracks"
    assert len(stored.table("frame_metrics")) == 20
    table.to_parquet(tmp_path / "tracks.parquet")
    args = ["metrics", str(tmp_path / "tracks.parquet"), "-o", str(tmp_path / "out.h5"), "--quiet"]
    assert main([*args, "--diameter-px", "20", "--window-px", "300", "250", "--phi", "0.7"]) == 0
    pd.testing.assert_frame_equal(open_run(tmp_path / "out.h5").table("movie_metrics"), movie)


def test_bad_input_exits_2_with_one_line(tmp_path):
    table = _frames(triangular(6, 6, spacing=22.0) + 30.0, 2, np.random.default_rng(3), 1.0)
    run = tmp_path / "run.h5"
    write_stage(run, "truth", {"truth": table}, attrs={"diameter_px": 20.0, "sensor_px": [300, 250]})
    before = run.read_bytes()
    table.drop(columns="particle").to_csv(tmp_path / "no_particle.csv", index=False)
    table.to_csv(tmp_path / "tracks.csv", index=False)
    cases = [
        ([str(run)], "has no tracks"),
        (
            [
                str(tmp_path / "no_particle.csv"),
                "-o",
                str(tmp_path / "o.h5"),
                "--diameter-px",
                "20",
                "--window-px",
                "300",
                "250",
            ],
            "has no column particle",
        ),
        (
            [
                str(tmp_path / "tracks.csv"),
                "-o",
                str(tmp_path / "o.h5"),
                "--diameter-px",
                "20",
                "--window-px",
                "50",
                "300",
            ],
            "smaller than 3 D",
        ),
        ([str(tmp_path / "tracks.csv"), "-o", str(tmp_path / "o.h5"), "--window-px", "300", "300"], "diameter"),
        ([str(run), "--source", "truth", "--set", "class_a_below=0.5"], "class_a_below"),
    ]
    for args, problem in cases:
        result = _cli("metrics", *args)
        assert result.returncode == 2, (args, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and problem in lines[0] and "grainpipe metrics" in lines[0], (args, result.stderr)
    assert run.read_bytes() == before and not (tmp_path / "o.h5").exists()
