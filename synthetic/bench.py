"""Benchmarks: what accuracy costs in time, as ratios to an anchor measured in the same run (``grainpipe bench``).

``grainpipe bench render`` measures the camera: frames per second for the paper's 15 mm window at φ = 0.72 with the
default look and noise, with and without the Cramér–Rao bounds, against the rate at which OpenCV decodes the same
frames from an uncompressed AVI (the anchor); the cost of each effect; and the supersampling knob's cost (template
build time) against its accuracy (centroid bias and pixel error against a 32 × 32-sample integral).

``grainpipe bench link`` measures the tracker on the whole paper cell at φ = 0.80 (≈ 5800 spheres per frame, true
positions plus 0.03 px of noise, 840 Hz): milliseconds per frame against ``trackpy.link`` on the same frames with the
same search range and memory (trackpy comes with the ``bench`` extra), the fraction of links that are correct, a search
range at which trackpy gives up on its subnetworks, and the cost per frame from 500 to 50 000 spheres (the cell tiled).

``grainpipe bench metrics`` times every per-frame measure together (:func:`pipeline.metrics.measure`: Voronoi cells,
ζ and classes, ψ6, g(r) with its edge correction, g(D), the Lindemann ratios) on the paper window at φ = 0.72 and on
the whole paper cell at φ = 0.80, against freud (the ``bench`` extra) computing Voronoi cells, ψ6 and g(r) on the same
frames in a box padded to keep its periodic images apart — freud has no open window and no shape factor, so the anchor
does less work than grainpipe does. It also reports how far freud's local ψ6 is from grainpipe's on the cells kept.

``grainpipe bench detect`` measures detection end to end on rendered movies with known truth — decoding a raw AVI and
locating every sphere — for the paper window (512², φ = 0.72; the disk look and the specular one) and a wide 1024²
view of a larger cell (≈ 5000 spheres of 14 px): frames per second against the bare decode rate of the same file
(the anchor) and against ``trackpy.locate`` on the same frames (the ``bench`` extra), with each method's recall,
precision and σ / CRLB (robust and RMS, 1 at the bound).

``grainpipe bench simulate`` measures

* the cost of one simulated step of :class:`synthetic.simulate.DrivenLayer` (the bath's kicks through pymunk's batch
  API plus ``Space.step``) against a bare ``Space.step`` on the same space, for the paper's cell at φ = 0.80;
* steps per second and wall seconds per simulated second for ``small.toml`` and ``paper.toml``;
* overlap against cost for a few time steps (``run.substeps``), the simulator's accuracy knob.

Each timing is the median of several interleaved repeats, so that load from other processes on a shared machine
hits the anchor and the measurement alike.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.command import Command
from pipeline.config import build, defaults_folder, read_toml
from pipeline.detect import DetectConfig, make_locator, plan_detection
from pipeline.errors import InputError
from pipeline.link import LinkConfig, Linking, Tracker, frames_of
from pipeline.metrics import MetricsConfig, Window, measure, voronoi_cells
from pipeline.parallel import default_workers, ordered_map
from pipeline.particle_model import build_templates, draw_sphere
from pipeline.readers import MappedMovie, Selection, open_movie
from synthetic.movie import MovieWriter
from synthetic.render import Camera, look_for, render_movie
from synthetic.scene import Scene, load_scene
from synthetic.simulate import DrivenLayer, pair_overlaps, simulate, start_layer
from synthetic.validate import figures, match

SCENES = defaults_folder() / "scenes"


def dense_layer(scene: Scene, settle_frames: int = 20) -> DrivenLayer:
    """A layer compressed quickly to the scene's φ and run for ``settle_frames``: the contact load of a dense
    state, without the slow approach through freezing that a real run takes."""
    layer = start_layer(scene, np.random.default_rng(scene.seed))
    scale = layer.scale
    growth = 40
    for k in range(growth):
        layer.set_scale(scale + (1.0 - scale) * (k + 1) / growth)
        layer.advance_frame()
    for _ in range(settle_frames):
        layer.advance_frame()
    return layer


def step_cost(scene: Scene, steps: int, repeats: int) -> dict[str, float]:
    """Median seconds per step of the full step and of a bare ``Space.step``, interleaved on the same space."""
    layer = dense_layer(scene)
    full, bare = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        layer.advance(steps)
        full.append((time.perf_counter() - started) / steps)
        started = time.perf_counter()
        for _ in range(steps):
            layer.space.step(layer.dt_ms)
        bare.append((time.perf_counter() - started) / steps)
    full_s, bare_s = statistics.median(full), statistics.median(bare)
    return {
        "n": layer.n,
        "full_s": full_s,
        "bare_s": bare_s,
        "ratio": full_s / bare_s,
        "steps_per_s": 1.0 / full_s,
        "wall_s_per_simulated_s": full_s / scene.time_step_s,
    }


def overlap_cost(scene: Scene, substeps: int, frames: int, overrides: Sequence[str] = ()) -> dict[str, float]:
    """Mean and maximum overlap (fractions of D) over every recorded pair in contact, and wall seconds per
    simulated second of the recording, at ``substeps`` physics steps per frame."""
    scene_k = load_scene(
        SCENES / f"{scene.name}.toml",
        overrides=[
            *overrides,
            f"particles.phi={scene.particles.phi}",
            f"run.substeps={substeps}",
            'run.record="cell"',
            f"run.frames={frames}",
            "run.freezing_rate_per_s=0.5",
        ],
    )
    started = time.perf_counter()
    result = simulate(scene_k)
    elapsed = time.perf_counter() - started
    diameter = scene.particles.diameter_mm
    overlaps = np.concatenate(
        [
            pair_overlaps(rows[["x_mm", "y_mm"]].to_numpy(), rows.diameter_mm.to_numpy())
            for _, rows in result.truth.groupby("frame")
        ]
    )
    simulated_s = (len(result.equilibration_temperature_mm2_s2) + frames) / scene.camera.fps
    return {
        "substeps": substeps,
        "mean": float(overlaps.mean() / diameter),
        "max": float(overlaps.max() / diameter),
        "wall_s_per_simulated_s": elapsed / simulated_s,
    }


def bench_simulate(
    repeats: int, steps: int, frames: int, config: str | None = None, overrides: Sequence[str] = ()
) -> str:
    """Run the simulation benchmarks and return the report as Markdown tables.

    ``config`` and ``overrides`` change every benchmarked scene (e.g. ``run.solver_iterations=5``)."""
    lines = ["## Simulation step: full step against a bare pymunk Space.step (median of interleaved repeats)", ""]
    lines.append("| scene | φ | spheres | full step (ms) | bare step (ms) | ratio | steps/s | wall s per simulated s |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for name, phi in (("paper", 0.80), ("paper", 0.72), ("small", 0.72), ("small", 0.80)):
        scene = load_scene(SCENES / f"{name}.toml", config, [*overrides, f"particles.phi={phi}"])
        cost = step_cost(scene, steps, repeats)
        lines.append(
            f"| {name} | {phi:.2f} | {cost['n']} | {1e3 * cost['full_s']:.3f} | {1e3 * cost['bare_s']:.3f} | "
            f"{cost['ratio']:.2f} | {cost['steps_per_s']:.0f} | {cost['wall_s_per_simulated_s']:.1f} |"
        )
    lines += ["", "## Overlap against cost: the time step is the accuracy knob (small cell, every pair in contact)", ""]
    lines.append(
        "| φ | substeps per frame | time step (µs) | mean overlap (% D) | max overlap (% D) | wall s per simulated s |"
    )
    lines.append("|---|---|---|---|---|---|")
    for phi in (0.60, 0.80):
        scene = load_scene(SCENES / "small.toml", config, [*overrides, f"particles.phi={phi}"])
        for substeps in (8, 16, 32, 48):
            cost = overlap_cost(scene, substeps, frames, overrides)
            step_us = 1e6 / (scene.camera.fps * substeps)
            lines.append(
                f"| {phi:.2f} | {substeps} | {step_us:.1f} | {100 * cost['mean']:.3f} | {100 * cost['max']:.3f} | "
                f"{cost['wall_s_per_simulated_s']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def window_truth(phi: float, frames: int, config: str | None, overrides: Sequence[str]) -> tuple[Scene, Any]:
    """Truth of the paper's camera window at ``phi`` (simulated in the small cell: the same window, the same density
    of spheres in it, a fraction of the cost of the paper's cell)."""
    scene = load_scene(SCENES / "small.toml", config, [*overrides, f"particles.phi={phi}", f"run.frames={frames}"])
    return scene, simulate(scene).truth


