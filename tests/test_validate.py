"""Validation against truth: matching, the figures on exactly known errors, and bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.store import write_stage
from synthetic.validate import figures, match

SHAPE = (200, 300)
D = 20.0


def truth_table(frames=3, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for frame in range(frames):
        grid = np.array([(x, y) for x in np.arange(15.0, 290.0, 25.0) for y in np.arange(15.0, 190.0, 25.0)])
        grid += rng.uniform(-2, 2, grid.shape)
        rows.append(
            pd.DataFrame(
                {
                    "frame": frame,
                    "particle": np.arange(len(grid)),
                    "x": grid[:, 0],
                    "y": grid[:, 1],
                    "crlb_x": 0.01,
                    "crlb_y": 0.02,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def test_known_offsets_give_exact_figures():
    truth = truth_table()
    detections = truth[["frame", "x", "y"]].copy()
    detections["x"] += 0.03
    detections["y"] -= 0.01
    detections["ep"] = 0.03
    result = figures(match(detections, truth, D, SHAPE), D, SHAPE)
    assert result["recall"] == 1.0 and result["precision"] == 1.0
    assert result["bias_x"] == pytest.approx(0.03) and result["bias_y"] == pytest.approx(-0.01)
    # Every error alike: the RMS is error / CRLB, the robust width (about the median) none.
    assert result["sigma_over_crlb_rms_x"] == pytest.approx(3.0)
    assert result["sigma_over_crlb_rms_y"] == pytest.approx(0.5)
    assert result["sigma_over_crlb_robust_x"] == pytest.approx(0.0, abs=1e-9)
    assert result["error_over_ep_x"] == pytest.approx(0.0) and result["error_beyond_5ep_x"] == 0.0  # errors all equal


def test_sigma_over_crlb_is_one_for_errors_at_the_bound():
    truth = truth_table(frames=40)
    rng = np.random.default_rng(5)
    detections = truth[["frame", "x", "y"]].copy()
    detections["x"] += truth.crlb_x * rng.normal(size=len(truth))
    detections["y"] += 2.0 * truth.crlb_y * rng.normal(size=len(truth))
    result = figures(match(detections, truth, D, SHAPE), D, SHAPE)
    for kind in ("robust", "rms"):
        assert result[f"sigma_over_crlb_{kind}_x"] == pytest.approx(1.0, rel=0.1)
        assert result[f"sigma_over_crlb_{kind}_y"] == pytest.approx(2.0, rel=0.1)


def test_ep_calibration_is_the_width_of_error_over_ep():
    truth = truth_table(frames=40)
    rng = np.random.default_rng(4)
    detections = truth[["frame", "x", "y"]].copy()
    detections["ep"] = rng.uniform(0.01, 0.05, len(truth))
    detections["x"] += 2.0 * detections.ep * rng.normal(size=len(truth))  # errors twice as large as ep says
    result = figures(match(detections, truth, D, SHAPE), D, SHAPE)
    assert result["error_over_ep_x"] == pytest.approx(2.0, rel=0.1)
    assert 0.005 < result["error_beyond_5ep_x"] < 0.03  # P(|z| > 2.5) = 1.2 %


def test_missing_and_spurious_detections_and_double_claims():
    truth = truth_table(frames=1)
    inside = (
        (truth.x >= D / 2) & (truth.x <= SHAPE[1] - 1 - D / 2) & (truth.y >= D / 2) & (truth.y <= SHAPE[0] - 1 - D / 2)
    )
    detections = truth[["frame", "x", "y"]].copy()
    dropped = detections[inside].index[:4]
    detections = detections.drop(dropped)
    spurious = pd.DataFrame({"frame": [0, 0], "x": [150.0, 151.0], "y": [27.5, 27.5]})  # between spheres
    twin = detections.iloc[[5]].assign(x=lambda t: t.x + 0.5)  # a second detection of one sphere
    detections = pd.concat([detections, spurious, twin], ignore_index=True)
    result = figures(match(detections, truth, D, SHAPE), D, SHAPE)
    assert result["recall"] == pytest.approx((inside.sum() - 4) / inside.sum())
    assert result["precision"] < 1.0 and result["bias_x"] == pytest.approx(0.0, abs=1e-12)


def test_validate_command_and_bad_input(tmp_path, capsys):
    run = tmp_path / "run.h5"
    truth = truth_table()
    write_stage(run, "truth", {"truth": truth}, attrs={"diameter_px": D, "sensor_px": [SHAPE[1], SHAPE[0]]})
    assert main(["validate", str(run)]) == 2
    assert "has no detections" in capsys.readouterr().err
    write_stage(run, "detections", {"detections": truth[["frame", "x", "y"]].assign(ep=0.01)})
    assert main(["validate", str(run)]) == 0
    out = capsys.readouterr().out
    assert "recall: 1" in out and "precision: 1" in out
    other = tmp_path / "other.h5"
    write_stage(other, "detections", {"detections": truth[["frame", "x", "y"]]})
    assert main(["validate", str(other), "--truth", str(other)]) == 2
    assert "has no ground truth" in capsys.readouterr().err
