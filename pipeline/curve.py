"""φ-curves: the measures of a set of movies against their filling fraction, and the phase points read off them.

:func:`phi_curve` makes one row per movie (sorted by φ): φ as the paper defines it (N (D/2R)² of the cell, from the
scene or given per movie), the area fraction measured in the analysed window beside it (the wall thins the layer near
its edge, so the two differ), and γ_m, g(D), ψ6 and the class fractions, each with its standard error and the
effective number of independent frames behind it (consecutive 840 Hz frames are correlated:
n_eff = var / σ_mean², with σ_mean from the integrated autocorrelation time, :func:`pipeline.metrics.correlated_error`).

:func:`phase_points` reads the transition off the curve as the paper does (Reis, Ingale & Shattuck, PRL 96, 258001
(2006)): φ_l and φ_s from the slope breaks of ln ψ6(φ) (fits I and II exponential, III linear in ψ6, both
breakpoints fitted), φ_l from the slope break of g(D), where the class A and B fractions cross, φ_s where class B
vanishes and where γ_m falls to 0.15. Each comes with a 95 % confidence interval from a bootstrap over movies and over
time blocks within each movie — this project's method; the paper gives no intervals.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.config import parse_toml
from pipeline.errors import InputError
from pipeline.metrics import correlated_error
from pipeline.store import RunFile, open_run, write_table_file, write_tables

CURVE_MEASURES = ("psi6", "frac_a", "frac_b", "frac_c", "g_contact")
"""The per-frame measures whose means, errors and effective frame counts the curve carries (γ_m comes from tracks)."""
LINDEMANN_SOLID = 0.15
"""The Lindemann ratio of the solid (the paper's γ_m ≈ 0.15 above φ_s)."""
CLASS_B_GONE = 0.01
"""Class B is taken to have vanished where its fraction falls below this."""
PAPER_POINTS = {"phi_l": 0.652, "phi_s": 0.719}
"""The paper's liquidus and solidus."""
BOOTSTRAP_REPLICATES = 400


@dataclass(frozen=True)
class MovieSeries:
    """One movie's contribution to a curve: its φ, its per-movie measures (a ``movie_metrics`` row), its per-frame
    series (``frame_metrics``), and the analysed window's area in D² (for the area fraction)."""

    phi: float
    movie: pd.Series
    frames: pd.DataFrame
    window_area: float
    name: str


def curve_row(series: MovieSeries) -> dict[str, float]:
    """One movie's row of the φ-curve (module docstring)."""
    movie, frames = series.movie, series.frames
    row = {"phi": series.phi, "area_fraction": float(frames.n_particles.mean() * math.pi / 4 / series.window_area)}
    row.update(
        gamma_m=float(movie.gamma_m), gamma_m_err=float(movie.gamma_m_err), gamma_m_segments=float(movie.segments)
    )
    for name in CURVE_MEASURES:
        values = frames[name].to_numpy(dtype=float)
        values = values[np.isfinite(values)]
        error = correlated_error(values)
        row[name] = float(movie[name])
        row[f"{name}_err"] = float(movie[f"{name}_err"])
        row[f"{name}_n_eff"] = (
            float(np.var(values, ddof=1) / error**2) if len(values) > 1 and error > 0 else float(len(values))
        )
    row["frames"] = float(len(frames))
    return row


def phi_curve(movies: Sequence[MovieSeries]) -> pd.DataFrame:
    """The φ-curve: one row per movie (:func:`curve_row`), sorted by φ, with the movie's name."""
    rows = [{**curve_row(series), "movie": series.name} for series in movies]
    return pd.DataFrame(rows).sort_values("phi", kind="stable", ignore_index=True)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares (intercept, slope) of y on x; NaN where every x is the same (a bootstrap may draw one movie
    twice), or for fewer than two points."""
    if len(x) < 2:
        return math.nan, math.nan
    centre = x.mean()
    spread = float(np.sum((x - centre) ** 2))
    if not spread > 0:
        return math.nan, math.nan
    slope = float(np.sum((x - centre) * (y - y.mean()))) / spread
    return float(y.mean() - slope * centre), slope


def _psi6_split(phi: np.ndarray, psi6: np.ndarray):
    """The best split of the sorted points into fits I, II (ln ψ6 linear in φ) and III (ψ6 linear): the points,
    the split indices and the three lines, or None for fewer than six points (:func:`psi6_breaks`)."""
    order = np.argsort(phi, kind="stable")
    x, y = phi[order], psi6[order]
    keep = np.isfinite(x) & np.isfinite(y) & (y > 0)
    x, y = x[keep], y[keep]
    count = len(x)
    if count < 6:
        return None
    logs = np.log(y)
    best = (math.inf, 0, 0)
    for i in range(2, count - 3):
        for j in range(i + 2, count - 1):
            first, second, third = _line(x[:i], logs[:i]), _line(x[i:j], logs[i:j]), _line(x[j:], y[j:])
            predicted = np.concatenate(
                [first[0] + first[1] * x[:i], second[0] + second[1] * x[i:j], third[0] + third[1] * x[j:]]
            )
            solid = predicted[j:]
            if not np.all(solid > 0):
                continue
            residual = np.sum((logs[:j] - predicted[:j]) ** 2) + np.sum((logs[j:] - np.log(solid)) ** 2)
            if residual < best[0]:
                best = (residual, i, j)
    _, i, j = best
    if i == 0:
        return None
    return x, i, j, (_line(x[:i], logs[:i]), _line(x[i:j], logs[i:j]), _line(x[j:], y[j:]))


def psi6_breaks(phi: np.ndarray, psi6: np.ndarray) -> tuple[float, float]:
    """φ_l and φ_s from the slope breaks of ψ6(φ): ln ψ6 linear in φ below φ_l (fit I) and between φ_l and φ_s
    (fit II), ψ6 linear above φ_s (fit III). Both breakpoints are fitted: every split of the sorted points into
    three runs of at least two is fitted, the one with the least squared residual of ln ψ6 kept, and each break is
    where its two fits meet between the runs (or the runs' midpoint where they do not). NaN for fewer than six
    points."""
    split = _psi6_split(phi, psi6)
    if split is None:
        return math.nan, math.nan
    x, i, j, (first, second, third) = split
    liquidus = _meeting(lambda p: first[0] + first[1] * p - second[0] - second[1] * p, x[i - 1], x[i])
    solidus = _meeting(lambda p: math.exp(second[0] + second[1] * p) - third[0] - third[1] * p, x[j - 1], x[j])
    return liquidus, solidus


def psi6_fits(phi: np.ndarray, psi6: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The fits I–III of :func:`psi6_breaks` as curves (φ, ψ6) over their runs, by name; empty for fewer than six
    points."""
    split = _psi6_split(phi, psi6)
    if split is None:
        return {}
    x, i, j, (first, second, third) = split
    fits = {}
    for label, (low, high), (a, b), exponential in (
        ("fit I: exp", (0, i), first, True),
        ("fit II: exp", (i - 1, j), second, True),
        ("fit III: linear", (j - 1, len(x)), third, False),
    ):
        grid = np.linspace(x[low], x[high - 1], 50)
        fits[label] = (grid, np.exp(a + b * grid) if exponential else a + b * grid)
    return fits


def _meeting(difference: Callable[[float], float], low: float, high: float) -> float:
    """Where ``difference`` changes sign in [low, high] (bisection), or the midpoint where it does not."""
    a, b = difference(low), difference(high)
    if not (np.isfinite(a) and np.isfinite(b)) or a * b > 0:
        return 0.5 * (low + high)
    for _ in range(60):
        middle = 0.5 * (low + high)
        value = difference(middle)
        if (value > 0) == (a > 0):
            low, a = middle, value
        else:
            high = middle
    return 0.5 * (low + high)


def slope_break(phi: np.ndarray, values: np.ndarray) -> float:
    """The break of a curve made of two straight lines (g(D) against φ): every split into two runs of at least
    two points is fitted, the one with the least squared residual kept, and the break is where its lines meet
    between the runs. NaN for fewer than four points."""
    order = np.argsort(phi, kind="stable")
    x, y = phi[order], values[order]
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) < 4:
        return math.nan
    best = (math.inf, 0)
    for i in range(2, len(x) - 1):
        first, second = _line(x[:i], y[:i]), _line(x[i:], y[i:])
        residual = np.sum((y[:i] - first[0] - first[1] * x[:i]) ** 2) + np.sum(
            (y[i:] - second[0] - second[1] * x[i:]) ** 2
        )
        if residual < best[0]:
            best = (residual, i)
    i = best[1]
    first, second = _line(x[:i], y[:i]), _line(x[i:], y[i:])
    return _meeting(lambda p: first[0] + first[1] * p - second[0] - second[1] * p, x[i - 1], x[i])


def first_crossing(phi: np.ndarray, values: np.ndarray, level: float, falling: bool) -> float:
    """The least φ where ``values`` (sorted by φ) first cross ``level`` downward (``falling``) or upward, linearly
    interpolated between the two movies around it; NaN where they never do."""
    order = np.argsort(phi, kind="stable")
    x, y = phi[order], values[order]
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep] - level
    if falling:
        y = -y
    for k in range(1, len(x)):
        if y[k - 1] < 0 <= y[k]:
            return float(x[k - 1] + (x[k] - x[k - 1]) * (-y[k - 1]) / (y[k] - y[k - 1]))
    return math.nan