def render_rate(truth: Any, scene: Scene, repeats: int, with_crlb: bool) -> float:
    """Median frames per second of :func:`render_movie` over ``repeats`` runs (templates already built)."""
    frames = truth.frame.nunique()
    rates = []
    for _ in range(repeats):
        started = time.perf_counter()
        render_movie(truth, scene, lambda image: None, with_crlb=with_crlb)
        rates.append(frames / (time.perf_counter() - started))
    return statistics.median(rates)


def decode_rate(images: list[np.ndarray], fps: float, repeats: int) -> float:
    """Median frames per second at which grainpipe's reader decodes ``images`` from an uncompressed AVI."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "anchor.avi"
        with MovieWriter(path, images[0].shape, images[0].dtype, fps) as movie:
            for image in images:
                movie.write(image)
        return statistics.median(reader_rate(path) for _ in range(repeats))


def reader_rate(path: Path) -> float:
    """Frames per second at which grainpipe's reader decodes a movie (the anchor of the detection benchmark)."""
    with open_movie(path) as movie:
        started = time.perf_counter()
        count = sum(1 for _ in movie)
    return count / (time.perf_counter() - started)


def bench_render(repeats: int, frames: int, config: str | None = None, overrides: Sequence[str] = ()) -> str:
    """Run the camera benchmarks and return the report as Markdown tables."""
    scene, truth = window_truth(0.72, frames, config, overrides)
    spheres = truth.groupby("frame").size().mean()
    started = time.perf_counter()
    Camera(scene)
    build_s = time.perf_counter() - started
    images: list[np.ndarray] = []
    render_movie(truth, scene, images.append, with_crlb=False)
    anchor = decode_rate(images, scene.camera.fps, repeats)
    lines = [
        f"## Rendering the paper window (15 × 15 mm, 512 × 512 px) at φ = 0.72: {spheres:.0f} spheres per frame, "
        f"{scene.camera.look} look, shot and read noise, 8 bit; {os.cpu_count()} threads; median of {repeats}",
        "",
        "| what | frames/s | ratio to raw-AVI decode of the same frames |",
        "|---|---|---|",
        f"| raw-AVI decode (anchor) | {anchor:.0f} | 1.00 |",
    ]
    for label, with_crlb in (("render, frames only (`--no-crlb`)", False), ("render with the CRLB", True)):
        rate = render_rate(truth, scene, repeats, with_crlb)
        lines.append(f"| {label} | {rate:.0f} | {rate / anchor:.2f} |")
    lines += ["", f"Templates for the look are built once per run: {build_s:.2f} s.", ""]
    lines += [
        "## Cost of each effect (frames only, from a noise-free base)",
        "",
        "| effect on | frames/s |",
        "|---|---|",
    ]
    base = ["effects.shot_noise=false", "effects.read_noise=false"]
    for effect in ("none", "shot_noise", "read_noise", "illumination", "background", "motion_blur", "out_of_plane"):
        if effect == "out_of_plane":
            scene_k, truth_k = window_truth(0.72, frames, config, [*overrides, *base, "effects.out_of_plane=true"])
        else:
            sets = [*base] if effect == "none" else [*base, f"effects.{effect}=true"]
            scene_k = load_scene(SCENES / "small.toml", config, [*overrides, *sets, "particles.phi=0.72"])
            truth_k = truth
        Camera(scene_k)
        lines.append(f"| {effect} | {render_rate(truth_k, scene_k, repeats, False):.0f} |")
    lines += [
        "",
        "## Supersampling: template build cost against accuracy (disk look, isolated sphere, noise-free)",
        "",
        "| samples per pixel and axis | build (s) | max centroid bias (px) | max pixel error (% of peak) |",
        "|---|---|---|---|",
    ]
    for samples in (1, 2, 4, 8):
        lines.append("| " + " | ".join(supersample_accuracy(scene, samples)) + " |")
    return "\n".join(lines) + "\n"


