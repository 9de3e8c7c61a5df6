"""Benchmarks: what accuracy costs in time, as ratios to an anchor measured in the same run (``grainpipe bench``).

``grainpipe bench -o DIR`` measures every stage and writes one report (:mod:`synthetic.report`: ``REPORT.md``, a CSV
per table, a plot per accuracy-against-cost table with its Pareto front and the default marked); ``--quick`` makes
every table smaller (:data:`QUICK` against :data:`FULL`). The stages:

* **simulate** — a simulated step (the bath's kicks through pymunk's batch API plus ``Space.step``) against a bare
  ``Space.step`` on the same space; overlap and granular temperature against cost for a range of time steps
  (``run.substeps``, the simulator's accuracy knob);
* **render** — frames per second for the paper's window against decoding the same frames from an uncompressed AVI
  (the anchor), each effect's cost, and supersampling's cost against its accuracy;
* **detect** — decode and locate end to end on rendered movies with known truth (the paper window with the disk,
  specular and back-lit looks, and a wide view of ≈ 5000 spheres), every method against the bare decode and against
  ``trackpy.locate`` on the same frames, with recall, precision and σ / CRLB (robust and RMS); the default's and
  trackpy's accuracy at three φ and three noise levels; small blurred spots rendered against their truth, and the
  real bulk-water colloid frames against trackpy's walkthrough answer;
* **link** — the tracker against ``trackpy.link`` on true trajectories with noise (a linker scored alone, not for a
  detector's misses), its knobs against correct links, and its cost from 500 to 50 000 spheres a frame;
* **metrics** — every per-frame measure against freud's Voronoi, ψ6 and g(r) on the same frames, and the movie's
  standard errors against the frames averaged;
* **chain** — ``grainpipe run`` and the three stage commands as a user runs them, start-up included, on the
  camera's movies of 84 to 8400 frames, against the raw decode and the camera's 840 frames/s, with peak memory;
* **memory** — peak memory of detect → link → metrics on movies of 1 000 to 100 000 frames rendered as they are read;
* **hard** — the hard scenes (``configs/scenes/hard/``) through the default and every method, against the truth.

trackpy and freud come with the ``bench`` extra. Each timing is the median of several interleaved repeats, so that
load from other processes on a shared machine hits the anchor and the measurement alike.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline import __version__
from pipeline.config import build, defaults_folder, read_toml, stage_settings
from pipeline.detect import DetectConfig, detect_movie, make_locator, plan_detection
from pipeline.detect.spot import SpotLocator, bandpass, candidates, centroids
from pipeline.errors import InputError
from pipeline.link import LinkConfig, Linking, Tracker, frames_of, link_detections
from pipeline.metrics import MetricsConfig, Window, measure, voronoi_cells
from pipeline.parallel import default_workers, ordered_map
from pipeline.particle_model import build_templates, draw_sphere
from pipeline.readers import ArrayMovie, MappedMovie, Selection, open_movie
from pipeline.store import atomic_file, write_stage
from synthetic import long_movie
from synthetic.movie import MovieWriter
from synthetic.render import Camera, look_for, render_movie
from synthetic.report import Table, Tradeoff, compare, write_report
from synthetic.scene import Scene, load_scene
from synthetic.simulate import DrivenLayer, pair_overlaps, simulate, start_layer
from synthetic.validate import figures, match

SCENES = defaults_folder() / "scenes"
QUICK_RUN = ("run.equilibration_min_s=0.02", "run.steady_tolerance=0.2", "run.freezing_rate_per_s=0.5")
"""Overrides for a benchmark movie: a short approach to φ and to the steady state. Its cost and its structure
matter, not how well its temperature has settled."""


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
        "temperature": float(result.attrs["granular_temperature_mm2_s2"]),
    }


def bench_simulate(repeats: int, steps: int, frames: int) -> list[Table]:
    """The simulation's tables: the cost of a step against a bare ``Space.step``, and overlap and granular
    temperature against cost for a range of time steps (``run.substeps``, the simulator's accuracy knob)."""
    rows = []
    for name, phi in (("paper", 0.80), ("paper", 0.72), ("small", 0.72), ("small", 0.80)):
        scene = load_scene(SCENES / f"{name}.toml", overrides=[f"particles.phi={phi}"])
        cost = step_cost(scene, steps, repeats)
        rows.append(
            {
                "scene": f"{name}, φ = {phi:.2f}",
                "spheres": cost["n"],
                "full step (ms)": 1e3 * cost["full_s"],
                "bare Space.step, anchor (ms)": 1e3 * cost["bare_s"],
                "ratio to anchor": cost["ratio"],
                "steps/s": cost["steps_per_s"],
                "wall s per simulated s": cost["wall_s_per_simulated_s"],
            }
        )
    step = Table(
        "simulate_step",
        f"One simulated step (the bath's kicks and pymunk's step) against a bare pymunk `Space.step` on the same "
        f"space; median of {repeats} interleaved repeats of {steps} steps",
        pd.DataFrame(rows),
    )
    default = read_toml(SCENES / "paper.toml")["run"]["substeps"]
    rows = []
    for phi in (0.60, 0.80):
        scene = load_scene(SCENES / "small.toml", overrides=[f"particles.phi={phi}"])
        for substeps in (8, 16, 32, 48):
            cost = overlap_cost(scene, substeps, frames)
            rows.append(
                {
                    "substeps per frame": f"{substeps}, φ = {phi:.2f}",
                    "φ": phi,
                    "time step (µs)": 1e6 / (scene.camera.fps * substeps),
                    "mean overlap (% D)": 100 * cost["mean"],
                    "max overlap (% D)": 100 * cost["max"],
                    "granular temperature (mm²/s²)": cost["temperature"],
                    "wall s per simulated s": cost["wall_s_per_simulated_s"],
                }
            )
    accuracy = Table(
        "simulate_substeps",
        f"Overlap and temperature against cost: the time step is the accuracy knob (small cell, {frames} frames, "
        "every recorded pair in contact)",
        pd.DataFrame(rows),
        note=f"The shipped scenes take {default} substeps per frame. The granular temperature is the energy balance "
        "of the driven layer: the kicks' heating against the collisions' loss; it converges as the step shrinks.",
        tradeoff=Tradeoff(
            "wall s per simulated s", "max overlap (% D)", f"{default}, φ = 0.80", "φ", log_accuracy=True
        ),
    )
    return [step, accuracy]


def window_truth(
    phi: float, frames: int, config: str | None, overrides: Sequence[str], settled: bool = False
) -> tuple[Scene, Any]:
    """Truth of the paper's camera window at ``phi`` (simulated in the small cell: the same window, the same density
    of spheres in it, a fraction of the cost of the paper's cell)."""
    quick = () if settled else QUICK_RUN
    scene = load_scene(
        SCENES / "small.toml", config, [*quick, *overrides, f"particles.phi={phi}", f"run.frames={frames}"]
    )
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


def bench_render(repeats: int, frames: int) -> list[Table]:
    """The camera's tables: frames per second against decoding the same frames, each effect's cost, and the
    supersampling knob's cost against its accuracy."""
    scene, truth = window_truth(0.72, frames, None, ())
    spheres = truth.groupby("frame").size().mean()
    started = time.perf_counter()
    Camera(scene)
    build_s = time.perf_counter() - started
    images: list[np.ndarray] = []
    render_movie(truth, scene, images.append, with_crlb=False)
    anchor = decode_rate(images, scene.camera.fps, repeats)
    rows = [{"what": "raw-AVI decode of the same frames (anchor)", "frames/s": anchor, "ratio to decode": 1.0}]
    for label, with_crlb in (("render, frames only (--no-crlb)", False), ("render with the CRLB", True)):
        rate = render_rate(truth, scene, repeats, with_crlb)
        rows.append({"what": label, "frames/s": rate, "ratio to decode": rate / anchor})
    rate = Table(
        "render_rate",
        f"Rendering the paper window (512 × 512 px) at φ = 0.72: {spheres:.0f} spheres a frame, {scene.camera.look} "
        f"look, shot and read noise, 8 bit, {os.cpu_count()} threads; median of {repeats}",
        pd.DataFrame(rows),
        note=f"The look's templates are built once per run ({build_s:.2f} s here).",
    )
    rows = []
    base = ["effects.shot_noise=false", "effects.read_noise=false"]
    for effect in ("none", "shot_noise", "read_noise", "illumination", "background", "motion_blur", "out_of_plane"):
        if effect == "out_of_plane":
            scene_k, truth_k = window_truth(0.72, frames, None, [*base, "effects.out_of_plane=true"])
        else:
            sets = [*base] if effect == "none" else [*base, f"effects.{effect}=true"]
            scene_k = load_scene(SCENES / "small.toml", overrides=[*sets, "particles.phi=0.72"])
            truth_k = truth
        Camera(scene_k)
        rows.append({"effect on": effect, "frames/s": render_rate(truth_k, scene_k, repeats, False)})
    effects = pd.DataFrame(rows)
    effects["ratio to none"] = effects["frames/s"] / effects["frames/s"].iloc[0]
    effect_table = Table("render_effects", "Each effect's cost (frames only, from a noise-free base)", effects)
    rows = [supersample_accuracy(scene, samples) for samples in (1, 2, 4, 8)]
    supersample = Table(
        "render_supersample",
        "Supersampling: template build cost against accuracy (disk look, an isolated sphere, noise-free, against a "
        "32 × 32-sample integral)",
        pd.DataFrame(rows),
        note=f"The shipped scenes take {scene.camera.supersample} samples per pixel and axis.",
        tradeoff=Tradeoff("build (s)", "max centroid bias (px)", str(scene.camera.supersample), log_accuracy=True),
        formats={"max centroid bias (px)": ".1e"},
    )
    return [rate, effect_table, supersample]


def supersample_accuracy(scene: Scene, samples: int) -> dict[str, Any]:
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
    return {
        "samples per pixel and axis": str(samples),
        "build (s)": build_s,
        "max centroid bias (px)": bias,
        "max pixel error (% of peak)": 100 * error,
    }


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


def link_with_tracker(table: pd.DataFrame, search_range: float, memory: int, predict: bool = True) -> np.ndarray:
    """Particle ids that ``grainpipe link`` gives every row of a table sorted by frame (:class:`pipeline.link.Linking`,
    the prediction on unless ``predict`` is false)."""
    config = LinkConfig(max_speed_diameters_per_s=1.0, search_range_px=search_range, memory=memory, predict=predict)
    linking = Linking(Tracker(search_range=search_range, memory=memory), config, "bench")
    return np.concatenate([chunk.particle.to_numpy() for chunk in linking.chunks(frames_of(table))])


def correct_fraction(table: pd.DataFrame, ids: np.ndarray) -> float:
    """Fraction of frame-to-frame links (consecutive rows of one true sphere) that keep one particle id."""
    order = np.lexsort((table.frame.to_numpy(), table.sphere.to_numpy()))
    sphere, linked = table.sphere.to_numpy()[order], ids[order]
    same = sphere[1:] == sphere[:-1]
    return float(np.mean(linked[1:][same] == linked[:-1][same]))


def _timed_links(
    table: pd.DataFrame, repeats: int, search_range: float, memory: int, predict: bool = True
) -> tuple[float, np.ndarray]:
    """Median seconds per frame of :func:`link_with_tracker` over ``repeats`` runs, and the ids of the last."""
    costs = []
    for _ in range(repeats):
        started = time.perf_counter()
        ids = link_with_tracker(table, search_range, memory, predict)
        costs.append((time.perf_counter() - started) / table.frame.nunique())
    return statistics.median(costs), ids


def bench_link(repeats: int, frames: int) -> list[Table]:
    """The linking tables: grainpipe's tracker against ``trackpy.link`` on true positions with noise (so that the
    linker is scored alone, not for a detector's misses), its knobs (search range, prediction) against correct links,
    a search range at which trackpy gives up, and the cost from 500 to 50 000 spheres a frame."""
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
    versus = Table(
        "link_trackpy",
        f"Linking the paper cell at φ = 0.80: {spheres:.0f} spheres a frame, {frames} frames, true positions with "
        f"0.03 px of noise, search range {search_range:.1f} px ({search_range / diameter:.2f} D), memory {memory}; "
        f"median of {repeats}",
        pd.DataFrame(
            [
                {
                    "linker": "trackpy.link (anchor)",
                    "ms per frame": 1e3 * theirs_s,
                    "speed-up over trackpy": 1.0,
                    "links correct": correct_fraction(table, their_ids),
                },
                {
                    "linker": "grainpipe Tracker",
                    "ms per frame": 1e3 * ours_s,
                    "speed-up over trackpy": theirs_s / ours_s,
                    "links correct": correct_fraction(table, ids),
                },
            ]
        ),
        note="trackpy.link is given the same search range and memory, its default (recursive) link strategy, as "
        "its walkthrough runs it.",
        formats={"links correct": ".6f"},
    )
    rows = []
    short = table[table.frame < min(frames, 20)]
    for factor in (0.5, 1.0, 2.0):
        for predict in (True, False):
            cost, ids = _timed_links(short, repeats, factor * search_range, memory, predict)
            correct = correct_fraction(short, ids)
            rows.append(
                {
                    "knobs": f"{factor:g} × range, prediction {'on' if predict else 'off'}",
                    "search range (px)": factor * search_range,
                    "ms per frame": 1e3 * cost,
                    "links correct": correct,
                    "links wrong": 1.0 - correct,
                }
            )
    knobs = Table(
        "link_knobs",
        f"The tracker's knobs against correct links (the paper cell at φ = 0.80, {short.frame.nunique()} frames)",
        pd.DataFrame(rows),
        note="The range is a multiple of the default (420 D/s at 840 Hz, the fastest sphere of the paper's movies); "
        "prediction moves each sphere by its last velocity before the search.",
        tradeoff=Tradeoff("ms per frame", "links wrong", "1 × range, prediction on", log_accuracy=False),
        formats={"links correct": ".6f", "links wrong": ".2e"},
    )
    rows = []
    few = table[table.frame < min(frames, 10)]
    for factor in (1.0, 2.0):
        wide = factor * diameter
        try:
            trackpy.link(few[["frame", "x", "y"]], wide, memory=memory)
            outcome = "links"
        except trackpy.SubnetOversizeException:
            outcome = "raises SubnetOversizeException"
        cost, ids = _timed_links(few, 1, wide, memory)
        rows.append(
            {
                "search range": f"{factor:.0f} D ({wide:.0f} px)",
                "trackpy.link": outcome,
                "grainpipe ms per frame": 1e3 * cost,
                "grainpipe links correct": correct_fraction(few, ids),
            }
        )
    oversize = Table("link_wide", "A search range where trackpy's subnetworks overflow", pd.DataFrame(rows))
    rows = []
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
        cost, ids = _timed_links(sized, repeats, search_range, memory)
        rows.append(
            {
                "spheres a frame": round(count),
                "ms per frame": 1e3 * cost,
                "µs per sphere": 1e6 * cost / count,
                "links correct": correct_fraction(sized, ids),
            }
        )
    scaling = Table(
        "link_scaling",
        "The tracker's cost against the number of spheres a frame (the cell cut to a disk, or tiled)",
        pd.DataFrame(rows),
        formats={"links correct": ".6f"},
    )
    return [versus, knobs, oversize, scaling]


def freud_frame_cost(frames: list[np.ndarray], window: np.ndarray, r_max: float, bins: int) -> float:
    """Median seconds per frame of freud's Voronoi, Hexatic (k = 6, Voronoi neighbours) and RDF, as freud's users run
    them: one object of each reused for every frame (the RDF with ``reset=True``), after a first frame that warms
    them up, in a periodic box padded by ``r_max`` + 1 on each side so that no sphere meets another's image."""
    import freud

    box = freud.box.Box.square(float(max(window[2] - window[0], window[3] - window[1])) + 2.0 * r_max + 2.0)
    centre = np.array([(window[0] + window[2]) / 2, (window[1] + window[3]) / 2])
    voronoi, hexatic = freud.locality.Voronoi(), freud.order.Hexatic(k=6)
    rdf = freud.density.RDF(bins=bins, r_max=r_max)
    costs = []
    for index, points in enumerate([frames[0], *frames]):
        started = time.perf_counter()
        system = (box, np.column_stack([points - centre, np.zeros(len(points))]))
        voronoi.compute(system)
        hexatic.compute(system=system, neighbors=voronoi.nlist)
        rdf.compute(system=system, reset=True)
        if index:
            costs.append(time.perf_counter() - started)
    return statistics.median(costs)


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


def bench_metrics(repeats: int, frames: int, error_frames: int, settled: bool = True) -> list[Table]:
    """The structure-measure tables: every per-frame measure together against freud on ``frames`` frames, and the
    standard error of the movie's ψ6 and class fractions against the frames averaged, up to ``error_frames`` (and the
    time they take), on a movie of the settled steady state (``settled``) or of a short approach to it."""
    try:
        import freud  # noqa: F401
    except ImportError:
        raise InputError("freud", "is needed as the benchmark's anchor: pip install -e '.[bench]'") from None
    config = build(MetricsConfig, read_toml(SCENES.parent / "metrics.toml"), source="metrics.toml")
    cases = []
    scene, truth = window_truth(0.72, frames, None, ())
    width, height = scene.camera.sensor_px
    window_table = truth[["frame", "particle", "x", "y"]]
    cases.append(("paper window, φ = 0.72", window_table, scene.diameter_px, width, height))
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
    rows = []
    for label, table, diameter_px, width_px, height_px in cases:
        window_px = Window.of_frame(width_px, height_px)
        margin = config.edge_margin_diameters
        window = np.array([0.0, 0.0, width_px / diameter_px - 2 * margin, height_px / diameter_px - 2 * margin])
        analysed = [(part[["x", "y"]].to_numpy() + 0.5) / diameter_px - margin for _, part in table.groupby("frame")]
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
        rows.append(
            {
                "frames of": label,
                "spheres analysed a frame": float(np.mean([len(points) for points in analysed])),
                "grainpipe ms per frame": 1e3 * ours_s,
                "freud ms per frame (Voronoi + ψ6 + g(r))": 1e3 * theirs_s,
                "speed-up": theirs_s / ours_s,
                "max |Δψ6| against freud": freud_psi6_difference(analysed[0], window, r_max),
            }
        )
    versus = Table(
        "metrics_freud",
        f"All per-frame measures together against freud (median of {repeats}, {frames} frames)",
        pd.DataFrame(rows),
        note="grainpipe's time covers everything `grainpipe metrics` computes (Voronoi cells in an open window, ζ and "
        "its classes, ψ6, g(r) with its edge correction, g(D), the Lindemann ratios); freud's covers Voronoi cells, "
        "ψ6 and g(r) only, in a periodic box padded to keep the window's spheres from their images, as its users run "
        "it: one Voronoi, Hexatic and RDF object reused for every frame (the RDF with reset=True), timed after a "
        "first frame that warms them up. A new RDF object each frame and the first call's set-up, timed in, made "
        "freud several times slower in earlier reports than it is.",
        formats={"max |Δψ6| against freud": ".1e"},
    )
    scene, truth = window_truth(0.72, error_frames, None, (), settled)
    movie_table = truth[["frame", "particle", "x", "y"]]
    rows = []
    for count in sorted({max(2, error_frames // 2**k) for k in range(5)}):
        part = movie_table[movie_table.frame < movie_table.frame.min() + count]
        started = time.perf_counter()
        result = measure(part, scene.diameter_px, Window.of_frame(width, height), config)
        elapsed = time.perf_counter() - started
        movie = result.movie_metrics.iloc[0]
        rows.append(
            {
                "frames averaged": count,
                "seconds": elapsed,
                "ψ6 standard error": movie.psi6_err,
                "class A standard error": movie.frac_a_err,
                "class C standard error": movie.frac_c_err,
            }
        )
    data = pd.DataFrame(rows)
    errors = data[["ψ6 standard error", "class A standard error"]].max(axis=1).to_numpy()
    if len(errors) > 1 and errors[-1] < errors[-2]:
        needed = data["frames averaged"].iloc[-1] * (errors[-1] / 0.01) ** 2
        scaling = (
            f"From the longest movie, with errors falling as 1/√frames, ± 0.01 on both ψ6 and class A takes about "
            f"{needed:.0f} frames ({needed / 840:.1f} s at 840 Hz)."
        )
    else:
        scaling = (
            "The errors still grow with the frames averaged: the movie is shorter than the time over which its frames "
            "are correlated (or, in a quick report, not yet steady), and these errors are lower bounds."
        )
    averaged = Table(
        "metrics_frames",
        "The movie's standard errors against the frames averaged (paper window, φ = 0.72, 840 Hz)",
        data,
        note=f"{scaling} The errors account for the correlation of consecutive frames "
        "(pipeline.metrics.correlated_error).",
        tradeoff=Tradeoff("seconds", "ψ6 standard error", log_accuracy=True),
    )
    return [versus, averaged]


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


def bench_movie(
    scene_overrides: Sequence[str], frames: int, folder: Path, scene_name: str = "small"
) -> tuple[Scene, Any, Path]:
    """Simulate and render a raw AVI of ``frames`` frames of a shipped scene (the small cell: the paper's window);
    returns the scene, the truth with CRLB, the movie's path."""
    scene = load_scene(SCENES / f"{scene_name}.toml", overrides=[*QUICK_RUN, *scene_overrides, f"run.frames={frames}"])
    truth = simulate(scene).truth
    images: list[np.ndarray] = []
    truth = render_movie(truth, scene, images.append)
    path = folder / f"{scene.name}_{scene.camera.sensor_px[0]}_{scene.camera.look}_{len(list(folder.iterdir()))}.avi"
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


TRACKPY_DIAMETERS = (1.0, 0.9, 0.75)
"""trackpy's ``diameter`` tried, as fractions of D (each made the odd integer above it)."""
TRACKPY_SEPARATIONS = (0.8, 0.6, 0.5, 0.4, 0.3)
"""trackpy's ``separation`` tried, as fractions of D."""


def tune_trackpy(
    frames: Sequence[np.ndarray], truth: pd.DataFrame, diameter: float, dark: bool, trackpy: Any
) -> dict[str, Any]:
    """The ``trackpy.locate`` settings that do best on ``frames`` (the movie's first frames, whose truth is given):
    of :data:`TRACKPY_DIAMETERS` × :data:`TRACKPY_SEPARATIONS`, the highest recall × precision, then the smallest RMS
    error; its default bandpass and ``percentile``, and ``invert`` for dark spheres. A user tunes by eye; this tunes
    against the truth, so the anchor is at its best."""
    height, width = frames[0].shape[:2]
    first = int(truth.frame.min())
    shown = truth[truth.frame < first + len(frames)]
    best, best_score = None, None
    for fraction in TRACKPY_DIAMETERS:
        for separation in TRACKPY_SEPARATIONS:
            settings = {"diameter": int(np.ceil(fraction * diameter)) | 1, "separation": separation * diameter}
            found = pd.concat(
                [
                    trackpy.locate(frame, invert=dark, **settings)[["x", "y"]].assign(frame=first + index)
                    for index, frame in enumerate(frames)
                ],
                ignore_index=True,
            )
            result = figures(match(found, shown, diameter, (height, width)), diameter, (height, width))
            error = result.get("sigma_over_crlb_rms_x", np.inf)
            score = (round(result["recall"] * result["precision"], 4), -error if np.isfinite(error) else -np.inf)
            if best_score is None or score > best_score:
                best, best_score = settings, score
    assert best is not None
    return {**best, "invert": dark}


def _detect_methods(
    path: Path, diameter: float, length: int, defaults: dict, truth: pd.DataFrame, trackpy: Any
) -> tuple[dict, int, dict[str, Any]]:
    """The methods ``bench detect`` times on one movie: name → (frame → rows, threads, frames to time), how many
    frames the slow ones are timed on, and trackpy's settings (:func:`tune_trackpy`). grainpipe's run as ``grainpipe
    detect`` does, on one thread per core (and the default on one thread, for the ratio per core); trackpy on one,
    as its users run ``trackpy.locate``."""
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
    with open_movie(path, Selection(stop=2)) as movie:
        tuned = tune_trackpy([frame for _, frame in movie], truth, diameter, dark, trackpy)

    def tracked(frame: np.ndarray) -> np.ndarray:
        return trackpy.locate(frame, **tuned)[["x", "y"]].to_numpy()

    methods |= {
        f"grainpipe accurate, {cores} threads": (locator("accurate"), cores, few),
        f"grainpipe centroid, {cores} threads": (locator("centroid"), cores, few),
        f"grainpipe radial-symmetry, {cores} threads": (locator("radial-symmetry"), cores, few),
        "trackpy.locate, 1 process": (tracked, 1, few),
    }
    return methods, few, tuned


NOISE_LEVELS = {
    "shipped noise": (),
    "2 × the noise": ("optics.particle_e=500.0", "optics.background_e=100.0", "camera.gain_dn_per_e=0.4"),
    "4 × the noise": ("optics.particle_e=125.0", "optics.background_e=25.0", "camera.gain_dn_per_e=1.6"),
}
"""The paper window's exposure at three noise levels: the light cut by 4 and 16 with the gain raised to match, so
that the frames' levels stay and the shot noise relative to the signal doubles and quadruples."""


def _accuracy_row(name: str, rate: float, decode: float, trackpy_rate: float, result: dict) -> dict:
    return {
        "method": name,
        "frames/s": rate,
        "ms per frame": 1e3 / rate,
        "ratio to decode": rate / decode,
        "ratio to trackpy": rate / trackpy_rate,
        "recall": result["recall"],
        "precision": result["precision"],
        # A method that matched no sphere has no error to show.
        "σ/CRLB robust x": result.get("sigma_over_crlb_robust_x", np.nan),
        "σ/CRLB robust y": result.get("sigma_over_crlb_robust_y", np.nan),
        "σ/CRLB RMS x": result.get("sigma_over_crlb_rms_x", np.nan),
        "σ/CRLB RMS y": result.get("sigma_over_crlb_rms_y", np.nan),
    }


BACKLIT = camera_overrides("backlit")


def bench_detect(
    repeats: int,
    frames: int,
    accuracy_frames: int,
    accuracy_phis: Sequence[float] = (0.50, 0.72, 0.80),
    grainpipe: Sequence[str] | None = None,
) -> list[Table]:
    """The detection tables.

    Every method decodes the movie with grainpipe's reader; grainpipe's methods run as ``grainpipe detect`` does,
    on one thread per core (and on one thread, for the ratio per core), trackpy on one. The paper window's movies
    hold ``frames`` frames (840: a second of the camera's, so that opening the file and filling the threads weigh
    on the rate as they do on a recording), the wide view's a tenth of them (at least 2). The accurate, centroid and
    radial-symmetry methods and trackpy are timed on an eighth of a movie's frames (at least 2): they are tens of
    times slower, and their rate is per frame. The paper window is measured with the default (disk) look, with the
    specular look, for which the fast default becomes the profile method (:func:`pipeline.detect.method_for_look`),
    and back-lit (``configs/scenes/backlit.toml``). The default is what ``grainpipe detect`` decides on the movie's
    first frame (:func:`pipeline.detect.plan_detection`: polarity, method, light, plate), timed on the frames as it
    prepares them; where it is the fast method, it is timed with its last steps on every second row too
    (``fast_last_stride``: what their every row costs). A last table gives the default's and trackpy's accuracy at
    each of ``accuracy_phis`` and three noise levels (:data:`NOISE_LEVELS`) on ``accuracy_frames`` frames each.
    Small blurred spots close the stage: rendered ones against their truth (:func:`bench_spots`), and real colloids
    against trackpy's walkthrough answer (:func:`bench_colloids`).
    """
    try:
        import trackpy
    except ImportError:
        raise InputError("trackpy", "is needed as the benchmark's anchor: pip install -e '.[bench]'") from None
    trackpy.quiet()
    defaults = read_toml(SCENES.parent / "detect.toml")
    tables = []
    with tempfile.TemporaryDirectory() as folder:
        movies = (
            ("detect_disk", "paper window, φ = 0.72", ("particles.phi=0.72",)),
            ("detect_specular", "paper window, φ = 0.72, specular", ("particles.phi=0.72", "camera.look=specular")),
            ("detect_backlit", "paper window, φ = 0.72, back-lit", ("particles.phi=0.72", *BACKLIT)),
            ("detect_wide", "wide view", WIDE_VIEW),
        )
        for key, label, overrides in movies:
            length = frames if overrides != WIDE_VIEW else max(2, frames // 10)
            scene_name = "paper" if overrides == WIDE_VIEW else "small"
            scene, truth, path = bench_movie(overrides, length, Path(folder), scene_name)
            diameter = scene.diameter_px
            width, height = scene.camera.sensor_px
            methods, few, tuned = _detect_methods(path, diameter, length, defaults, truth, trackpy)
            spheres = truth.groupby("frame").size().mean()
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
            rows = [{"method": "grainpipe's reader alone (anchor)", "frames/s": decode, "ms per frame": 1e3 / decode}]
            for name, (_, _, count) in methods.items():
                shown = truth[truth.frame < truth.frame.min() + count]
                result = figures(match(found[name], shown, diameter, (height, width)), diameter, (height, width))
                rows.append(_accuracy_row(name, statistics.median(rates[name]), decode, trackpy_rate, result))
            default = next(name for name in methods if name.startswith("grainpipe default") and "1 thread" not in name)
            tables.append(
                Table(
                    key,
                    f"Detection, {label}: {width} × {height} px, {spheres:.0f} spheres recorded a frame (D = "
                    f"{diameter:.1f} px), {length} frames of an uncompressed 8-bit AVI (the accurate and model-free "
                    f"methods and trackpy: the first {few}), decoding included; median of {repeats}",
                    pd.DataFrame(rows),
                    note="σ / CRLB is the error's spread over the Cramér–Rao bound, per axis: robust (1.4826 × the "
                    "median absolute deviation) and RMS; 1 is the bound. trackpy.locate is tuned against the truth "
                    "of the first two frames (synthetic.bench.tune_trackpy: diameter 0.75–1 D, separation 0.3–0.8 D, "
                    f"the best recall × precision, then error): here diameter {tuned['diameter']} px, separation "
                    f"{tuned['separation'] / diameter:.1f} D, invert={tuned['invert']}, its default bandpass.",
                    tradeoff=Tradeoff("ms per frame", "σ/CRLB RMS x", default, log_accuracy=True),
                    formats={"recall": ".5f", "precision": ".5f"},
                )
            )
        tables.append(_detect_accuracy(accuracy_frames, accuracy_phis, Path(folder), defaults, trackpy))
        tables.append(bench_spots(repeats, max(2, frames // 10), Path(folder), trackpy))
    command = list(grainpipe) if grainpipe is not None else [sys.executable, "-c", CLI_ENTRY]
    return [*tables, *bench_colloids(repeats, command, trackpy)]


SPOT_LOOK = ('camera.look="gaussian"', "optics.spot_sigma_diameters=0.05")
"""Spots of σ = 0.05 D = 2.0 px at the spheres' centres: the paper window filmed as a microscope films colloids."""
SPOT_TRACKPY_DIAMETERS = (7, 9, 11, 13)
"""trackpy's ``diameter`` tried on the rendered spots (px)."""
SPOT_TRACKPY_MINMASS = (0.0, 0.05, 0.1, 0.2, 0.4)
"""trackpy's ``minmass`` tried on the rendered spots, as fractions of the 90th percentile of its masses unfiltered."""


def bench_spots(repeats: int, frames: int, folder: Path, trackpy: Any) -> Table:
    """The default, given nothing, on rendered spots (:data:`SPOT_LOOK`, φ = 0.72), against trackpy tuned on the
    truth of the first two frames (:data:`SPOT_TRACKPY_DIAMETERS` × :data:`SPOT_TRACKPY_MINMASS`: the best recall ×
    precision, then RMS error)."""
    scene, truth, path = bench_movie(("particles.phi=0.72", *SPOT_LOOK), frames, folder)
    width, height = scene.camera.sensor_px
    plan = plan_detection(path, look_check=False)
    plan.movie.close()
    prepare = plan.movie.prepare if isinstance(plan.movie, MappedMovie) else np.asarray
    diameter = scene.diameter_px
    with open_movie(path, Selection(stop=2)) as movie:
        first = [frame for _, frame in movie]
    shown = truth[truth.frame < len(first)]
    best, best_score = None, None
    for size in SPOT_TRACKPY_DIAMETERS:
        top = float(np.percentile(trackpy.locate(first[0], size).mass, 90))
        for share in SPOT_TRACKPY_MINMASS:
            settings = {"diameter": size, "minmass": share * top}
            found = pd.concat(
                [trackpy.locate(f, **settings)[["x", "y"]].assign(frame=index) for index, f in enumerate(first)],
                ignore_index=True,
            )
            result = figures(match(found, shown, diameter, (height, width)), diameter, (height, width))
            score = (round(result["recall"] * result["precision"], 4), -result.get("sigma_over_crlb_rms_x", np.inf))
            if best_score is None or score > best_score:
                best, best_score = settings, score
    assert best is not None
    cores = default_workers()

    def default(frame: np.ndarray) -> np.ndarray:
        return plan.locator.locate_array(prepare(frame))

    methods = {
        f"grainpipe default ({plan.config.method}), {cores} threads": (default, cores),
        f"grainpipe default ({plan.config.method}), 1 thread": (default, 1),
        "trackpy.locate, 1 process": (lambda frame: trackpy.locate(frame, **best)[["x", "y"]].to_numpy(), 1),
    }
    rates: dict[str, list[float]] = {}
    found_by: dict[str, pd.DataFrame] = {}
    for _ in range(repeats):
        for name, (locate, workers) in methods.items():
            elapsed, table = _locate_movie(path, locate, workers, frames)
            rates.setdefault(name, []).append(frames / elapsed)
            found_by[name] = table
    trackpy_rate = statistics.median(rates["trackpy.locate, 1 process"])
    rows = []
    for name in methods:
        result = figures(match(found_by[name], truth, diameter, (height, width)), diameter, (height, width))
        row = _accuracy_row(name, statistics.median(rates[name]), np.nan, trackpy_rate, result)
        rows.append({**row, "D (px)": plan.config.diameter_px if name.startswith("grainpipe") else best["diameter"]})
    return Table(
        "detect_spots",
        f"Detection of small blurred spots: the paper window at φ = 0.72 rendered as Gaussian spots of σ = 2.0 px, "
        f"{frames} frames of an uncompressed 8-bit AVI, decoding included; median of {repeats}",
        pd.DataFrame(rows).drop(columns=["ratio to decode"]),
        note="The default is given nothing: it turns to the spot method and measures its mask (D) and threshold on "
        "the first frame. trackpy.locate is tuned against the truth of the first two frames, diameter "
        f"{', '.join(map(str, SPOT_TRACKPY_DIAMETERS))} px and minmass {', '.join(map(str, SPOT_TRACKPY_MINMASS))} "
        "× the 90th percentile of its masses unfiltered (the best recall × precision, then RMS error): diameter "
        f"{best['diameter']} px, minmass {best['minmass']:.0f}, its other settings its defaults. σ / CRLB as in the "
        "tables above.",
        formats={"recall": ".5f", "precision": ".5f"},
    )


REAL_FOOTAGE = Path(__file__).resolve().parent.parent / "tests" / "data" / "real"
"""Footage no grainpipe code made, kept with the tests (``tests/data/real/README.md``)."""
WALKTHROUGH = {"diameter": 11, "invert": True, "minmass": 20}
"""trackpy's walkthrough settings for the bulk-water frames, as its users run them."""


def bench_colloids(repeats: int, grainpipe: Sequence[str], trackpy: Any) -> list[Table]:
    """The real bulk-water colloid frames (``tests/data/real/bulk_water``): ``grainpipe detect`` given nothing, as
    a whole command (start-up included) and its locator alone, against trackpy's walkthrough answer
    (``bulk_water_trackpy.csv``) and against ``trackpy.locate`` run with its settings on the same frames (read as
    the answer was: ``cv2.imread`` in grey); and where the features of each list that the other lacks lie."""
    folder = REAL_FOOTAGE / "bulk_water"
    if not folder.is_dir():
        raise InputError(folder, "holds the real colloid frames the benchmark compares on; run it from a clone")
    reference = pd.read_csv(REAL_FOOTAGE / "bulk_water_trackpy.csv")
    paths = sorted(folder.glob("*.png"))
    grey = [cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) for path in paths]
    plan = plan_detection(folder, look_check=False, fps=24.0)
    plan.movie.close()
    prepare = plan.movie.prepare if isinstance(plan.movie, MappedMovie) else np.asarray
    with open_movie(folder) as movie:
        frames = [frame for _, frame in movie]
    timings: dict[str, list[float]] = {}
    found: dict[str, pd.DataFrame] = {}
    with tempfile.TemporaryDirectory() as scratch:
        command = [*grainpipe, "detect", str(folder), "-o", str(Path(scratch) / "run.h5"), "--fps", "24", "--quiet"]
        for _ in range(repeats):
            timings.setdefault("command", []).append(timed_command(command)[0])
            started = time.perf_counter()
            rows = [plan.locator.locate_array(prepare(frame)) for frame in frames]
            timings.setdefault("locator", []).append(time.perf_counter() - started)
            started = time.perf_counter()
            theirs = [trackpy.locate(frame, **WALKTHROUGH) for frame in grey]
            timings.setdefault("trackpy", []).append(time.perf_counter() - started)
        found["grainpipe"] = pd.concat(
            [pd.DataFrame({"frame": i, "x": r[:, 0], "y": r[:, 1]}) for i, r in enumerate(rows)], ignore_index=True
        )
        found["trackpy"] = pd.concat([t[["x", "y"]].assign(frame=i) for i, t in enumerate(theirs)], ignore_index=True)
    count = len(frames)
    anchor = statistics.median(timings["trackpy"]) / count
    rows_out = []
    for name, key, seconds in (
        (
            f"grainpipe detect, given nothing (method {plan.config.method}, D = {plan.config.diameter_px:.0f} px), "
            "whole command",
            "grainpipe",
            statistics.median(timings["command"]),
        ),
        ("grainpipe's spot locator alone, 1 thread", "grainpipe", statistics.median(timings["locator"])),
        ("trackpy.locate, walkthrough settings, 1 process", "trackpy", statistics.median(timings["trackpy"])),
    ):
        agreement = colloid_agreement(found[key], reference)
        rows_out.append(
            {
                "method": name,
                "features per frame": len(found[key]) / count,
                "trackpy's within 1 px": agreement["theirs_matched"],
                "ours within 1 px of trackpy's": agreement["ours_matched"],
                "median distance (px)": agreement["median_distance"],
                "ms per frame": 1e3 * seconds / count,
                "ratio to trackpy": anchor / (seconds / count),
            }
        )
    accounts = colloid_accounts(frames, prepare, plan, found["grainpipe"], reference)
    exact = [
        trackpy.locate(exact_bandpass(frame), WALKTHROUGH["diameter"], preprocess=False, minmass=20) for frame in grey
    ]
    return [
        Table(
            "detect_colloids",
            f"Real colloids: the {count} bulk-water frames (640 × 424 px, 1 µm spheres in water, dark on a bright "
            f"field) against trackpy's walkthrough answer ({len(reference)} features); median of {repeats}",
            pd.DataFrame(rows_out),
            note="trackpy's answer is a peer's, not the truth: its walkthrough tunes minmass by eye. Its settings: "
            "locate(frame, 11, invert=True, minmass=20) on the frame read in grey by cv2.imread; grainpipe reads "
            "the RGBA frames and converts them itself. 'whole command' is grainpipe detect from start-up to the run "
            "file written, decoding included; the locator and trackpy are timed on frames already in memory.",
        ),
        Table(
            "detect_colloids_rest",
            "Real colloids: where the features of each list that the other lacks within 1 px lie",
            accounts,
        ),
        colloid_background(grey, found["grainpipe"], reference, [t[["x", "y"]].to_numpy() for t in exact]),
        colloid_thresholds([prepare(frame) for frame in frames], plan.locator, reference),
    ]


COLLOID_THRESHOLD_FACTORS = (1.0, 0.5, 0.25, 0.0)
"""The spot method's mass threshold (Otsu's on the first frame) scaled by these, for the bulk-water frames."""


def colloid_thresholds(frames: list[np.ndarray], locator: SpotLocator, reference: pd.DataFrame) -> Table:
    """trackpy's walkthrough answer against the spot method's with its mass threshold lowered
    (:data:`COLLOID_THRESHOLD_FACTORS`, 0: every candidate): how much of trackpy's list a lower threshold reaches, and
    what it adds."""
    if not isinstance(locator, SpotLocator):
        raise TypeError(f"the bulk-water frames are fitted with {type(locator).__name__}, not the spot method")
    rows = []
    for factor in COLLOID_THRESHOLD_FACTORS:
        lowered = copy.copy(locator)
        lowered.min_mass = factor * locator.min_mass
        found = pd.concat(
            [
                pd.DataFrame({"frame": index, "x": table[:, 0], "y": table[:, 1]})
                for index, table in enumerate(lowered.locate_array(frame) for frame in frames)
            ],
            ignore_index=True,
        )
        agreement = colloid_agreement(found, reference)
        rows.append(
            {
                "mass threshold": f"{factor:g} × Otsu's ({lowered.min_mass:.1f})",
                "features per frame": len(found) / len(frames),
                "trackpy's within 1 px": agreement["theirs_matched"],
                "ours within 1 px of trackpy's": agreement["ours_matched"],
            }
        )
    return Table(
        "detect_colloids_threshold",
        "Real colloids: trackpy's walkthrough answer against the spot method's with its mass threshold lowered",
        pd.DataFrame(rows),
        note="The spot locator of grainpipe detect given nothing, its threshold scaled; 0 keeps every local maximum "
        "of the band-pass. trackpy's features that no threshold reaches lie where no centroid of the exactly "
        "band-passed frame settles within 1 px of them (detect_colloids_background).",
    )


def exact_bandpass(grey: np.ndarray) -> np.ndarray:
    """trackpy's walkthrough band-pass of a grey 8-bit frame (inverted, Gaussian of σ 1 px truncated at 4σ with
    zeros beyond the edge, minus the mean over an 11 × 11 box with edges replicated, clipped to 0 below 1) computed
    in floating point; ``trackpy.locate`` filters the integer frame's box mean into an integer array."""
    inverted = 255.0 - np.asarray(grey, dtype=np.float64)
    low = ndimage.gaussian_filter(inverted, 1.0, truncate=4.0, mode="constant", cval=0.0)
    band = low - ndimage.uniform_filter(inverted, WALKTHROUGH["diameter"], mode="nearest")
    return np.where(band >= 1.0, band, 0.0)


def colloid_background(
    grey: list[np.ndarray], found: pd.DataFrame, reference: pd.DataFrame, exact: list[np.ndarray]
) -> Table:
    """trackpy's walkthrough answer split by whether ``trackpy.locate`` finds a feature again (within 1 px) when
    its band-pass is computed exactly (:func:`exact_bandpass`, given with ``preprocess=False`` and the same
    ``minmass``), with the share of each part that grainpipe's list matches within 1 px; and how much lower
    trackpy's integer box mean lies than the exact one."""
    counts = {True: [0, 0], False: [0, 0]}
    for index, frame_exact in enumerate(exact):
        theirs = reference[reference.frame == index][["x", "y"]].to_numpy()
        ours = found[found.frame == index][["x", "y"]].to_numpy()
        again = cKDTree(frame_exact).query(theirs)[0] <= 1.0 if len(frame_exact) else np.zeros(len(theirs), bool)
        matched = cKDTree(ours).query(theirs)[0] <= 1.0
        for kind in (True, False):
            counts[kind][0] += int(np.sum(again == kind))
            counts[kind][1] += int(np.sum((again == kind) & matched))
    lowered = []
    for frame in grey:
        inverted = 255 - np.asarray(frame, dtype=np.uint8)
        integer = ndimage.uniform_filter1d(
            ndimage.uniform_filter1d(inverted, 11, axis=0, mode="nearest"), 11, 1, mode="nearest"
        )
        lowered.append(ndimage.uniform_filter(inverted.astype(np.float64), 11, mode="nearest") - integer)
    lowered = np.concatenate([a.ravel() for a in lowered])
    radius = WALKTHROUGH["diameter"] // 2
    offsets = np.arange(-radius, radius + 1)
    mask_pixels = int(np.sum(offsets[:, None] ** 2 + offsets[None, :] ** 2 <= radius**2))
    rows = [
        {
            "trackpy's walkthrough features": label,
            "features": counts[kind][0],
            "share of the list": counts[kind][0] / len(reference),
            "ours within 1 px": counts[kind][1] / max(counts[kind][0], 1),
        }
        for kind, label in (
            (True, "found again with the band-pass computed exactly"),
            (False, "found only with trackpy's integer box mean"),
        )
    ]
    return Table(
        "detect_colloids_background",
        "Real colloids: trackpy's walkthrough answer, with its band-pass computed exactly and as trackpy computes it",
        pd.DataFrame(rows),
        note=f"trackpy.locate filters an integer frame's box mean into an integer array, which truncates each of its "
        f"two passes: on these frames its background lies {np.mean(lowered):.2f} levels below the exact mean (up to "
        f"{np.max(lowered):.2f}), and the band-pass above it by as much, before the clip at 1. Over the 81 pixels of "
        f"the mask that adds about {mask_pixels * np.mean(lowered):.0f} levels to a feature's mass, against the "
        "walkthrough's minmass of 20. The first row is trackpy.locate(band, 11, preprocess=False, minmass=20) on "
        "the band-pass computed in floating point.",
    )


def colloid_agreement(found: pd.DataFrame, reference: pd.DataFrame) -> dict[str, float]:
    """The share of the ``reference`` features with one of ``found`` within 1 px (frame by frame), the share of
    ``found`` with a reference feature within 1 px, and the median distance of the matched."""
    matched_theirs = matched_ours = 0
    distances = []
    for frame, theirs in reference.groupby("frame"):
        ours = found[found.frame == frame][["x", "y"]].to_numpy()
        points = theirs[["x", "y"]].to_numpy()
        if not len(ours):
            continue
        distance = cKDTree(ours).query(points)[0]
        matched_theirs += int(np.sum(distance <= 1.0))
        matched_ours += int(np.sum(cKDTree(points).query(ours)[0] <= 1.0))
        distances.append(distance[distance <= 1.0])
    return {
        "theirs_matched": matched_theirs / len(reference),
        "ours_matched": matched_ours / max(len(found), 1),
        "median_distance": float(np.median(np.concatenate(distances))) if distances else math.nan,
    }


def colloid_accounts(
    frames: list[np.ndarray], prepare: Any, plan: Any, found: pd.DataFrame, reference: pd.DataFrame
) -> pd.DataFrame:
    """Each list's features without a match in the other within 1 px, by where they lie: trackpy's below the spot
    method's mass threshold (a candidate of the band-pass within 1 px), placed 1–3 px from one of ours, within the
    mask of the frame's edge, or where the band-pass has no spot (its maxima on faint haze); ours within trackpy's
    separation (12 px) of another of ours (trackpy keeps the brighter of such a pair), or elsewhere."""
    radius = int((plan.config.diameter_px - 1) // 2)
    theirs_counts = dict.fromkeys(("below the mass threshold", "placed 1–3 px apart", "at the edge", "no spot"), 0)
    ours_counts = dict.fromkeys(("within 12 px of another of ours", "elsewhere"), 0)
    for index, frame in enumerate(frames):
        theirs = reference[reference.frame == index][["x", "y"]].to_numpy()
        ours = found[found.frame == index][["x", "y"]].to_numpy()
        height, width = frame.shape
        band = bandpass(prepare(frame), radius)
        every = centroids(band, *candidates(band, radius), radius)[:, :2]
        distance = cKDTree(ours).query(theirs)[0]
        nearest_candidate = cKDTree(every).query(theirs)[0]
        edge = np.minimum.reduce([theirs[:, 0], theirs[:, 1], width - 1 - theirs[:, 0], height - 1 - theirs[:, 1]])
        missed = distance > 1.0
        cut = missed & (nearest_candidate <= 1.0)
        apart = missed & ~cut & (distance <= 3.0)
        at_edge = missed & ~cut & ~apart & (edge < radius + 1)
        theirs_counts["below the mass threshold"] += int(cut.sum())
        theirs_counts["placed 1–3 px apart"] += int(apart.sum())
        theirs_counts["at the edge"] += int(at_edge.sum())
        theirs_counts["no spot"] += int((missed & ~cut & ~apart & ~at_edge).sum())
        alone = cKDTree(theirs).query(ours)[0] > 1.0
        crowded = cKDTree(ours).query(ours, k=2)[0][:, 1] < 12.0
        ours_counts["within 12 px of another of ours"] += int((alone & crowded).sum())
        ours_counts["elsewhere"] += int((alone & ~crowded).sum())
    rows = [
        {
            "list": "trackpy's, none of ours within 1 px",
            "where": where,
            "features": n,
            "share of the list": n / len(reference),
        }
        for where, n in theirs_counts.items()
    ]
    rows += [
        {
            "list": "ours, none of trackpy's within 1 px",
            "where": where,
            "features": n,
            "share of the list": n / len(found),
        }
        for where, n in ours_counts.items()
    ]
    return pd.DataFrame(rows)


def _detect_accuracy(frames: int, phis: Sequence[float], folder: Path, defaults: dict, trackpy: Any) -> Table:
    """The default's and trackpy's recall, precision and σ / CRLB at each φ of ``phis`` and three noise levels."""
    rows = []
    for phi in phis:
        for level, overrides in NOISE_LEVELS.items():
            scene, truth, path = bench_movie((f"particles.phi={phi}", *overrides), frames, folder)
            diameter = scene.diameter_px
            width, height = scene.camera.sensor_px
            methods, _, _ = _detect_methods(path, diameter, frames, defaults, truth, trackpy)
            for name in (next(iter(methods)), "trackpy.locate, 1 process"):
                locate, workers, _ = methods[name]
                elapsed, table = _locate_movie(path, locate, workers, frames)
                result = figures(match(table, truth, diameter, (height, width)), diameter, (height, width))
                rows.append(
                    {
                        "movie": f"φ = {phi:.2f}, {level}, {name.split(',')[0]}",
                        "φ": phi,
                        "noise": level,
                        **_accuracy_row(name, frames / elapsed, np.nan, np.nan, result),
                    }
                )
    data = pd.DataFrame(rows).drop(columns=["ratio to decode", "ratio to trackpy"])
    return Table(
        "detect_noise",
        f"Detection accuracy of the default and of trackpy at φ = {', '.join(f'{phi:.2f}' for phi in phis)} and "
        f"three noise levels (paper window, {frames} frames each)",
        data,
        note="The noise levels keep the frames' levels and cut the light by 4 and 16 (the gain raised to match).",
        tradeoff=Tradeoff("ms per frame", "σ/CRLB RMS x", group="noise", log_accuracy=True),
        formats={"recall": ".5f", "precision": ".5f"},
    )


def timed_command(command: Sequence[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """Wall seconds and peak resident memory (MB) of one command run to its end (in the environment ``env``, or
    this process's); a failure is an error.

    The peak is the child's ``VmHWM`` read from ``/proc`` every few milliseconds while it runs (``ru_maxrss`` of a
    child would not do: Linux carries the parent's peak across ``fork`` and ``exec``); NaN where ``/proc`` is not."""
    status = Path("/proc")
    errors = tempfile.TemporaryFile()
    started = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=errors, env=env)
    peak_kb = math.nan
    while process.poll() is None:
        try:
            text = (status / str(process.pid) / "status").read_text()
            line = next(line for line in text.splitlines() if line.startswith("VmHWM:"))
            peak_kb = float(line.split()[1]) if math.isnan(peak_kb) else max(peak_kb, float(line.split()[1]))
        except (OSError, StopIteration):
            pass
        time.sleep(0.005)
    elapsed = time.perf_counter() - started
    errors.seek(0)
    stderr = errors.read().decode(errors="replace")
    errors.close()
    if process.returncode:
        last = stderr.strip().splitlines()[-1] if stderr.strip() else f"exit status {process.returncode}"
        raise InputError(command[0], f"{' '.join(command[1:3])} failed: {last}")
    return elapsed, peak_kb / 1024.0


def chain_movie(frames: int, folder: Path) -> tuple[Path, float]:
    """The camera's movie of ``frames`` frames: the paper window at φ = 0.72 (simulated in the small cell), the
    default look, a raw AVI; and D in px."""
    scene = load_scene(SCENES / "small.toml", overrides=[*QUICK_RUN, "particles.phi=0.72", f"run.frames={frames}"])
    truth = simulate(scene).truth
    path = folder / f"chain_{frames}.avi"
    with MovieWriter(path, tuple(reversed(scene.camera.sensor_px)), np.uint8, scene.camera.fps) as movie:
        render_movie(truth, scene, movie.write, with_crlb=False)
    return path, scene.diameter_px


LONG_MOVIE_FRAMES = 840
"""Movies longer than this are timed once, through ``grainpipe run`` with D given only."""
FIRST_RUN = "grainpipe run, D estimated, the first run after installing (numba's cache empty)"
"""The chain's row for the one-second movie run with nothing compiled yet: the kernels' compilation is a user's
first wait, once after installing."""


def bench_chain(repeats: int, lengths: Sequence[int], grainpipe: Sequence[str]) -> list[Table]:
    """The chain as a user runs it: whole commands, start-up included, on the camera's movies of each length.

    ``grainpipe run`` (detect → link → metrics in one process), with D given and estimated, and the three commands
    one after the other, against the raw decode of the same file in this process (the anchor) and the camera's
    840 frames/s; with each command's peak memory (movies longer than :data:`LONG_MOVIE_FRAMES`: ``grainpipe run``
    with D given, once), and the one-second movie's first run after installing (:data:`FIRST_RUN`). ``grainpipe`` is
    the command line to time (another install's ``grainpipe`` executable, to compare)."""
    start_rows = []
    for label, arguments in (("grainpipe --help", ["--help"]), ("grainpipe detect --help", ["detect", "--help"])):
        runs = [timed_command([*grainpipe, *arguments]) for _ in range(repeats)]
        start_rows.append({"command": label, "seconds": statistics.median(run[0] for run in runs)})
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        base = Path(folder)
        parts = None
        for frames in lengths:
            movie, diameter = chain_movie(frames, base)
            if frames == min(lengths, key=lambda n: abs(n - 840)):
                parts = _chain_parts(repeats, movie, diameter, frames)
            run_file = base / "run.h5"
            decode = statistics.median(reader_rate(movie) for _ in range(repeats))
            given = ["--diameter-px", f"{diameter}"]
            commands = {
                "grainpipe run, D given": [[*grainpipe, "run", str(movie), "-o", str(run_file), "--quiet", *given]],
                "grainpipe run, D estimated": [[*grainpipe, "run", str(movie), "-o", str(run_file), "--quiet"]],
                "detect, link, metrics (three commands), D given": [
                    [*grainpipe, "detect", str(movie), "-o", str(run_file), "--quiet", *given],
                    [*grainpipe, "link", str(run_file), "--quiet"],
                    [*grainpipe, "metrics", str(run_file), "--quiet"],
                ],
            }
            long = frames > LONG_MOVIE_FRAMES
            if long:
                # A long movie's run is timed once, D given: its wall time is tens of seconds, and noise hits it less.
                commands = {"grainpipe run, D given": commands["grainpipe run, D given"]}
            rows.append(
                {
                    "what": f"raw decode (anchor), {frames} frames",
                    "frames": frames,
                    "wall s": frames / decode,
                    "frames/s": decode,
                    "ratio to the camera": decode / 840.0,
                    "peak memory (MB)": np.nan,
                }
            )
            if not long and frames == min(lengths, key=lambda n: abs(n - 840)):
                commands[FIRST_RUN] = commands["grainpipe run, D estimated"]
            for label, steps in commands.items():
                walls, peaks = [], []
                for _ in range(1 if long else repeats):
                    run_file.unlink(missing_ok=True)
                    with tempfile.TemporaryDirectory() if label == FIRST_RUN else contextlib.nullcontext() as empty:
                        env = None if empty is None else {**os.environ, "NUMBA_CACHE_DIR": empty}
                        measured = [timed_command(step, env) for step in steps]
                    walls.append(sum(wall for wall, _ in measured))
                    peaks.append(max(peak for _, peak in measured))
                wall = statistics.median(walls)
                rows.append(
                    {
                        "what": f"{label}, {frames} frames",
                        "frames": frames,
                        "wall s": wall,
                        "frames/s": frames / wall,
                        "ratio to the camera": frames / wall / 840.0,
                        "peak memory (MB)": max(peaks),
                    }
                )
    chain = Table(
        "chain",
        f"The chain as a user runs it: the camera's movies (paper window, φ = 0.72, raw AVI), whole commands with "
        f"their start-up, on {os.cpu_count()} cores; median of {repeats}",
        pd.DataFrame(rows),
        note="The camera records 840 frames/s: a ratio of 1 keeps up with it. The goal is the one-second movie "
        "(840 frames) in at most 1.5 s and 840 frames/s on long movies. "
        + (
            "The commands timed are another installation's (--grainpipe)."
            if list(grainpipe) != [sys.executable, "-c", CLI_ENTRY]
            else "The commands timed are this installation's."
        ),
    )
    startup = Table("startup", f"Start-up: commands that do no work; median of {repeats}", pd.DataFrame(start_rows))
    return [chain, startup, parts]


def _chain_parts(repeats: int, movie: Path, diameter: float, frames: int) -> Table:
    """Where ``grainpipe run``'s time goes on the camera's movie of ``frames`` frames: the interpreter, the imports,
    and each step in this process (whose kernels are compiled and loaded already), D given."""
    python = [sys.executable, "-c"]
    config = build(MetricsConfig, read_toml(SCENES.parent / "metrics.toml"), source="metrics.toml")
    rows: dict[str, list[float]] = {}

    def add(label: str, seconds: float) -> None:
        rows.setdefault(label, []).append(seconds)

    with tempfile.TemporaryDirectory() as folder:
        for _ in range(repeats):
            bare = timed_command([*python, "pass"])[0]
            add("Python start-up", bare)
            add("imports of grainpipe run", timed_command([*python, "import pipeline.chain, pipeline.store"])[0] - bare)
            started = time.perf_counter()
            plan = plan_detection(movie, diameter_px=diameter, look_check=False)
            add("first-frame decisions (polarity, look, light, plate map)", time.perf_counter() - started)
            started = time.perf_counter()
            with plan.movie:
                table = pd.concat(list(plan.chunks()), ignore_index=True)
            label = f"detecting {frames} frames ({default_workers()} threads, decoding included)"
            add(label, time.perf_counter() - started)
            started = time.perf_counter()
            tracks = link_detections(table, diameter_px=diameter, fps=840.0)
            add(f"linking {frames} frames", time.perf_counter() - started)
            started = time.perf_counter()
            measure(tracks.table, diameter, tuple(plan.attrs["frame_px"]), config)
            add(f"measuring {frames} frames", time.perf_counter() - started)
            run_file = Path(folder) / "parts.h5"
            run_file.unlink(missing_ok=True)
            started = time.perf_counter()
            write_stage(run_file, "detections", {"detections": table}, attrs=plan.attrs)
            write_stage(run_file, "tracks", {"tracks": tracks.table}, attrs={})
            add("writing the run file", time.perf_counter() - started)
    data = pd.DataFrame([{"part": label, "seconds": statistics.median(values)} for label, values in rows.items()])
    data["share of the parts"] = data["seconds"] / data["seconds"].sum()
    return Table(
        "chain_parts",
        f"Where grainpipe run's time goes on the camera's {frames}-frame movie, D given; median of {repeats}",
        data,
        note="The steps are timed in one process whose compiled kernels are already loaded; a new process also loads "
        "them from Numba's cache, the difference between the sum here and the chain's wall time above.",
        formats={"share of the parts": ".3f"},
    )


STAGES = ("simulate", "render", "detect", "link", "metrics", "chain", "memory", "hard")


HARD_SCENES = (
    "dense",
    "lattice",
    "edge",
    "out_of_plane",
    "dim",
    "overexposed",
    "full_exposure",
    "all_effects",
    "sixteen_bit",
    "polydisperse",
)
"""The hard scenes of ``configs/scenes/hard/``, in the report's order."""
HARD_METHODS = ("fast", "accurate")
"""The methods each hard scene is also detected with, D given, for the best one's figure beside the default's."""
CORE_MEASURES = ("psi6", "gamma_m", "gamma_cage", "g_contact", "frac_a", "frac_b", "frac_c", "bond_length")


def hard_scene(name: str, frames: int) -> tuple[Scene, pd.DataFrame, list[np.ndarray]]:
    """A hard scene's truth (with its CRLB) and frames, rendered in memory."""
    scene = load_scene(SCENES / "hard" / f"{name}.toml", overrides=[*QUICK_RUN, f"run.frames={frames}"])
    images: list[np.ndarray] = []
    truth = render_movie(simulate(scene).truth, scene, images.append)
    return scene, truth, images


def hard_row(scene: Scene, truth: pd.DataFrame, images: list[np.ndarray], method: str | None) -> dict[str, Any]:
    """One hard scene detected by the default (``method`` None: nothing given, as a user first runs it) or by a
    method with D given: the figures against the truth, or the refusal; the default's run goes on through linking
    and measuring, and says whether every table came out finite."""
    given = {} if method is None else {"method": method, "diameter_px": scene.diameter_px}
    row: dict[str, Any] = {"scene": scene.name, "run": "default" if method is None else f"{method}, D given"}
    started = time.perf_counter()
    try:
        found = detect_movie(ArrayMovie(images, fps=scene.camera.fps), **given)
    except InputError as error:
        return {**row, "method": "refused", "refusal": str(error)}
    elapsed = time.perf_counter() - started
    shape = images[0].shape
    result = figures(match(found.table, truth, scene.diameter_px, shape), scene.diameter_px, shape)
    row |= {
        "method": found.method,
        "D (px)": found.diameter_px,
        "recall": result["recall"],
        "precision": result["precision"],
        "σ/CRLB robust": max(
            result.get("sigma_over_crlb_robust_x", np.nan), result.get("sigma_over_crlb_robust_y", np.nan)
        ),
        "σ/CRLB RMS": max(result.get("sigma_over_crlb_rms_x", np.nan), result.get("sigma_over_crlb_rms_y", np.nan)),
        "ms per frame": 1e3 * elapsed / len(images),
        "usable": bool(found.attrs.get("quality_usable", True)),
    }
    if method is None:
        tracks = link_detections(found)
        # The Lindemann ratios of a short movie: segments of half its frames, the cage lag a quarter.
        lag = {"min_track_frames": max(2, len(images) // 2), "cage_lag_frames": max(1, len(images) // 4)}
        config = build(MetricsConfig, {**stage_settings("metrics"), **lag}, source="metrics.toml")
        measures = measure(tracks.table, found.diameter_px, shape[::-1], config).movie_metrics
        tables = [found.table[["x", "y", "ep"]].to_numpy(), tracks.table[["x", "y"]].to_numpy()]
        row["chain finite"] = bool(
            all(np.isfinite(table).all() for table in tables)
            and np.isfinite(measures[list(CORE_MEASURES)]).all(axis=None)
        )
    return row


def bench_hard(frames: int) -> list[Table]:
    """Each hard scene (``configs/scenes/hard/``) through the default as a user first runs it (nothing given) and
    through every method with D given, against the truth and its CRLB; the default's detections on through linking
    and measuring."""
    rows = []
    for name in HARD_SCENES:
        scene, truth, images = hard_scene(name, frames)
        rows.append(hard_row(scene, truth, images, None))
        rows.extend(hard_row(scene, truth, images, method) for method in HARD_METHODS)
    table = pd.DataFrame(rows)
    best = []
    for name, part in table.groupby("scene", sort=False):
        fitted = part[part["method"] != "refused"].dropna(subset=["σ/CRLB RMS"])
        good = fitted[fitted["recall"] >= 0.999]
        pick = (good if len(good) else fitted).sort_values("σ/CRLB RMS").iloc[0] if len(fitted) else None
        default = part.iloc[0]
        best.append(
            {
                "scene": name,
                "default": default["method"],
                "default recall": default.get("recall", np.nan),
                "default σ/CRLB RMS": default.get("σ/CRLB RMS", np.nan),
                "best": pick["run"] if pick is not None else "none",
                "best recall": pick["recall"] if pick is not None else np.nan,
                "best σ/CRLB RMS": pick["σ/CRLB RMS"] if pick is not None else np.nan,
            }
        )
    note = (
        "σ/CRLB is the larger of the two axes', over the spheres at least D/2 inside the frame; 'default' is "
        "grainpipe detect with nothing given (D estimated, the method decided from the first frame), the others "
        "have D given. 'chain finite': the default's detections, tracks and the movie's measures hold no NaN or inf."
    )
    return [
        Table("hard", f"The hard scenes, {frames} frames each: every run against the truth", table, note=note),
        Table(
            "hard_best",
            "The hard scenes: the default against the best run (recall ≥ 99.9 % first, then the smallest σ/CRLB RMS)",
            pd.DataFrame(best),
        ),
    ]


def bench_memory(lengths: Sequence[int]) -> list[Table]:
    """Peak memory of detect → link → metrics against the movie's length: the lattice movie of
    :mod:`synthetic.long_movie`, rendered as it is read (never stored), streamed through the chain
    (:func:`pipeline.chain.run_into`) in a process of its own, once per length."""
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        run_file = Path(folder) / "run.h5"
        for frames in lengths:
            run_file.unlink(missing_ok=True)
            wall, peak = timed_command([sys.executable, "-m", "synthetic.long_movie", str(frames), str(run_file)])
            rows.append(
                {
                    "frames": frames,
                    "wall s": wall,
                    "frames/s": frames / wall,
                    "peak memory (MB)": peak,
                    "run file (MB)": run_file.stat().st_size / 1e6,
                }
            )
    table = pd.DataFrame(rows)
    shortest = table["peak memory (MB)"].iloc[0]
    table["peak / shortest's"] = table["peak memory (MB)"] / shortest
    scene = long_movie.memory_scene()
    return [
        Table(
            "memory",
            f"Peak memory against length: a lattice movie ({scene.camera.sensor_px[0]} × {scene.camera.sensor_px[1]} "
            f"px, D = {scene.diameter_px:.1f} px, about {len(long_movie.lattice_sites(scene, 0.75))} spheres) "
            "rendered as it is read, through detect → link → metrics streamed into one run file; one run per length",
            table,
            note="Each stage writes its table chunk by chunk and the next reads it back frame by frame; the measures "
            "keep only running sums, the open track segments and the cage lag's frames. The peak is the process's "
            "VmHWM, start-up and libraries included; the run file grows with the movie, memory does not.",
        )
    ]


@dataclass(frozen=True)
class BenchSize:
    """How much each stage's benchmark measures: the full report, or the quick one (``--quick``)."""

    repeats: int
    steps: int
    simulated_frames: int
    rendered_frames: int
    detected_frames: int
    accuracy_frames: int
    accuracy_phis: tuple[float, ...]
    linked_frames: int
    measured_frames: int
    error_frames: int
    settled_errors: bool
    chain_lengths: tuple[int, ...]
    chain_repeats: int
    memory_lengths: tuple[int, ...]
    hard_frames: int


FULL = BenchSize(
    3, 200, 84, 84, 840, 40, (0.50, 0.72, 0.80), 84, 84, 840, True, (84, 840, 8400), 3, (1_000, 10_000, 100_000), 40
)
QUICK = BenchSize(2, 50, 12, 20, 42, 6, (0.72,), 16, 24, 168, False, (840,), 1, (1_000, 4_000), 6)


def stage_tables(stage: str, size: BenchSize, grainpipe: Sequence[str]) -> list[Table]:
    """The tables of one stage's benchmark at ``size``."""
    if stage == "simulate":
        return bench_simulate(size.repeats, size.steps, size.simulated_frames)
    if stage == "render":
        return bench_render(size.repeats, size.rendered_frames)
    if stage == "detect":
        return bench_detect(size.repeats, size.detected_frames, size.accuracy_frames, size.accuracy_phis, grainpipe)
    if stage == "link":
        return bench_link(size.repeats, size.linked_frames)
    if stage == "metrics":
        return bench_metrics(size.repeats, size.measured_frames, size.error_frames, size.settled_errors)
    if stage == "memory":
        return bench_memory(size.memory_lengths)
    if stage == "hard":
        return bench_hard(size.hard_frames)
    return bench_chain(size.chain_repeats, size.chain_lengths, grainpipe)


def run_bench(args: argparse.Namespace) -> int:
    """``grainpipe bench`` (its arguments: :mod:`synthetic.commands`)."""
    folder = Path(args.output)
    if folder.exists() and not folder.is_dir():
        raise InputError(folder, "is a file; give a folder for the report")
    if args.compare and not (Path(args.compare) / "REPORT.md").is_file():
        raise InputError(args.compare, "holds no benchmark report (REPORT.md) to compare with")
    size = QUICK if args.quick else FULL
    if args.repeats is not None:
        if args.repeats < 1:
            raise InputError("--repeats", f"must be at least 1, not {args.repeats}")
        size = dataclasses.replace(size, repeats=args.repeats, chain_repeats=args.repeats)
    grainpipe = shlex.split(args.grainpipe) if args.grainpipe else [sys.executable, "-c", CLI_ENTRY]
    stages = args.stages or list(STAGES)
    unknown = [stage for stage in stages if stage not in STAGES]
    if unknown:
        raise InputError(unknown[0], f"is not a stage to measure ({', '.join(STAGES)})")
    folder.mkdir(parents=True, exist_ok=True)
    sections = []
    started = time.perf_counter()
    for stage in stages:
        stage_started = time.perf_counter()
        sections.append((stage, stage_tables(stage, size, grainpipe)))
        if not args.quiet:
            print(f"bench {stage}: {time.perf_counter() - stage_started:.0f} s", file=sys.stderr)
    heading = (
        f"grainpipe {__version__} benchmark report ({'quick' if args.quick else 'full'}): {os.cpu_count()} cores, "
        f"{platform.python_implementation()} {platform.python_version()}, {time.strftime('%Y-%m-%d')}, "
        f"{time.perf_counter() - started:.0f} s"
    )
    written = write_report(folder, heading, sections)
    if not args.quiet:
        print(f"wrote {len(written)} files to {folder}: {folder / 'REPORT.md'}")
    if args.compare:
        lines = compare(folder, Path(args.compare))
        with atomic_file(folder / "COMPARE.md") as temporary:
            text = [f"# Each figure of this report as a ratio to the one in {args.compare}", ""]
            Path(temporary).write_text("\n".join([*text, *(f"- {line}" for line in lines)]) + "\n", encoding="utf-8")
        for line in lines:
            print(line)
    return 0


CLI_ENTRY = "from pipeline.cli import entry; entry()"
"""What the ``grainpipe`` console script runs: the chain is timed through it, start-up included."""
