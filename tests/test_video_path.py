"""The whole video path against ground truth: simulate, render, detect, link, measure (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import build, read_toml
from pipeline.metrics import MetricsConfig, Window, measure
from pipeline.store import open_run, write_stage
from synthetic.validate import link_figures, metric_differences
from tests.conftest import ROOT, SCENES


@pytest.mark.slow
@pytest.mark.parametrize(("phi", "frames"), [(0.60, 300), (0.72, 850), (0.80, 300)])
def test_links_and_measures_from_video_match_the_truth(tmp_path, phi, frames):
    """The paper window at 840 Hz: links and the paper's measures from the movie agree with those from the truth;
    then, with 1 % of the detections dropped, memory re-joins the gaps."""
    run, movie = tmp_path / "run.h5", tmp_path / "movie.avi"
    simulate = ["simulate", str(SCENES / "small.toml"), "-o", str(run), "--phi", str(phi), "--frames", str(frames)]
    steps = (simulate, ["render", str(run), "-o", str(movie), "--no-crlb"], ["detect", str(movie), "-o", str(run)])
    for args in (*steps, ["link", str(run)]):
        assert main([*args, "--quiet"]) == 0
    stored = open_run(run)
    truth, tracks, diameter = stored.table("truth"), stored.table("tracks"), float(stored.attrs["diameter_px"])
    figures = link_figures(tracks, truth, diameter, (512, 512), memory=2)
    print(f"phi {phi}: {figures}")
    assert figures["correct_links"] >= 0.9995 and figures["swaps"] == 0
    if phi == 0.72:
        assert figures["true_links"] >= 1e5

    config = build(MetricsConfig, read_toml(ROOT / "configs" / "metrics.toml"), source="metrics.toml")
    window = Window.of_frame(512, 512)
    differences = metric_differences(
        measure(truth, diameter, window, config, phi), measure(tracks, diameter, window, config, phi)
    )
    print(f"phi {phi}: {differences}")
    assert abs(differences["delta_psi6"]) <= 0.01
    assert max(abs(differences[f"delta_frac_{name}"]) for name in "abc") <= 0.01
    assert abs(differences["relative_delta_gamma_m"]) <= 0.03
    assert differences["max_abs_delta_gofr_from_1.1D"] <= 0.05

    detections = stored.table("detections")
    rng = np.random.default_rng(9)
    dropped = detections.drop(index=rng.choice(len(detections), len(detections) // 100, replace=False))
    write_stage(run, "detections", {"detections": dropped.reset_index(drop=True)})
    assert main(["link", str(run), "--quiet", "--memory", "2"]) == 0
    figures = link_figures(open_run(run).table("tracks"), truth, diameter, (512, 512), memory=2)
    print(f"phi {phi}, 1 % dropped: {figures}")
    assert figures["gaps"] >= 0.005 * figures["true_links"] and figures["gaps_rejoined"] >= 0.99
