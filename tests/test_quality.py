"""Movies without a layer of spheres end in a clear refusal, or in a run marked unusable — never in a confident
table of garbage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile

from pipeline.cli import main
from pipeline.detect.config import DetectConfig
from pipeline.detect.quality import MIN_SPHERES_INSIDE, assess
from pipeline.store import open_run

REAL = Path(__file__).parent / "data" / "real"


def _config(**changes) -> DetectConfig:
    from pipeline.config import build, stage_settings

    return build(DetectConfig, {**stage_settings("detect"), "diameter_px": 20.0, **changes}, source="test")


@pytest.fixture(scope="module")
def nothing_movies(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("nothing")
    rng = np.random.default_rng(0)
    movies = {
        "uniform": np.full((3, 128, 128), 100, np.uint8),
        "uniform noise": rng.integers(0, 256, (3, 128, 128)).astype(np.uint8),
        "gaussian noise": np.clip(rng.normal(100, 10, (3, 128, 128)), 0, 255).astype(np.uint8),
    }
    paths = {}
    for name, frames in movies.items():
        paths[name] = folder / f"{name.replace(' ', '_')}.tif"
        tifffile.imwrite(paths[name], frames, photometric="minisblack")
    paths["bubbles (a real Phantom cine)"] = REAL / "cine_781.cine"
    paths["a laser spot (a real Phantom cine)"] = REAL / "cine_legacy.cine"
    return paths


NOTHING = [
    "uniform",
    "uniform noise",
    "gaussian noise",
    "bubbles (a real Phantom cine)",
    "a laser spot (a real Phantom cine)",
]


@pytest.mark.parametrize("name", NOTHING)
def test_a_movie_without_spheres_is_refused_in_one_line(nothing_movies, name, tmp_path, capsys):
    path = nothing_movies[name]
    target = tmp_path / "run.h5"
    assert main(["detect", str(path), "-o", str(target)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0]
    assert not target.exists()


def test_a_movie_kept_anyway_is_marked_unusable_and_kept_out_of_a_curve(tmp_path, capsys):
    target = tmp_path / "run.h5"
    path = REAL / "cine_781.cine"
    assert main(["detect", str(path), "-o", str(target), "--set", "refuse_unusable=false"]) == 0
    assert "no layer of spheres" in capsys.readouterr().err
    run = open_run(target)
    assert not bool(run.attrs["quality_usable"]) and "unexplained" in run.attrs["quality_problems"]
    assert main(["link", str(target), "--quiet"]) == 0
    assert main(["metrics", str(target), "--phi", "0.7", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["curve", str(target), "-o", str(tmp_path / "curve")]) == 2
    assert "marked unusable" in capsys.readouterr().err


def test_quality_counts_spheres_inside_and_judges_the_model_only_when_asked():
    yy, xx = np.mgrid[0:120, 0:160]
    centres = [(25.3 + 36 * i, 24.6 + 35 * j) for i in range(4) for j in range(3)]
    frame = np.random.default_rng(1).normal(20.0, 3.0, (120, 160)).astype(np.float32)
    for x, y in centres:
        frame += 200 / (1 + np.exp(2 * (np.hypot(xx - x, yy - y) - 10) / 1.5))
    table = np.array([[x, y, 0, 0, 0, 0, 0] for x, y in centres], dtype=float)
    quality = assess(frame, table, _config())
    assert quality.usable and quality.spheres_inside == 12
    assert quality.coverage == pytest.approx(12 * np.pi * 100 / (140 * 100))
    few = assess(frame, table[: MIN_SPHERES_INSIDE - 1], _config())
    assert not few.usable and f"{MIN_SPHERES_INSIDE - 1} spheres" in few.problems[0]
    # Light the model cannot explain (a second, unmodelled blob) is held against the default, not a named method.
    blotched = frame + 300 * np.exp(-((xx - 80) ** 2 + (yy - 60) ** 2) / 800.0).astype(np.float32)
    assert assess(blotched, table, _config(), judge_model=False).usable
