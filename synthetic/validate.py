"""Validation of the analysis against ground truth: ``grainpipe validate RUN.h5 --truth TRUTH.h5``.

Detections are matched to the truth of the same frame: each true sphere takes the nearest detection within D/2, and
a detection claimed twice goes to the nearer sphere. Figures count the spheres whose centre lies at least D/2 inside
the frame (the others are partly outside it):

* recall (true spheres matched) and precision (detections that match a true sphere);
* per axis: bias (mean error), RMS error, the error's width in units of each sphere's CRLB, σ / CRLB, robust (the
  standard deviation of a normal distribution of the same median absolute deviation: 1.4826 × MAD of error / CRLB)
  and RMS (√mean((error / CRLB)²), which the tail of large errors raises), both 1 for an efficient estimator; the
  calibration of ``ep``: the robust standard deviation of error / ``ep`` over
  the spheres (1 when each sphere's ``ep`` is its standard error), with the fraction of spheres whose error exceeds
  5 ``ep`` (6 × 10⁻⁷ for normal errors), the tail that a robust width does not show;
* pixel locking: a χ² test that the fractional parts of the detected positions are uniform (10 bins).

Tracks are matched to the truth the same way (their rows carry the detected positions), and each true sphere's
sequence of matched frames is compared with the track ids it was given (:func:`link_figures`): correct and broken
links, wrong links (a track that jumps from one sphere to another) and swaps among them, and gaps of up to
``memory`` frames (a sphere not matched in between) re-joined into one track.

The structure measures (:func:`pipeline.metrics.measure`) are computed from the truth and from the tracks of the same
frames, with the run's recorded metrics configuration (or the defaults), and their differences reported
(:func:`metric_differences`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from scipy.stats import chisquare

from pipeline.config import build, parse_toml, stage_settings
from pipeline.errors import InputError
from pipeline.metrics import MetricsConfig, MovieResult, Window, measure
from pipeline.store import open_run

ROBUST_SIGMA = 1.4826
"""The standard deviation of a normal distribution in units of its median absolute deviation."""


@dataclass(frozen=True)
class Matches:
    """Matched pairs of one validation: truth rows and detection rows, aligned."""

    truth: pd.DataFrame
    detections: pd.DataFrame
    true_inside: int
    detected_inside: int


def _inside(table: pd.DataFrame, margin: float, shape: tuple[int, int]) -> np.ndarray:
    """Rows whose centre lies at least ``margin`` px inside a frame of ``shape`` (height, width)."""
    height, width = shape
    x, y = table.x.to_numpy(), table.y.to_numpy()
    return (x >= margin) & (x <= width - 1 - margin) & (y >= margin) & (y <= height - 1 - margin)


def match(detections: pd.DataFrame, truth: pd.DataFrame, diameter_px: float, shape: tuple[int, int]) -> Matches:
    """Pair every true sphere with the nearest detection of its frame within D/2 (see the module's docstring)."""
    margin = diameter_px / 2.0

    pairs_truth, pairs_detected = [], []
    true_inside = int(_inside(truth, margin, shape).sum())
    detected_inside = int(_inside(detections, margin, shape).sum())
    by_frame = dict(tuple(detections.groupby("frame")))
    for frame, spheres in truth.groupby("frame"):
        found = by_frame.get(frame)
        if found is None or not len(found):
            continue
        distance, nearest = cKDTree(found[["x", "y"]].to_numpy()).query(
            spheres[["x", "y"]].to_numpy(), distance_upper_bound=margin
        )
        hit = np.isfinite(distance)
        order = np.argsort(distance[hit], kind="stable")
        chosen = nearest[hit][order]
        first = np.unique(chosen, return_index=True)[1]
        keep = order[first]
        pairs_truth.append(spheres.index.to_numpy()[np.flatnonzero(hit)[keep]])
        pairs_detected.append(found.index.to_numpy()[nearest[hit][keep]])
    truth_rows = truth.loc[np.concatenate(pairs_truth)] if pairs_truth else truth.iloc[:0]
    detected_rows = detections.loc[np.concatenate(pairs_detected)] if pairs_detected else detections.iloc[:0]
    return Matches(
        truth_rows.reset_index(drop=True), detected_rows.reset_index(drop=True), true_inside, detected_inside
    )


def figures(matches: Matches, diameter_px: float, shape: tuple[int, int]) -> dict[str, float]:
    """The validation figures of :func:`match`'s pairs, as a flat mapping."""
    margin = diameter_px / 2.0
    truth, found = matches.truth, matches.detections
    inside = _inside(truth, margin, shape)
    found_inside = _inside(found, margin, shape)
    result = {
        "recall": inside.sum() / max(matches.true_inside, 1),
        "precision": found_inside.sum() / max(matches.detected_inside, 1),
        "matched": float(inside.sum()),
    }
    for axis in ("x", "y"):
        error = (found[axis] - truth[axis]).to_numpy()[inside]
        result[f"bias_{axis}"] = float(error.mean()) if len(error) else np.nan
        result[f"rms_{axis}"] = float(np.sqrt(np.mean(error**2))) if len(error) else np.nan
        bound = f"crlb_{axis}"
        if bound in truth and len(error):
            scaled = error / truth[bound].to_numpy()[inside]
            spread = np.median(np.abs(scaled - np.median(scaled)))
            result[f"sigma_over_crlb_robust_{axis}"] = float(ROBUST_SIGMA * spread)
            result[f"sigma_over_crlb_rms_{axis}"] = float(np.sqrt(np.mean(scaled**2)))
        if "ep" in found and len(error):
            scaled = error / found.ep.to_numpy()[inside]
            result[f"error_over_ep_{axis}"] = float(ROBUST_SIGMA * np.median(np.abs(scaled - np.median(scaled))))
            result[f"error_beyond_5ep_{axis}"] = float(np.mean(np.abs(scaled) > 5.0))
        fraction = np.mod(found[axis].to_numpy()[inside], 1.0)
        counts = np.histogram(fraction, bins=10, range=(0.0, 1.0))[0]
        result[f"locking_p_{axis}"] = float(chisquare(counts).pvalue) if counts.sum() >= 50 else np.nan
    return result


def link_figures(
    tracks: pd.DataFrame, truth: pd.DataFrame, diameter_px: float, shape: tuple[int, int], memory: int
) -> dict[str, float]:
    """Link figures of a ``tracks`` table (``frame, particle, x, y``) against ``truth`` (``frame, particle, x, y``).

    Only matched rows whose sphere lies at least D/2 inside the frame count. A true link is a sphere matched in two
    consecutive frames; it is correct if both rows carry the same track id, broken otherwise. A wrong link is a track
    whose consecutive rows match different spheres; a swap is a pair of wrong links that exchange two spheres between
    the same frames. A gap is a sphere matched in frames f and f + g with 2 ≤ g ≤ memory + 1 and not in between; it is
    re-joined if both rows carry the same track id.
    """
    pairs = match(tracks, truth, diameter_px, shape)
    inside = _inside(pairs.truth, diameter_px / 2.0, shape)
    frame = pairs.truth.frame.to_numpy()[inside]
    sphere = pairs.truth.particle.to_numpy()[inside]
    track = pairs.detections.particle.to_numpy()[inside]

    order = np.lexsort((frame, sphere))
    f, s, k = frame[order], sphere[order], track[order]
    same_sphere, step, same_track = s[1:] == s[:-1], np.diff(f), k[1:] == k[:-1]
    true_links = same_sphere & (step == 1)
    gaps = same_sphere & (step >= 2) & (step <= memory + 1)

    order = np.lexsort((frame, track))
    f, s, k = frame[order], sphere[order], track[order]
    wrong = (k[1:] == k[:-1]) & (np.diff(f) == 1) & (s[1:] != s[:-1])
    jumps = set(zip(f[:-1][wrong].tolist(), s[:-1][wrong].tolist(), s[1:][wrong].tolist(), strict=True))
    swaps = sum((start, to, back) in jumps for start, back, to in jumps) // 2

    links = int(true_links.sum())
    correct = int((true_links & same_track).sum())
    return {
        "true_links": float(links),
        "correct_links": correct / max(links, 1),
        "broken_links": float(links - correct),
        "wrong_links": float(wrong.sum()),
        "swaps": float(swaps),
        "gaps": float(gaps.sum()),
        "gaps_rejoined": float((gaps & same_track).sum()) / max(int(gaps.sum()), 1),
    }


def metric_differences(truth: MovieResult, tracks: MovieResult, from_r: float = 1.1) -> dict[str, float]:
    """Tracks' measures minus the truth's: ψ6, class fractions, g(D); relative for the Lindemann ratios; the largest
    |Δg(r)| for r ≥ ``from_r`` D."""
    true, found = truth.movie_metrics.iloc[0], tracks.movie_metrics.iloc[0]
    result = {name: float(found[name] - true[name]) for name in ("psi6", "frac_a", "frac_b", "frac_c", "g_contact")}
    result = {f"delta_{name}": value for name, value in result.items()}
    for name in ("gamma_m", "gamma_cage"):
        result[f"relative_delta_{name}"] = float((found[name] - true[name]) / true[name])
    beyond = truth.gofr.r.to_numpy() >= from_r
    result[f"max_abs_delta_gofr_from_{from_r:g}D"] = float(
        np.nanmax(np.abs(tracks.gofr.g.to_numpy() - truth.gofr.g.to_numpy())[beyond])
    )
    return result


def _metrics_config(run) -> MetricsConfig:
    recorded = run.config("metrics")
    if recorded is not None:
        return build(MetricsConfig, parse_toml(recorded, run.path), source=run.path)
    return build(MetricsConfig, stage_settings("metrics"), source="metrics.toml")


def _print_figures(title: str, figures: dict[str, float]) -> None:
    print(f"  {title}:")
    for key, value in figures.items():
        print(f"    {key}: {value:.6g}")


def run_validate(args: argparse.Namespace) -> int:
    """``grainpipe validate`` (its arguments: :mod:`synthetic.commands`)."""
    run = open_run(args.run)
    if not run.has_table("detections") and not run.has_table("tracks"):
        raise InputError(args.run, "has no detections or tracks to validate (run grainpipe detect first)")
    truth_file = open_run(args.truth or args.run)
    if not truth_file.has_table("truth"):
        raise InputError(truth_file.path, "has no ground truth (write one with grainpipe simulate)")
    diameter = float(truth_file.attrs["diameter_px"])
    width, height = (int(v) for v in truth_file.attrs["sensor_px"])
    truth = truth_file.table("truth")
    print(f"validation of {args.run} against {truth_file.path}")
    if run.has_table("detections"):
        detections = run.table("detections")
        seen = truth[truth.frame.isin(detections.frame.unique())]
        result = figures(match(detections, seen, diameter, (height, width)), diameter, (height, width))
        _print_figures(f"detections ({detections.frame.nunique()} frames)", result)
    if run.has_table("tracks"):
        tracks = run.table("tracks")
        frames = np.arange(tracks.frame.min(), tracks.frame.max() + 1) if len(tracks) else []
        result = link_figures(
            tracks, truth[truth.frame.isin(frames)], diameter, (height, width), int(run.attrs.get("memory", 0))
        )
        _print_figures(f"tracks ({tracks.particle.nunique()} tracks)", result)
        if len(tracks):
            config = _metrics_config(run)
            window = Window.of_frame(width, height)
            phi = truth_file.attrs.get("phi")
            seen = truth[truth.frame.isin(frames)]
            try:
                differences = metric_differences(
                    measure(seen, diameter, window, config, phi), measure(tracks, diameter, window, config, phi)
                )
            except ValueError as error:
                raise InputError(args.run, str(error)) from None
            _print_figures("structure measures, tracks minus truth", differences)
    return 0
