"""The synthetic side's subcommands, registered with the ``grainpipe`` CLI through the ``grainpipe.commands`` entry
points: ``simulate`` (and, in :mod:`synthetic.bench`, ``bench``)."""

from __future__ import annotations

import argparse
import functools
import time

from pipeline.cli import Command, output_path, progress
from pipeline.errors import InputError
from pipeline.store import file_fingerprint, write_stage
from synthetic.scene import load_scene
from synthetic.simulate import NotSteadyError, simulate


def _add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", metavar="SCENE.toml", help="scene file, e.g. configs/scenes/small.toml")
    parser.add_argument("-o", "--output", required=True, metavar="TRUTH.h5", help="run file to write")
    parser.add_argument("--phi", type=float, help="filling fraction φ = N (D/2R)² (overrides particles.phi)")
    parser.add_argument("--frames", type=int, help="frames to record (overrides run.frames)")
    parser.add_argument("--seed", type=int, help="random seed (overrides seed)")


def _run_simulate(args: argparse.Namespace) -> int:
    target = output_path(args.output)
    extra: dict = {}
    if args.phi is not None:
        extra.setdefault("particles", {})["phi"] = args.phi
    if args.frames is not None:
        extra.setdefault("run", {})["frames"] = args.frames
    if args.seed is not None:
        extra["seed"] = args.seed
    scene = load_scene(args.scene, args.config, args.overrides, extra)
    started = time.perf_counter()
    try:
        result = simulate(scene, progress=functools.partial(progress, quiet=args.quiet))
    except NotSteadyError as error:
        raise InputError(args.scene, str(error)) from None
    attrs = {**result.attrs, **file_fingerprint(args.scene), "scene_name": scene.name}
    write_stage(target, "truth", {"truth": result.truth}, attrs=attrs, config_toml=scene.to_toml())
    if not args.quiet:
        elapsed = time.perf_counter() - started
        print(
            f"simulated {scene.n_particles} spheres at φ = {scene.particles.phi:g} for {scene.run.frames} frames "
            f"(equilibrated in {result.equilibration_s:.3f} s, T = {result.attrs['granular_temperature_mm2_s2']:.0f} "
            f"(mm/s)²) in {elapsed:.1f} s; wrote {len(result.truth)} truth rows to {target}"
        )
    return 0


SIMULATE = Command(
    "simulate",
    "simulate the driven layer of a scene with pymunk and write its ground truth",
    _add_simulate_arguments,
    _run_simulate,
)