def point_estimates(curve: pd.DataFrame) -> dict[str, float]:
    """Every phase point of one curve (module docstring), by name."""
    phi = curve.phi.to_numpy(float)
    liquidus, solidus = psi6_breaks(phi, curve.psi6.to_numpy(float))
    return {
        "phi_l from the slope break of ln ψ6": liquidus,
        "phi_s from the slope break of ln ψ6": solidus,
        "phi_l from the slope break of g(D)": slope_break(phi, curve.g_contact.to_numpy(float)),
        "phi_l where classes A and B are equal": first_crossing(
            phi, (curve.frac_a - curve.frac_b).to_numpy(float), 0.0, falling=False
        ),
        "phi_s where class B vanishes": first_crossing(phi, curve.frac_b.to_numpy(float), CLASS_B_GONE, True),
        f"phi_s where γ_m falls to {LINDEMANN_SOLID}": first_crossing(
            phi, curve.gamma_m.to_numpy(float), LINDEMANN_SOLID, True
        ),
    }


def _resampled(series: MovieSeries, rng: np.random.Generator) -> dict[str, float]:
    """A bootstrap replicate of one movie's measures: its frames resampled in blocks as long as their correlation
    (the frames per independent one, from the effective count), γ_m drawn from its standard error."""
    row = curve_row(series)
    frames = series.frames
    count = len(frames)
    n_eff = max(1.0, min(row[f"{name}_n_eff"] for name in CURVE_MEASURES))
    block = max(1, min(count, math.ceil(count / n_eff)))
    starts = rng.integers(0, count - block + 1, size=math.ceil(count / block))
    index = (starts[:, None] + np.arange(block)[None, :]).ravel()[:count]
    sample = frames.iloc[index]
    replicate = {
        "phi": series.phi,
        "gamma_m": row["gamma_m"] + rng.normal() * (row["gamma_m_err"] if math.isfinite(row["gamma_m_err"]) else 0.0),
    }
    for name in ("psi6", "frac_a", "frac_b", "frac_c"):
        replicate[name] = float(np.nanmean(sample[name]))
    # g(D) of a mean g(r) is the mean of the frames' g(D) (the contact fit is linear in g).
    replicate["g_contact"] = float(np.nanmean(sample.g_contact))
    return replicate


