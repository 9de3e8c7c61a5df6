"""Benchmarks: what accuracy costs in time, as ratios to an anchor measured in the same run (``grainpipe bench``).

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
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.cli import Command
from pipeline.errors import InputError
from synthetic.scene import Scene, load_scene
from synthetic.simulate import DrivenLayer, pair_overlaps, simulate, start_layer

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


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


def _add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["simulate"], help="which stage to measure")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats; medians are reported (default 5)")
    parser.add_argument("--steps", type=int, default=200, help="physics steps per timing (default 200)")
    parser.add_argument("--frames", type=int, default=84, help="frames recorded per overlap run (default 84)")
    parser.add_argument("-o", "--output", metavar="FILE.md", help="also write the report to this file")


def _run_bench(args: argparse.Namespace) -> int:
    for name in ("repeats", "steps", "frames"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name}", "must be at least 1")
    report = bench_simulate(args.repeats, args.steps, args.frames, args.config, args.overrides)
    print(report, end="")
    if args.output:
        Path(args.output).write_text(report, encoding="utf-8")
    return 0


BENCH = Command(
    "bench",
    "measure what accuracy costs in time (medians, as ratios to an anchor timed in the same run)",
    _add_bench_arguments,
    _run_bench,
)
