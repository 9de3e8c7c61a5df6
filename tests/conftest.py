"""Shared fixtures: the repository's scene files and simulations reused by several tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from synthetic.scene import Scene, load_scene
from synthetic.simulate import Simulation, simulate

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "configs" / "scenes"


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
