"""φ-curves and phase points against exact answers: curves built with known breaks, crossings and levels."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from pipeline.curve import (
    MovieSeries,
    first_crossing,
    phase_points,
    phi_curve,
    point_estimates,
    psi6_breaks,
    slope_break,
)

LIQUIDUS, SOLIDUS = 0.652, 0.719
PHI = np.round(np.arange(0.60, 0.805, 0.01), 3)


def exact_psi6(phi: np.ndarray) -> np.ndarray:
    """ψ6 of the paper's shape: exponential below φ_l and between φ_l and φ_s (another rate), linear above."""
    below = np.exp(-1.5 + 9.0 * (phi - LIQUIDUS))
    between = np.exp(-1.5 + 16.0 * (phi - LIQUIDUS))
    at_solidus = math.exp(-1.5 + 16.0 * (SOLIDUS - LIQUIDUS))
    above = at_solidus + 1.5 * (phi - SOLIDUS)
    return np.where(phi < LIQUIDUS, below, np.where(phi < SOLIDUS, between, above))


def test_the_slope_breaks_of_psi6_are_found_where_the_fits_meet():
    liquidus, solidus = psi6_breaks(PHI, exact_psi6(PHI))
    assert liquidus == pytest.approx(LIQUIDUS, abs=1e-9) and solidus == pytest.approx(SOLIDUS, abs=1e-9)
    assert all(math.isnan(value) for value in psi6_breaks(PHI[:5], exact_psi6(PHI[:5])))


def test_a_slope_break_and_crossings_are_exact_on_straight_pieces():
    contact = np.where(PHI < LIQUIDUS, 2.0 + 20.0 * PHI, 2.0 + 20.0 * LIQUIDUS + 3.0 * (PHI - LIQUIDUS))
    assert slope_break(PHI, contact) == pytest.approx(LIQUIDUS, abs=1e-9)
    assert first_crossing(PHI, 0.2 - 2.0 * (PHI - 0.7), 0.15, falling=True) == pytest.approx(0.725)
    assert first_crossing(PHI, PHI - 0.6555, 0.0, falling=False) == pytest.approx(0.6555)
    assert math.isnan(first_crossing(PHI, np.ones_like(PHI), 0.5, falling=True))


def _movies(noise: float, frames: int = 200, seed: int = 1) -> list[MovieSeries]:
    """Movies whose per-frame series scatter about exact curves: A and B equal at φ_l, B gone and γ_m at 0.15 at
    φ_s; frames correlated over about five."""
    rng = np.random.default_rng(seed)
    movies = []
    for phi in PHI:
        frac_b = float(np.clip(0.4 * (SOLIDUS - phi) / (SOLIDUS - 0.60), 0.0, None)) + 0.005
        frac_a = frac_b + 3.0 * (phi - LIQUIDUS)
        smooth = np.convolve(rng.normal(size=frames + 4), np.ones(5) / np.sqrt(5), mode="valid")
        series = pd.DataFrame(
            {
                "frame": np.arange(frames),
                "n_particles": 120,
                "psi6": exact_psi6(np.array([phi]))[0] * (1 + noise * smooth),
                "frac_a": frac_a + noise * smooth,
                "frac_b": frac_b + noise * smooth,
                "frac_c": 1.0 - frac_a - frac_b,
                "g_contact": 5.0 + noise * smooth,
            }
        )
        means = series.mean()
        movie = pd.Series(
            {
                "phi": phi,
                "gamma_m": 0.15 - 2.0 * (phi - SOLIDUS),
                "gamma_m_err": 0.002 * noise / 0.01,
                "segments": 100.0,
                **{name: means[name] for name in ("psi6", "frac_a", "frac_b", "frac_c", "g_contact")},
                **{f"{name}_err": 0.01 for name in ("psi6", "frac_a", "frac_b", "frac_c", "g_contact")},
            }
        )
        movies.append(MovieSeries(float(phi), movie, series, 150.0, f"movie at {phi:g}"))
    return movies


