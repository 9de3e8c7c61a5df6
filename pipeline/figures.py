"""The paper's figures from a φ-curve and its movies' run files (matplotlib, PNG and PDF).

One figure per panel of Reis, Ingale & Shattuck, PRL 96, 258001 (2006): γ_m against φ with the solid's 0.15; g(r)
for several φ; g(D) against φ with Henderson's contact value and the contact values of equilibrium hard disks
(``configs/reference/hard_disks.csv``); ψ6 on a log axis with fits I–III and the phase points; the map of P(ζ, φ)
with the class boundaries, and P(ζ) at several φ; the class fractions against φ; and a strip of one frame per regime
(fluid, coexistence, crystal, as the ψ6 breaks divide them) with the detected centres drawn on it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.config import defaults_folder
from pipeline.curve import LINDEMANN_SOLID, PAPER_POINTS, psi6_fits
from pipeline.metrics import henderson_contact
from pipeline.store import RunFile

FIGURE_SIZE = (5.0, 3.6)
"""Inches: readable labels at a column's width."""
CLASS_A_BELOW, CLASS_C_FROM = 1.159, 1.25


def _axes(xlabel: str, ylabel: str):
    import matplotlib

    matplotlib.use("Agg")  # files only: no screen is needed
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=FIGURE_SIZE, constrained_layout=True)
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    return figure, axes


def _save(figure, folder: Path, name: str) -> list[Path]:
    import matplotlib.pyplot as plt

    paths = [folder / f"{name}.png", folder / f"{name}.pdf"]
    for path in paths:
        figure.savefig(path, dpi=150)
    plt.close(figure)
    return paths


def _paper_lines(axes) -> None:
    for kind, value in PAPER_POINTS.items():
        axes.axvline(value, color="0.6", lw=0.8, ls=":", label=f"paper's {kind.replace('phi_', 'φ_')} = {value}")


def _chosen(runs: list[RunFile], count: int = 5) -> list[RunFile]:
    """Up to ``count`` movies spread evenly over φ."""
    if len(runs) <= count:
        return runs
    return [runs[round(k)] for k in np.linspace(0, len(runs) - 1, count)]


def draw_figures(curve: pd.DataFrame, points: pd.DataFrame, runs: list[RunFile], folder: Path) -> list[Path]:
    """Every figure of the module docstring into ``folder``; returns the files written. ``runs`` are the movies'
    run files in the order of the curve's rows."""
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    phi = curve.phi.to_numpy(float)
    written: list[Path] = []

    figure, axes = _axes("filling fraction φ", "Lindemann ratio γ_m")
    axes.errorbar(phi, curve.gamma_m, curve.gamma_m_err, fmt="o", ms=4, label="this sweep")
    axes.axhline(LINDEMANN_SOLID, color="C3", lw=1, label=f"γ_m = {LINDEMANN_SOLID}")
    _paper_lines(axes)
    axes.legend(fontsize=7)
    written += _save(figure, folder, "lindemann")

    figure, axes = _axes("r / D", "g(r)")
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(_chosen(runs))))
    for run, colour in zip(_chosen(runs), colours, strict=True):
        gofr = run.table("gofr")
        axes.plot(gofr.r, gofr.g, lw=1, color=colour, label=f"φ = {run.table('movie_metrics').phi.iloc[0]:.2f}")
    for r in (1.0, math.sqrt(3), 2.0):
        axes.axvline(r, color="0.7", lw=0.6, ls=":")
    axes.legend(fontsize=7)
    written += _save(figure, folder, "gofr")

    figure, axes = _axes("filling fraction φ", "contact value g(D)")
    axes.errorbar(phi, curve.g_contact, curve.g_contact_err, fmt="o", ms=4, label="this sweep")
    grid = np.linspace(min(phi.min(), 0.2), max(phi.max(), 0.8), 200)
    axes.plot(grid, [henderson_contact(value) for value in grid], "k-", lw=1, label="Henderson (16 − 7φ)/(16(1 − φ)²)")
    disks = pd.read_csv(defaults_folder() / "reference" / "hard_disks.csv", comment="#")
    for source, rows in disks.groupby("source"):
        axes.plot(rows.phi, rows.g_contact, ".", ms=3, label=f"hard disks, {source}")
    _paper_lines(axes)
    axes.legend(fontsize=6)
    written += _save(figure, folder, "contact")

    figure, axes = _axes("filling fraction φ", "bond order ψ6")
    axes.errorbar(phi, curve.psi6, curve.psi6_err, fmt="o", ms=4, label="this sweep")
    for label, (x, y) in psi6_fits(phi, curve.psi6.to_numpy(float)).items():
        axes.plot(x, y, "-", lw=1, label=label)
    for row in points[points.point.str.contains("ψ6")].itertuples():
        axes.axvspan(row.low, row.high, color="C1" if row.kind == "phi_l" else "C2", alpha=0.15)
        axes.axvline(row.phi, color="C1" if row.kind == "phi_l" else "C2", lw=1, label=f"{row.kind} = {row.phi:.3f}")
    axes.set_yscale("log")
    axes.legend(fontsize=6)
    written += _save(figure, folder, "psi6")

    written += _zeta_figures(runs, folder)

    figure, axes = _axes("filling fraction φ", "fraction of Voronoi cells")
    for name, label in (("frac_a", "class A"), ("frac_b", "class B"), ("frac_c", "class C")):
        axes.errorbar(phi, curve[name], curve[f"{name}_err"], fmt="o-", ms=3, lw=1, label=label)
    _paper_lines(axes)
    axes.legend(fontsize=7)
    written += _save(figure, folder, "classes")
    return written + _strip(curve, points, runs, folder)


