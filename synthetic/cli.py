"""The handlers of ``grainpipe simulate`` and ``grainpipe render`` (their arguments: :mod:`synthetic.commands`)."""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

from pipeline.command import output_path
from pipeline.config import build, merge, parse_overrides, parse_toml, read_toml, to_mapping
from pipeline.errors import InputError
from pipeline.progress import progress
from pipeline.store import CONFIG_ATTR_PREFIX, RunFile, file_fingerprint, open_run, write_stage
from synthetic.movie import MovieWriter, check_movie_target
from synthetic.render import Camera, render_movie
from synthetic.scene import Scene, load_scene, scene_path
from synthetic.simulate import NotSteadyError, simulate

FIXED_BY_SIMULATION = (
    "seed",
    "cell",
    "particles",
    "drive",
    "run",
    "camera.fps",
    "camera.window_mm",
    "camera.center_mm",
    "effects.out_of_plane",
)
"""Scene keys that the truth already depends on: rendering cannot change them."""


def run_simulate(args: argparse.Namespace) -> int:
    """``grainpipe simulate`` (its arguments: :mod:`synthetic.commands`)."""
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
    attrs = {**result.attrs, **file_fingerprint(scene_path(args.scene)), "scene_name": scene.name}
    write_stage(target, "truth", {"truth": result.truth}, attrs=attrs, config_toml=scene.to_toml())
    if not args.quiet:
        elapsed = time.perf_counter() - started
        print(
            f"simulated {scene.n_particles} spheres at φ = {scene.particles.phi:g} for {scene.run.frames} frames "
            f"(equilibrated in {result.equilibration_s:.3f} s, T = {result.attrs['granular_temperature_mm2_s2']:.0f} "
            f"(mm/s)²) in {elapsed:.1f} s; wrote {len(result.truth)} truth rows to {target}"
        )
    return 0


def _lookup(mapping: dict, dotted: str) -> object:
    node: object = mapping
    for part in dotted.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def render_scene(run: RunFile, config: str | None, overrides: list[str]) -> Scene:
    """The scene a truth file was simulated with, with the camera, optics and effects changed as asked.

    Raises
    ------
    InputError
        If the file has no truth, or an override changes what the simulation fixed or is invalid.
    """
    truth_path = run.path
    if not run.has_table("truth") or run.config("truth") is None:
        raise InputError(truth_path, "has no ground truth to render (write one with grainpipe simulate)")
    recorded = parse_toml(run.config("truth"), truth_path)
    changes = merge(read_toml(config) if config else {}, parse_overrides(overrides))
    scene = build(Scene, merge(recorded, changes), source=truth_path)
    final = to_mapping(scene)
    for key in FIXED_BY_SIMULATION:
        if _lookup(final, key) != _lookup(recorded, key):
            raise InputError(truth_path, f"'{key}' is fixed by the simulation; simulate again to change it")
    return scene


def _rendered_attrs(run: RunFile, scene: Scene, target: Path, frames: int) -> dict:
    """The truth file's attributes once its movie is rendered: what the simulation recorded and the camera's."""
    kept = {key: value for key, value in run.attrs.items() if not key.startswith(CONFIG_ATTR_PREFIX)}
    kept.update(
        {
            "mm_per_px": scene.mm_per_px,
            "diameter_px": scene.diameter_px,
            "movie_path": str(target),
            "movie_frames": frames,
            "camera_look": scene.camera.look,
            "camera_bit_depth": scene.camera.bit_depth,
            "camera_gain_dn_per_e": scene.camera.gain_dn_per_e,
            "camera_exposure_s": scene.camera.exposure_s,
            "camera_supersample": scene.camera.supersample,
            "camera_effects": ",".join(name for name, on in to_mapping(scene.effects).items() if on),
        }
    )
    return kept


def run_render(args: argparse.Namespace) -> int:
    """``grainpipe render`` (its arguments: :mod:`synthetic.commands`)."""
    target = output_path(args.output)
    run = open_run(args.truth)
    scene = render_scene(run, args.config, args.overrides)
    camera_dtype = Camera.output_dtype(scene)
    check_movie_target(target, camera_dtype, args.codec)
    truth = run.table("truth")
    started = time.perf_counter()
    attrs = {
        "fps": scene.camera.fps,
        "mm_per_px": scene.mm_per_px,
        "diameter_px": scene.diameter_px,
        "bit_depth": scene.camera.bit_depth,
        "look": scene.camera.look,
    }
    with MovieWriter(
        target, tuple(reversed(scene.camera.sensor_px)), camera_dtype, scene.camera.fps, args.codec, attrs
    ) as movie:
        rendered = render_movie(
            truth,
            scene,
            movie.write,
            progress=functools.partial(progress, quiet=args.quiet),
            with_crlb=not args.no_crlb,
        )
    kept = _rendered_attrs(run, scene, target, movie.count)
    write_stage(args.truth, "truth", {"truth": rendered}, attrs=kept, config_toml=scene.to_toml())
    if not args.quiet:
        elapsed = time.perf_counter() - started
        summary = f"rendered {movie.count} frames ({scene.camera.look} look) to {target} in {elapsed:.1f} s"
        if not args.no_crlb:
            bound = rendered[["crlb_x", "crlb_y"]].median()
            summary += f"; median CRLB x {bound.crlb_x:.4f} px, y {bound.crlb_y:.4f} px"
        print(summary)
    return 0