def test_the_curve_has_one_row_per_movie_sorted_with_its_area_fraction_and_independent_frames():
    movies = _movies(noise=0.01)
    curve = phi_curve(movies[::-1])
    assert curve.phi.tolist() == sorted(PHI.tolist())
    assert curve.area_fraction.iloc[0] == pytest.approx(120 * math.pi / 4 / 150.0)
    # Frames correlated over five give about a fifth of the frames as independent ones.
    assert 15 < curve.psi6_n_eff.median() < 90


def test_phase_points_of_exact_curves_and_their_bootstrap_intervals():
    points = point_estimates(phi_curve(_movies(noise=0.0)))
    assert points["phi_l from the slope break of ln ψ6"] == pytest.approx(LIQUIDUS, abs=1e-6)
    assert points["phi_s from the slope break of ln ψ6"] == pytest.approx(SOLIDUS, abs=1e-6)
    assert points["phi_s where γ_m falls to 0.15"] == pytest.approx(SOLIDUS, abs=1e-9)
    assert points["phi_l where classes A and B are equal"] == pytest.approx(LIQUIDUS, abs=1e-9)
    # B falls linearly to 0.005 at φ_s: it crosses 0.01 between the movies at 0.71 (0.4 · 0.009 / 0.119 + 0.005)
    # and 0.72 (0.005), interpolated linearly between them.
    before, after = 0.4 * 0.009 / 0.119 + 0.005, 0.005
    assert points["phi_s where class B vanishes"] == pytest.approx(0.71 + 0.01 * (before - 0.01) / (before - after))
    table = phase_points(_movies(noise=0.01), replicates=60, seed=3)
    liquidus = table[table.point == "phi_l from the slope break of ln ψ6"].iloc[0]
    assert liquidus.low <= LIQUIDUS <= liquidus.high and liquidus.paper == 0.652 and liquidus.found > 0.9
    solidus = table[table.point == "phi_s where γ_m falls to 0.15"].iloc[0]
    assert solidus.low <= SOLIDUS <= solidus.high and solidus.high - solidus.low < 0.02


def test_the_strip_shows_the_most_dilute_fluid_the_middle_of_coexistence_and_the_densest_crystal():
    from pipeline.figures import _regime_movies

    curve = pd.DataFrame({"phi": [0.60, 0.68, 0.70, 0.76, 0.80]})
    points = pd.DataFrame(
        {"point": ["ψ6 break", "ψ6 break", "A = B"], "kind": ["phi_l", "phi_s", "phi_l"], "phi": [0.65, 0.72, 0.5]}
    )
    assert _regime_movies(curve, points) == [("fluid", 0), ("coexistence", 1), ("crystal", 4)]
    unfound = points.assign(phi=[math.nan, math.nan, 0.5])  # the paper's 0.652 and 0.719 instead
    assert _regime_movies(curve.iloc[[0, 2]], unfound) == [("fluid", 0), ("coexistence", 1)]


def test_curve_writes_the_table_and_phase_points_of_measured_runs(tmp_path, movie):
    import shutil
    import subprocess
    import sys

    import h5py

    from pipeline.cli import main

    runs = []
    for phi in (0.62, 0.70, 0.66):
        run = tmp_path / f"run_{phi}.h5"
        shutil.copyfile(movie[0], run)
        assert main(["metrics", str(run), "--source", "truth", "--phi", str(phi), "--quiet"]) == 0
        runs.append(str(run))
    results = tmp_path / "results"
    assert main(["curve", *runs, "-o", str(results), "--replicates", "20", "--quiet"]) == 0
    curve = pd.read_csv(results / "curve.csv")
    assert curve.phi.tolist() == [0.62, 0.66, 0.70] and curve.movie.tolist()[0] == runs[0]
    with h5py.File(results / "curve.h5", "r") as stored:
        assert sorted(stored) == ["curve", "phase_points"] and int(stored["curve"].attrs["rows"]) == 3
    assert len(pd.read_csv(results / "phase_points.csv")) == 6

    shutil.copyfile(runs[0], tmp_path / "again.h5")
    command = [sys.executable, "-c", "from pipeline.cli import entry; entry()", "curve", runs[0]]
    result = subprocess.run(
        [*command, str(tmp_path / "again.h5"), "-o", str(tmp_path / "r2")], capture_output=True, text=True
    )
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "more than one movie" in result.stderr
    assert not (tmp_path / "r2").exists()