def _regime_movies(curve: pd.DataFrame, points: pd.DataFrame) -> list[tuple[str, int]]:
    """One movie (a row of ``curve``) per regime: the most dilute below φ_l (fluid), the one nearest the middle of
    [φ_l, φ_s] (coexistence) and the densest above φ_s (crystal), φ_l and φ_s from the ψ6 breaks or, where a break is
    not found, the paper's; a regime without a movie is left out."""
    breaks = points[points.point.str.contains("ψ6")].set_index("kind").phi
    liquidus, solidus = (
        float(breaks.get(kind)) if math.isfinite(breaks.get(kind, math.nan)) else PAPER_POINTS[kind]
        for kind in ("phi_l", "phi_s")
    )
    phi = curve.phi.to_numpy(float)
    chosen = []
    if (phi < liquidus).any():
        chosen.append(("fluid", int(np.argmin(phi))))
    between = np.flatnonzero((phi >= liquidus) & (phi <= solidus))
    if len(between):
        chosen.append(("coexistence", int(between[np.argmin(abs(phi[between] - (liquidus + solidus) / 2))])))
    if (phi > solidus).any():
        chosen.append(("crystal", int(np.argmax(phi))))
    return chosen


def _strip(curve: pd.DataFrame, points: pd.DataFrame, runs: list[RunFile], folder: Path) -> list[Path]:
    """The first frame of one movie per regime with its detected centres (runs without a kept frame are left
    out; no figure if none has one)."""
    import matplotlib.pyplot as plt

    panels = []
    for regime, row in _regime_movies(curve, points):
        image = runs[row].image("first_frame")
        if image is not None:
            panels.append((regime, row, image))
    if not panels:
        return []
    figure, axes_row = plt.subplots(
        1, len(panels), figsize=(3.3 * len(panels), 3.6), constrained_layout=True, squeeze=False
    )
    for axes, (regime, row, image) in zip(axes_row[0], panels, strict=True):
        run = runs[row]
        x0, _, y0, _ = run.attrs.get("region_px", [0, 0, 0, 0])
        height, width = image.shape
        extent = (x0 - 0.5, x0 + width - 0.5, y0 + height - 0.5, y0 - 0.5)
        axes.imshow(image, cmap="gray", extent=extent)
        first = int(run.attrs.get("first_frame_index", 0))
        stream = run.frames("detections", ["x", "y"])
        frame, centres = next(stream, (None, None))
        stream.close()
        if frame == first:
            axes.plot(centres["x"], centres["y"], "+", color="C3", ms=4, mew=0.8)
        axes.set_xlim(extent[:2])
        axes.set_ylim(extent[2:])  # centres of spheres the frame's edge cuts may lie outside it
        axes.set_title(f"{regime}: φ = {curve.phi.iloc[row]:.3f}, ψ6 = {curve.psi6.iloc[row]:.2f}", fontsize=8)
        axes.set_xlabel("x (px)")
        axes.set_ylabel("y (px)")
    return _save(figure, folder, "regimes")


def _zeta_figures(runs: list[RunFile], folder: Path) -> list[Path]:
    """The map of P(ζ, φ) with the class boundaries, and P(ζ) of several movies."""
    import matplotlib.pyplot as plt

    hists = [run.table("zeta_hist") for run in runs]
    phis = [float(run.table("movie_metrics").phi.iloc[0]) for run in runs]
    figure, axes = _axes("filling fraction φ", "shape factor ζ")
    density = np.column_stack([hist.p.to_numpy() for hist in hists])
    edges = np.r_[phis[0] - 0.005, 0.5 * (np.array(phis[1:]) + np.array(phis[:-1])), phis[-1] + 0.005]
    zeta = hists[0].zeta.to_numpy()
    step = zeta[1] - zeta[0] if len(zeta) > 1 else 0.005
    mesh = axes.pcolormesh(edges, np.r_[zeta - step / 2, zeta[-1] + step / 2], density, shading="flat", cmap="magma")
    figure.colorbar(mesh, ax=axes, label="P(ζ)")
    for boundary in (CLASS_A_BELOW, CLASS_C_FROM):
        axes.axhline(boundary, color="w", lw=0.8, ls="--")
    paths = _save(figure, folder, "zeta_map")

    figure, axes = _axes("shape factor ζ", "P(ζ)")
    chosen = _chosen(list(range(len(runs))))
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(chosen)))
    for index, colour in zip(chosen, colours, strict=True):
        axes.plot(hists[index].zeta, hists[index].p, lw=1, color=colour, label=f"φ = {phis[index]:.2f}")
    for boundary in (CLASS_A_BELOW, CLASS_C_FROM):
        axes.axvline(boundary, color="0.5", lw=0.8, ls="--")
    axes.legend(fontsize=7)
    return paths + _save(figure, folder, "zeta_sections")