def phase_points(movies: Sequence[MovieSeries], replicates: int = BOOTSTRAP_REPLICATES, seed: int = 0) -> pd.DataFrame:
    """The phase points of a set of movies with 95 % bootstrap intervals (module docstring), beside the paper's.

    Each replicate draws the movies with replacement and each drawn movie's frames in blocks (:func:`_resampled`),
    and reads every point off the replicate's curve; the interval holds the middle 95 % of the replicates where the
    point exists, and ``found`` says in what share of them it does.

    Returns
    -------
    pandas.DataFrame
        One row per point: ``point, kind (phi_l or phi_s), phi, low, high, found, paper``.
    """
    curve = phi_curve(movies)
    estimates = point_estimates(curve)
    rng = np.random.default_rng(seed)
    draws: dict[str, list[float]] = {name: [] for name in estimates}
    for _ in range(replicates):
        chosen = rng.integers(0, len(movies), size=len(movies))
        replicate = pd.DataFrame([_resampled(movies[k], rng) for k in chosen])
        for name, value in point_estimates(replicate).items():
            draws[name].append(value)
    rows = []
    for name, value in estimates.items():
        values = np.asarray(draws[name], dtype=float)
        finite = values[np.isfinite(values)]
        low, high = np.percentile(finite, [2.5, 97.5]) if len(finite) else (math.nan, math.nan)
        kind = name.split(" ", 1)[0]
        rows.append(
            {
                "point": name,
                "kind": kind,
                "phi": value,
                "low": float(low),
                "high": float(high),
                "found": len(finite) / max(len(values), 1),
                "paper": PAPER_POINTS[kind],
            }
        )
    return pd.DataFrame(rows)


