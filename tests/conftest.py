"""Shared fixtures: the repository's scene files and simulations reused by several tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from synthetic.scene import Scene, load_scene
from synthetic.simulate import Simulation, simulate

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "configs" / "scenes"


QUICK_START = ("--set", "run.equilibration_min_s=0.02", "--set", "run.steady_tolerance=0.2")
"""CLI options that let a short test simulation stop equilibrating early (its statistics do not matter)."""


def simulate_truth(path: Path, frames: int, *options: str) -> Path:
    """Write a short truth file of the small cell with ``grainpipe simulate``; returns its path."""
    from pipeline.cli import main

    args = ["simulate", str(SCENES / "small.toml"), "-o", str(path), "--frames", str(frames), "--quiet"]
    assert main([*args, *QUICK_START, *options]) == 0
    return path


def small_scene(*overrides: str) -> Scene:
    return load_scene(SCENES / "small.toml", overrides=list(overrides))


@pytest.fixture(scope="session")
def dense_run() -> tuple[Scene, Simulation]:
    """The small cell at φ = 0.80, every sphere recorded for 0.1 s."""
    scene = small_scene("particles.phi=0.8", 'run.record="cell"', "run.frames=84")
    return scene, simulate(scene)


@pytest.fixture(scope="session")
def fluid_run() -> tuple[Scene, Simulation]:
    """The small cell at φ = 0.60, every sphere recorded for 0.2 s."""
    scene = small_scene("particles.phi=0.6", 'run.record="cell"', "run.frames=168")
    return scene, simulate(scene)


@pytest.fixture(scope="session")
def movie(tmp_path_factory) -> tuple[Path, Path]:
    """A 6-frame truth of the small cell and its rendered AVI (no CRLB), shared by the detection tests."""
    from pipeline.cli import main

    folder = tmp_path_factory.mktemp("detect")
    truth, avi = folder / "truth.h5", folder / "movie.avi"
    simulate_truth(truth, 6)
    assert main(["render", str(truth), "-o", str(avi), "--quiet", "--no-crlb"]) == 0
    return truth, avi


@pytest.fixture(scope="session")
def specular_movie(movie, tmp_path_factory) -> tuple[Path, Path]:
    """The truth of :func:`movie` (a copy, which the render records its camera in) and its AVI drawn with the
    specular look (no CRLB)."""
    from pipeline.cli import main

    folder = tmp_path_factory.mktemp("specular")
    truth, avi = folder / "truth.h5", folder / "specular.avi"
    shutil.copyfile(movie[0], truth)
    arguments = ["render", str(truth), "-o", str(avi), "--set", "camera.look=specular", "--no-crlb", "--quiet"]
    assert main(arguments) == 0
    return truth, avi
