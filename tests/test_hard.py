"""The hard scenes (``configs/scenes/hard/``) through the whole command line as a user runs it — simulate, render,
``grainpipe run`` with nothing given — each to the accuracy recorded for it (the bench's ``hard`` table measures the
same on 40 frames), every table finite; and the overexposed camera refused in one line that says what to do, then
run with the D and by the method it names."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.store import open_run
from synthetic.validate import figures, match
from tests.conftest import QUICK_START, ROOT

HARD = ROOT / "configs" / "scenes" / "hard"
FRAMES = 12
CORE_MEASURES = ("psi6", "gamma_m", "gamma_cage", "g_contact", "frac_a", "frac_b", "frac_c", "bond_length")
SHORT_MOVIE = ("--set", "metrics.min_track_frames=8", "--set", "metrics.cage_lag_frames=4")
"""The Lindemann ratios of a movie of :data:`FRAMES` frames (their defaults need 50 and 85)."""

RECORDED = {
    # scene: (recall at least, precision at least, σ/CRLB robust at most, σ/CRLB RMS at most), the larger axis's
    "dense": (0.999, 0.999, 6.0, 9.0),
    "dim": (0.999, 0.999, 1.5, 1.5),
    "lattice": (0.999, 0.999, 2.0, 5.5),
    "edge": (0.999, 0.999, 5.0, 7.5),
    "out_of_plane": (0.90, 0.98, 45.0, 500.0),
    "full_exposure": (0.999, 0.999, 4.5, 7.0),
    "all_effects": (0.99, 0.99, 250.0, 300.0),
    "sixteen_bit": (0.999, 0.999, 2.0, 8.0),
    "polydisperse": (0.99, 0.99, 4.5, 250.0),
}
"""What the default reaches on each hard scene, with a margin over the figure measured: a regression guard, not a
goal (the bench report's ``hard_best`` table puts each beside the best method's)."""
REFUSED = {
    "overexposed": (
        "pixels are saturated (at 255): the spheres are clipped flat and their gaps closed, so D cannot be told from "
        "them: give --diameter-px D, and the spheres are fitted with the model of the whole frame, which leaves out "
        "the clipped pixels it explains (--method accurate, chosen for such frames)"
    ),
}


def _movie(name: str, folder) -> tuple:
    """Simulate and render a hard scene as a user would; the truth file and the movie."""
    truth, movie = folder / "truth.h5", folder / ("movie.tif" if name == "sixteen_bit" else "movie.avi")
    args = ["simulate", str(HARD / f"{name}.toml"), "-o", str(truth), "--frames", str(FRAMES), "--quiet"]
    assert main([*args, *QUICK_START]) == 0
    assert main(["render", str(truth), "-o", str(movie), "--quiet"]) == 0
    return truth, movie


def _scored(run_file, truth_file) -> dict[str, float]:
    run, truth = open_run(run_file), open_run(truth_file)
    detections = run.table("detections")
    shape = tuple(int(value) for value in run.attrs["frame_px"][::-1])
    diameter = float(truth.attrs["diameter_px"])
    result = figures(match(detections, truth.table("truth"), diameter, shape), diameter, shape)
    finite = [detections[["x", "y", "ep"]].to_numpy(), run.table("tracks")[["x", "y"]].to_numpy()]
    finite.append(run.table("movie_metrics")[list(CORE_MEASURES)].to_numpy())
    result["finite"] = all(np.isfinite(values).all() for values in finite)
    for kind in ("robust", "rms"):
        result[kind] = max(result[f"sigma_over_crlb_{kind}_x"], result[f"sigma_over_crlb_{kind}_y"])
    return result


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RECORDED))
def test_a_hard_scene_runs_through_with_its_recorded_accuracy(name, tmp_path):
    truth, movie = _movie(name, tmp_path)
    rate = ["--fps", "840"] if movie.suffix == ".tif" else []  # a TIFF stack does not record its frame rate
    assert main(["run", str(movie), "-o", str(tmp_path / "run.h5"), "--quiet", *rate, *SHORT_MOVIE]) == 0
    result = _scored(tmp_path / "run.h5", truth)
    recall, precision, robust, rms = RECORDED[name]
    assert result["finite"]
    assert result["recall"] >= recall and result["precision"] >= precision, result
    assert result["robust"] <= robust and result["rms"] <= rms, result
    print(name, {key: round(float(result[key]), 4) for key in ("recall", "precision", "robust", "rms")})


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REFUSED))
def test_an_overexposed_camera_is_refused_in_one_line_that_says_what_to_do(name, tmp_path, capsys):
    truth, movie = _movie(name, tmp_path)
    capsys.readouterr()
    assert main(["run", str(movie), "-o", str(tmp_path / "run.h5")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and error.startswith(f"grainpipe run: {movie}: frame 0:")
    assert REFUSED[name] in error
    assert not (tmp_path / "run.h5").exists()
    if name == "overexposed":
        diameter = f"{open_run(truth).attrs['diameter_px']:.4f}"
        given = ["--quiet", "--diameter-px", diameter, *SHORT_MOVIE]
        assert main(["run", str(movie), "-o", str(tmp_path / "run.h5"), *given]) == 0
        result = _scored(tmp_path / "run.h5", truth)
        assert open_run(tmp_path / "run.h5").attrs["detect_method"] == "accurate"
        assert result["finite"] and result["recall"] >= 0.999 and result["precision"] >= 0.999, result
        assert result["robust"] <= 1.5 and result["rms"] <= 2.0, result
        print(name, {key: round(float(result[key]), 4) for key in ("recall", "precision", "robust", "rms")})