def movie_series(run: RunFile) -> MovieSeries:
    """A measured run file's contribution to a curve; its φ is the one its metrics record (the scene's, or
    ``--phi``).

    Raises
    ------
    InputError
        If the run has no measures or no φ, or its detections are marked unusable
        (:mod:`pipeline.detect.quality`).
    """
    if run.attrs.get("quality_usable") is not None and not bool(run.attrs["quality_usable"]):
        problems = run.attrs.get("quality_problems", "")
        raise InputError(run.path, f"is marked unusable by detection ({problems}); leave it out of the curve")
    if not run.has_table("movie_metrics") or not run.has_table("frame_metrics"):
        raise InputError(run.path, "has no measures (run grainpipe metrics, or grainpipe run, first)")
    movie = run.table("movie_metrics").iloc[0]
    phi = float(movie.phi)
    if not math.isfinite(phi):
        raise InputError(run.path, "has no φ (give it with grainpipe metrics --phi or grainpipe run --phi)")
    margin = float(
        parse_toml(run.config("metrics") or "edge_margin_diameters = 0.5", run.path)["edge_margin_diameters"]
    )
    width, height = (float(value) for value in run.attrs["frame_px"])
    diameter = float(run.attrs["diameter_px"])
    area = (width / diameter - 2 * margin) * (height / diameter - 2 * margin)
    return MovieSeries(phi, movie, run.table("frame_metrics"), area, str(run.path))


def write_curve(
    runs: Sequence[str | os.PathLike[str]], folder: Path, replicates: int = BOOTSTRAP_REPLICATES, seed: int = 0
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The φ-curve and phase points of measured run files, written to ``folder`` as ``curve.csv``,
    ``phase_points.csv`` and both in ``curve.h5`` (each file atomically), and the paper's figures in
    ``folder/figures`` (:mod:`pipeline.figures`); returns both tables.

    Raises
    ------
    InputError
        If a run has no measures or no φ, two runs give the same φ, or the folder cannot be written.
    """
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, "is a file; give a folder for the results")
    movies = [movie_series(open_run(path)) for path in runs]
    phis = [movie.phi for movie in movies]
    twice = sorted({phi for phi in phis if phis.count(phi) > 1})
    if twice:
        raise InputError(runs[phis.index(twice[0])], f"φ = {twice[0]:g} is given by more than one movie")
    curve, points = phi_curve(movies), phase_points(movies, replicates, seed)
    folder.mkdir(parents=True, exist_ok=True)
    write_table_file(curve, folder / "curve.csv")
    write_table_file(points, folder / "phase_points.csv")
    tables = {"curve": curve.drop(columns="movie"), "phase_points": points.drop(columns=["point", "kind"])}
    write_tables(folder / "curve.h5", tables, {"movies": list(curve.movie), "points": list(points.point)})
    from pipeline.figures import draw_figures  # matplotlib is imported only where figures are drawn

    by_name = {str(path): open_run(path) for path in runs}
    draw_figures(curve, points, [by_name[name] for name in curve.movie], folder / "figures")
    return curve, points