def supersample_accuracy(scene: Scene, samples: int) -> list[str]:
    """Build time, centroid bias over 25 random phases and pixel error against a 32² integral at ``samples``."""
    look = look_for("disk", scene.diameter_px, scene.optics)
    build_templates.cache_clear()
    started = time.perf_counter()
    templates = build_templates(look, samples)
    build_s = time.perf_counter() - started
    size = 2 * templates.centre + 8
    rng = np.random.default_rng(0)
    bias, error = 0.0, 0.0
    for trial in range(25):
        x, y = size / 2 + rng.random(), size / 2 + rng.random()
        image = draw_sphere(templates, x, y, (size, size))
        rows, cols = np.indices(image.shape)
        total = image.sum(dtype=np.float64)
        bias = max(bias, abs((image * cols).sum() / total - x), abs((image * rows).sum() / total - y))
        if trial < 3:
            fine = (np.arange(32) + 0.5) / 32 - 0.5
            exact = np.empty_like(image)
            for row in range(size):
                sy = row + fine[:, None, None]
                sx = cols[0][None, None, :] + fine[None, :, None]
                exact[row] = look.profile(np.hypot(sx - x, sy - y))[0].mean(axis=(0, 1))
            error = max(error, float(np.abs(image - exact).max()))
    build_templates.cache_clear()
    return [str(samples), f"{build_s:.2f}", f"{bias:.1e}", f"{100 * error:.3f}"]


