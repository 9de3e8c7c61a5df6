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


def _lattice_frame(peak: float, plate: float, noise: float, seed: int = 0) -> np.ndarray:
    """A 256 × 256 uint8 frame of bright disks (D = 20 px) on a triangular lattice, Gaussian pixel noise, clipped."""
    yy, xx = np.mgrid[0:256, 0:256]
    image = np.full((256, 256), plate, float)
    for row in range(12):
        for column in range(12):
            x, y = 22.0 * column + 11.0 * (row % 2) + 12.0, 19.05 * row + 12.0
            image += (peak - plate) / (1 + np.exp(2 * (np.hypot(xx - x, yy - y) - 10) / 1.5))
    image += np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def test_a_dim_frame_is_told_by_its_contrast_over_the_noise_and_a_bright_one_is_not():
    from pipeline.detect.quality import light_contrast, too_dim

    assert light_contrast(_lattice_frame(200.0, 40.0, 4.0)) > 20
    assert too_dim(_lattice_frame(200.0, 40.0, 4.0)) is None
    dim = _lattice_frame(6.0, 4.0, 1.0)
    assert light_contrast(dim) < 4 and "times it, under the 4 that the methods finding each sphere" in too_dim(dim)


def test_a_method_that_cannot_find_dim_spheres_is_refused_and_the_one_that_can_is_named(tmp_path, capsys):
    path = tmp_path / "dim.tif"
    tifffile.imwrite(path, np.stack([_lattice_frame(6.0, 4.0, 1.0, seed) for seed in range(2)]))
    target = tmp_path / "run.h5"
    assert main(["detect", str(path), "-o", str(target), "--method", "fast", "--diameter-px", "20"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "give --method accurate" in lines[0]
    assert not target.exists()


@pytest.mark.parametrize("name", ["uniform noise", "gaussian noise"])
def test_noise_fitted_as_spheres_by_the_whole_frames_model_is_refused_by_its_contrast(
    nothing_movies, name, tmp_path, capsys
):
    # Noise maxima taken for spheres stand out of the plate between them by one or two standard errors of their
    # middles' mean: a layer's by tens (the dim hard scene's 34).
    path = nothing_movies[name]
    target = tmp_path / "run.h5"
    assert main(["detect", str(path), "-o", str(target), "--method", "accurate", "--diameter-px", "20"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "standard errors" in lines[0], lines
    assert not target.exists()


def test_a_frame_saturated_flat_is_told_and_its_clipped_pixels_are_left_out_of_the_noise():
    from pipeline.detect.look import pixel_noise
    from pipeline.detect.quality import too_dim, too_saturated, unsaturated

    clipped = _lattice_frame(600.0, 40.0, 3.0)
    valid = unsaturated(clipped)
    assert 0.2 < 1 - valid.mean() < 0.9
    assert "pixels are saturated (at 255)" in too_saturated(clipped) and too_dim(clipped) is None
    assert pixel_noise(clipped) < 0.5 < pixel_noise(clipped, valid)  # the clipped plateaus show no noise
    assert too_saturated(_lattice_frame(200.0, 40.0, 4.0)) is None
    assert unsaturated(clipped.astype(np.float32)) is None


def test_a_tiff_stack_runs_with_the_frame_rate_given(tmp_path, capsys):
    frames = np.stack([_lattice_frame(200.0, 40.0, 4.0, seed) for seed in range(3)])
    tifffile.imwrite(tmp_path / "movie.tif", frames, photometric="minisblack")
    run = ["run", str(tmp_path / "movie.tif"), "-o", str(tmp_path / "run.h5"), "--diameter-px", "20", "--quiet"]
    assert main(run) == 2
    assert "give --search-range PX, or --diameter-px and --fps" in capsys.readouterr().err
    assert main([*run, "--fps", "840", "--set", "metrics.min_track_frames=2"]) == 0
    stored = open_run(tmp_path / "run.h5")
    # Each of the 132 spheres wholly inside is one track through the three frames (of the lattice's 144, six are cut in
    # half by the right edge and six lie R beyond it, their half-level tail found in some frames).
    tracks = stored.table("tracks")
    inside = tracks[tracks.groupby("particle").x.transform("max") < 255 - 10]
    assert stored.attrs["fps"] == 840.0
    assert inside.particle.nunique() == 132 and (inside.groupby("particle").size() == 3).all()