def cell_trajectories(frames: int, noise_px: float = 0.03) -> tuple[pd.DataFrame, float, float]:
    """True trajectories of every sphere of the paper cell at φ = 0.80 for ``frames`` frames, in px with Gaussian
    noise of ``noise_px`` per axis: (table ``frame, sphere, x, y``, D in px, the paper's search range in px)."""
    scene = load_scene(SCENES / "paper.toml", overrides=["particles.phi=0.8"])
    layer = dense_layer(scene)
    rng = np.random.default_rng(scene.seed)
    rows = []
    for frame in range(frames):
        layer.advance_frame()
        positions = layer.state()[0] / scene.mm_per_px + rng.normal(0.0, noise_px, (layer.n, 2))
        rows.append(
            pd.DataFrame({"frame": frame, "sphere": np.arange(layer.n), "x": positions[:, 0], "y": positions[:, 1]})
        )
    diameter = scene.diameter_px
    return pd.concat(rows, ignore_index=True), diameter, 420.0 * diameter / scene.camera.fps


def tile(table: pd.DataFrame, copies: int, spacing: float) -> pd.DataFrame:
    """``copies`` × ``copies`` copies of a table of trajectories side by side, ``spacing`` px apart."""
    parts = []
    for index in range(copies * copies):
        part = table.copy()
        part["x"] += spacing * (index % copies)
        part["y"] += spacing * (index // copies)
        part["sphere"] += index * (table.sphere.max() + 1)
        parts.append(part)
    return pd.concat(parts, ignore_index=True).sort_values(["frame", "sphere"], kind="stable", ignore_index=True)


def link_with_tracker(table: pd.DataFrame, search_range: float, memory: int) -> np.ndarray:
    """Particle ids that ``grainpipe link`` gives every row of a table sorted by frame (:class:`pipeline.link.Linking`,
    the prediction on)."""
    config = LinkConfig(max_speed_diameters_per_s=1.0, search_range_px=search_range, memory=memory, predict=True)
    linking = Linking(Tracker(search_range=search_range, memory=memory), config, "bench")
    return np.concatenate([chunk.particle.to_numpy() for chunk in linking.chunks(frames_of(table))])


def correct_fraction(table: pd.DataFrame, ids: np.ndarray) -> float:
    """Fraction of frame-to-frame links (consecutive rows of one true sphere) that keep one particle id."""
    order = np.lexsort((table.frame.to_numpy(), table.sphere.to_numpy()))
    sphere, linked = table.sphere.to_numpy()[order], ids[order]
    same = sphere[1:] == sphere[:-1]
    return float(np.mean(linked[1:][same] == linked[:-1][same]))


def bench_link(repeats: int, frames: int) -> str:
    """Run the linking benchmarks and return the report as Markdown tables."""
    try:
        import trackpy
    except ImportError:
        raise InputError("trackpy", "is needed as the benchmark's anchor: pip install -e '.[bench]'") from None
    trackpy.quiet()
    table, diameter, search_range = cell_trajectories(frames)
    spheres = table.groupby("frame").size().mean()
    memory = 2
    ours, theirs = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        ids = link_with_tracker(table, search_range, memory)
        ours.append((time.perf_counter() - started) / frames)
        started = time.perf_counter()
        linked = trackpy.link(table[["frame", "x", "y"]], search_range, memory=memory)
        theirs.append((time.perf_counter() - started) / frames)
    ours_s, theirs_s = statistics.median(ours), statistics.median(theirs)
    their_ids = linked.sort_index().particle.to_numpy()
    lines = [
        f"## Linking the paper cell at φ = 0.80: {spheres:.0f} spheres per frame, {frames} frames, search range "
        f"{search_range:.1f} px ({search_range / diameter:.2f} D), memory {memory}; median of {repeats}",
        "",
        "| linker | ms per frame | speed-up over trackpy | links correct |",
        "|---|---|---|---|",
        f"| trackpy.link (anchor) | {1e3 * theirs_s:.1f} | 1.00 | {correct_fraction(table, their_ids):.6f} |",
        f"| grainpipe Tracker | {1e3 * ours_s:.2f} | {theirs_s / ours_s:.1f} | {correct_fraction(table, ids):.6f} |",
        "",
        "## A search range where trackpy's subnetworks overflow",
        "",
        "| search range | trackpy.link | grainpipe Tracker: ms per frame | links correct |",
        "|---|---|---|---|",
    ]
    short = table[table.frame < min(frames, 10)]
    for factor in (1.0, 2.0):
        wide = factor * diameter
        try:
            trackpy.link(short[["frame", "x", "y"]], wide, memory=memory)
            outcome = "links"
        except trackpy.SubnetOversizeException:
            outcome = "raises SubnetOversizeException"
        started = time.perf_counter()
        ids = link_with_tracker(short, wide, memory)
        cost = (time.perf_counter() - started) / short.frame.nunique()
        lines.append(
            f"| {factor:.0f} D ({wide:.0f} px) | {outcome} | {1e3 * cost:.1f} | {correct_fraction(short, ids):.6f} |"
        )
    lines += [
        "",
        "## Cost per frame against the number of spheres (the cell, cut to a disk or tiled)",
        "",
        "| spheres per frame | ms per frame | µs per sphere | links correct |",
        "|---|---|---|---|",
    ]
    first = table[table.frame == 0]
    centre = first[["x", "y"]].mean().to_numpy()
    spacing = float(first.x.max() - first.x.min()) + 2.0 * diameter
    for target in (500, 1500, 5800, 23000, 52000):
        if target < spheres:
            radius = np.sqrt(target / spheres) * (first.x.max() - first.x.min()) / 2.0
            keep = first.sphere[np.hypot(first.x - centre[0], first.y - centre[1]) < radius]
            sized = table[table.sphere.isin(keep)]
        else:
            sized = tile(table, round(float(np.sqrt(target / spheres))), spacing)
        count = sized.groupby("frame").size().mean()
        costs = []
        for _ in range(repeats):
            started = time.perf_counter()
            ids = link_with_tracker(sized, search_range, memory)
            costs.append((time.perf_counter() - started) / frames)
        cost = statistics.median(costs)
        lines.append(
            f"| {count:.0f} | {1e3 * cost:.2f} | {1e6 * cost / count:.2f} | {correct_fraction(sized, ids):.6f} |"
        )
    return "\n".join(lines) + "\n"


def freud_frame_cost(frames: list[np.ndarray], window: np.ndarray, r_max: float, bins: int) -> float:
    """Mean seconds per frame of freud's Voronoi, Hexatic (k = 6, Voronoi neighbours) and RDF."""
    import freud

    box = freud.box.Box.square(float(max(window[2] - window[0], window[3] - window[1])) + 2.0 * r_max + 2.0)
    centre = np.array([(window[0] + window[2]) / 2, (window[1] + window[3]) / 2])
    voronoi, hexatic = freud.locality.Voronoi(), freud.order.Hexatic(k=6)
    started = time.perf_counter()
    for points in frames:
        system = (box, np.column_stack([points - centre, np.zeros(len(points))]))
        voronoi.compute(system)
        hexatic.compute(system=system, neighbors=voronoi.nlist)
        freud.density.RDF(bins=bins, r_max=r_max).compute(system=system)
    return (time.perf_counter() - started) / len(frames)


def freud_psi6_difference(points: np.ndarray, window: np.ndarray, r_max: float) -> float:
    """Largest |ψ6_freud − ψ6_grainpipe| over the cells grainpipe keeps in one frame (D units)."""
    import freud

    box = freud.box.Box.square(float(max(window[2] - window[0], window[3] - window[1])) + 2.0 * r_max + 2.0)
    centre = np.array([(window[0] + window[2]) / 2, (window[1] + window[3]) / 2])
    system = (box, np.column_stack([points - centre, np.zeros(len(points))]))
    voronoi = freud.locality.Voronoi()
    voronoi.compute(system)
    hexatic = freud.order.Hexatic(k=6)
    hexatic.compute(system=system, neighbors=voronoi.nlist)
    cells = voronoi_cells(points, window)
    return float(np.max(np.abs(hexatic.particle_order[cells.kept] - cells.psi6[cells.kept])))


def bench_metrics(repeats: int, frames: int) -> str:
    """Run the structure-measure benchmarks and return the report as Markdown tables."""
    try:
        import freud  # noqa: F401
    except ImportError:
        raise InputError("freud", "is needed as the benchmark's anchor: pip install -e '.[bench]'") from None
    config = build(MetricsConfig, read_toml(SCENES.parent / "metrics.toml"), source="metrics.toml")
    cases = []
    scene, truth = window_truth(0.72, frames, None, ())
    width, height = scene.camera.sensor_px
    cases.append(("paper window, φ = 0.72", truth[["frame", "particle", "x", "y"]], scene.diameter_px, width, height))
    cell, diameter, _ = cell_trajectories(frames)
    cell = cell.rename(columns={"sphere": "particle"})
    low = cell[["x", "y"]].min().to_numpy() - diameter
    side = float((cell[["x", "y"]].max().to_numpy() - low).max() + diameter)
    cell = cell.assign(x=cell.x - low[0], y=cell.y - low[1])
    centre = cell[["x", "y"]].mean().to_numpy()
    half = 0.5 * np.sqrt(200 * np.pi / (4 * 0.80)) * diameter + config.edge_margin_diameters * diameter
    square = cell[(np.abs(cell.x - centre[0]) < half) & (np.abs(cell.y - centre[1]) < half)]
    square = square.assign(x=square.x - centre[0] + half - 0.5, y=square.y - centre[1] + half - 0.5)
    cases.append(("a square of the cell, φ = 0.80", square, diameter, 2 * half, 2 * half))
    cases.append(("whole paper cell, φ = 0.80", cell, diameter, side, side))
    lines = [
        f"## All per-frame measures together against freud (median of {repeats}, {frames} frames)",
        "",
        "| frames of | spheres analysed per frame | grainpipe ms per frame | freud ms per frame "
        r"(Voronoi + ψ6 + g(r)) | speed-up | max \|Δψ6\| against freud |",
        "|---|---|---|---|---|---|",
    ]
    for label, table, diameter_px, width, height in cases:
        window_px = Window.of_frame(width, height)
        margin = config.edge_margin_diameters
        window = np.array([0.0, 0.0, width / diameter_px - 2 * margin, height / diameter_px - 2 * margin])
        analysed = [
            points
            for points in (
                (part[["x", "y"]].to_numpy() + 0.5) / diameter_px - margin for _, part in table.groupby("frame")
            )
        ]
        analysed = [p[(p >= 0).all(axis=1) & (p[:, 0] <= window[2]) & (p[:, 1] <= window[3])] for p in analysed]
        r_max = min(config.gofr_max_diameters, 0.99 * min(window[2], window[3]))
        bins = round(r_max / config.gofr_bin_diameters)
        ours, theirs = [], []
        for _ in range(repeats):
            started = time.perf_counter()
            measure(table, diameter_px, window_px, config)
            ours.append((time.perf_counter() - started) / len(analysed))
            theirs.append(freud_frame_cost(analysed, window, r_max, bins))
        ours_s, theirs_s = statistics.median(ours), statistics.median(theirs)
        spheres = np.mean([len(points) for points in analysed])
        difference = freud_psi6_difference(analysed[0], window, r_max)
        lines.append(
            f"| {label} | {spheres:.0f} | {1e3 * ours_s:.2f} | {1e3 * theirs_s:.2f} | {theirs_s / ours_s:.1f} | "
            f"{difference:.1e} |"
        )
    return "\n".join(lines) + "\n"


QUICK_RUN = ("run.equilibration_min_s=0.02", "run.steady_tolerance=0.2", "run.freezing_rate_per_s=0.5")
"""Overrides for a benchmark movie: its statistics do not matter, its cost does."""

WIDE_VIEW = (
    "cell.radius_mm=70",
    "camera.window_mm=[87.0, 87.0]",
    "camera.sensor_px=[1024, 1024]",
    "particles.phi=0.72",
)
"""A 1024² view of a larger cell holding about 5000 spheres of 14 px: the second table of ``bench detect``."""


def camera_overrides(scene_name: str) -> tuple[str, ...]:
    """The ``optics`` and ``effects`` of a shipped scene (its own and those it extends), as overrides for another
    scene (``backlit``: the
    back-lit look on the paper window)."""
    data = read_toml(SCENES / f"{scene_name}.toml")
    overrides = []
    for section in ("optics", "effects"):
        for key, value in data.get(section, {}).items():
            shown = str(value).lower() if isinstance(value, bool) else repr(value)
            overrides.append(f"{section}.{key}={shown}")
    return tuple(overrides)


def bench_movie(scene_overrides: Sequence[str], frames: int, folder: Path) -> tuple[Scene, Any, Path]:
    """Simulate and render a raw AVI of ``frames`` frames; returns the scene, the truth with CRLB, the movie's path."""
    scene = load_scene(SCENES / "paper.toml", overrides=[*QUICK_RUN, *scene_overrides, f"run.frames={frames}"])
    truth = simulate(scene).truth
    images: list[np.ndarray] = []
    truth = render_movie(truth, scene, images.append)
    path = folder / f"{scene.camera.sensor_px[0]}_{scene.camera.look}.avi"
    with MovieWriter(path, images[0].shape, images[0].dtype, scene.camera.fps) as movie:
        for image in images:
            movie.write(image)
    return scene, truth, path


def _locate_movie(path: Path, locate: Any, workers: int, frames: int) -> tuple[float, pd.DataFrame]:
    """Seconds to decode and locate the first ``frames`` frames of a movie on ``workers`` threads, the way
    ``grainpipe detect`` does, and the detections. ``locate`` gives each frame's rows (x, y, …) as an array."""

    def job(item: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
        index, frame = item
        return index, locate(frame)

    started = time.perf_counter()
    with open_movie(path, Selection(stop=frames)) as movie:
        found = list(ordered_map(job, movie, workers))
    elapsed = time.perf_counter() - started
    frame = np.concatenate([np.full(len(rows), index) for index, rows in found])
    rows = np.concatenate([rows[:, :2] for _, rows in found])
    return elapsed, pd.DataFrame({"frame": frame, "x": rows[:, 0], "y": rows[:, 1]})


def _detect_methods(path: Path, diameter: float, length: int, defaults: dict, trackpy: Any) -> tuple[dict, int]:
    """The methods ``bench detect`` times on one movie: name → (frame → rows, threads, frames to time), and how many
    frames the slow ones are timed on. grainpipe's run as ``grainpipe detect`` does, on one thread per core (and the
    default on one thread, for the ratio per core); trackpy on one, as its users run ``trackpy.locate``."""
    cores = default_workers()
    # The default as grainpipe detect decides it on the first frame: polarity, method, light and plate. Every
    # method is given the frames as detection prepares them (a back-lit movie inverted and divided by its light).
    plan = plan_detection(path, diameter_px=diameter, look_check=False)
    plan.movie.close()
    chosen = plan.config.method
    prepare = plan.movie.prepare if isinstance(plan.movie, MappedMovie) else np.asarray
    first = prepare(plan.first_frame)

    def default(frame: np.ndarray) -> np.ndarray:
        return plan.locator.locate_array(prepare(frame))

    def locator(method: str, **changes: Any) -> Any:
        config = {**defaults, "diameter_px": diameter, "method": method, **changes}
        fitted = make_locator(build(DetectConfig, config, source="detect.toml"), first).locate_array
        return lambda frame: fitted(prepare(frame))

    size = int(np.ceil(diameter)) | 1
    few = max(2, length // 8)
    methods = {
        f"grainpipe default ({chosen}), {cores} threads": (default, cores, length),
        f"grainpipe default ({chosen}), 1 thread": (default, 1, length),
    }
    if chosen != "fast":
        methods[f"grainpipe fast (disk fit), {cores} threads"] = (locator("fast"), cores, length)
    else:
        # What the last step's every row costs: the same fit on every second row of it.
        methods[f"grainpipe fast, last steps on every 2nd row, {cores} threads"] = (
            locator("fast", fast_last_stride=2),
            cores,
            length,
        )

    dark = plan.attrs["polarity"] == "dark"

    def tracked(frame: np.ndarray) -> np.ndarray:
        # Dark spheres as trackpy's users find them: invert=True.
        found = trackpy.locate(frame, size, separation=int(0.8 * size), preprocess=True, invert=dark)
        return found[["x", "y"]].to_numpy()

    methods |= {
        f"grainpipe accurate, {cores} threads": (locator("accurate"), cores, few),
        f"grainpipe centroid, {cores} threads": (locator("centroid"), cores, few),
        f"grainpipe radial-symmetry, {cores} threads": (locator("radial-symmetry"), cores, few),
        "trackpy.locate, 1 process": (tracked, 1, few),
    }
    return methods, few


def bench_detect(repeats: int, frames: int) -> str:
    """Run the detection benchmarks and return the report as Markdown tables.

    Every method decodes the movie with grainpipe's reader; grainpipe's methods run as ``grainpipe detect`` does,
    on one thread per core (and on one thread, for the ratio per core), trackpy on one. The paper window's movies
    hold ``frames`` frames (840 by default: a second of the camera's, so that opening the file and filling the
    threads weigh on the rate as they do on a recording, not as on a tenth of a second), the wide view's a tenth of
    them (at least 2). The accurate, centroid and radial-symmetry methods and trackpy are timed on an eighth of a
    movie's frames (at least 2): they are tens of times slower, and their rate is per frame. The
    paper window is measured with the default (disk) look, with the specular look, for which the fast default
    becomes the profile method (:func:`pipeline.detect.method_for_look`), and back-lit (``configs/scenes/backlit.toml``:
    dark spheres on a vignetted back-light, inverted and divided by it). The default is what ``grainpipe detect``
    decides on the movie's first frame (:func:`pipeline.detect.plan_detection`: polarity, method, light, plate),
    timed on the frames as it prepares them. Where the default is the fast method, it is timed with its last steps
    on every second row too (``fast_last_stride``: what their every row costs).
    """
    try:
        import trackpy
    except ImportError:
        raise InputError("trackpy", "is needed as the benchmark's anchor: pip install -e '.[bench]'") from None
    trackpy.quiet()
    defaults = read_toml(SCENES.parent / "detect.toml")
    lines = []
    with tempfile.TemporaryDirectory() as folder:
        movies = (
            ("paper window, φ = 0.72", ("particles.phi=0.72",)),
            ("paper window, φ = 0.72, specular look", ("particles.phi=0.72", "camera.look=specular")),
            ("paper window, φ = 0.72, back-lit", ("particles.phi=0.72", *camera_overrides("backlit"))),
            ("wide view", WIDE_VIEW),
        )
        for label, overrides in movies:
            length = frames if overrides != WIDE_VIEW else max(2, frames // 10)
            scene, truth, path = bench_movie(overrides, length, Path(folder))
            diameter = scene.diameter_px
            width, height = scene.camera.sensor_px

            methods, few = _detect_methods(path, diameter, length, defaults, trackpy)
            spheres = truth.groupby("frame").size().mean()
            lines += [
                f"## Detection, {label}: {width} × {height} px, {spheres:.0f} spheres recorded per frame "
                f"(D = {diameter:.1f} px), {length} frames of an uncompressed 8-bit AVI (the accurate and model-free "
                f"methods and trackpy: the first {few}), decoding included; median of {repeats}",
                "",
                "| method | frames/s | ratio to decode | ratio to trackpy | recall | precision "
                "| σ / CRLB, robust (x, y) | σ / CRLB, RMS (x, y) |",
                "|---|---|---|---|---|---|---|---|",
            ]
            rates: dict[str, list[float]] = {"decode": []}
            found = {}
            for _ in range(repeats):
                rates["decode"].append(reader_rate(path))
                for name, (locate, workers, count) in methods.items():
                    elapsed, table = _locate_movie(path, locate, workers, count)
                    rates.setdefault(name, []).append(count / elapsed)
                    found[name] = table
            decode = statistics.median(rates["decode"])
            trackpy_rate = statistics.median(rates["trackpy.locate, 1 process"])
            lines.append(f"| grainpipe's reader alone (anchor) | {decode:.0f} | 1.00 | | | | | |")
            for name, (_, _, count) in methods.items():
                rate = statistics.median(rates[name])
                shown = truth[truth.frame < truth.frame.min() + count]
                result = figures(match(found[name], shown, diameter, (height, width)), diameter, (height, width))
                lines.append(
                    f"| {name} | {rate:.1f} | {rate / decode:.3f} | {rate / trackpy_rate:.1f} | "
                    f"{result['recall']:.5f} | {result['precision']:.5f} | "
                    # A method that matched no sphere has no error to show.
                    f"{result.get('sigma_over_crlb_robust_x', np.nan):.2f}, "
                    f"{result.get('sigma_over_crlb_robust_y', np.nan):.2f} | "
                    f"{result.get('sigma_over_crlb_rms_x', np.nan):.2f}, "
                    f"{result.get('sigma_over_crlb_rms_y', np.nan):.2f} |"
                )
            lines.append("")
    return "\n".join(lines)


def _add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "what", choices=["simulate", "render", "detect", "link", "metrics"], help="which stage to measure"
    )
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats; medians are reported (default 5)")
    parser.add_argument("--steps", type=int, default=200, help="physics steps per timing (default 200)")
    parser.add_argument(
        "--frames",
        type=int,
        help="frames simulated per run (default 84; detect: 840 of the paper window, a tenth of them of the wide view)",
    )
    parser.add_argument("-o", "--output", metavar="FILE.md", help="also write the report to this file")


def _run_bench(args: argparse.Namespace) -> int:
    if args.frames is None:
        args.frames = 840 if args.what == "detect" else 84
    for name in ("repeats", "steps", "frames"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}", "must be at least 1")
    if args.what == "render":
        report = bench_render(args.repeats, args.frames)
    elif args.what == "detect":
        report = bench_detect(args.repeats, args.frames)
    elif args.what == "link":
        report = bench_link(args.repeats, args.frames)
    elif args.what == "metrics":
        report = bench_metrics(args.repeats, args.frames)
    else:
        report = bench_simulate(args.repeats, args.steps, args.frames)
    print(report, end="")
    if args.output:
        Path(args.output).write_text(report, encoding="utf-8")
    return 0


BENCH = Command(
    "bench",
    "measure what accuracy costs in time (medians, as ratios to an anchor timed in the same run)",
    _add_bench_arguments,
    _run_bench,
    takes_config=False,
)
