"""The synthetic side's subcommands, registered with the ``grainpipe`` CLI through the ``grainpipe.commands`` entry
points: ``simulate``, ``render``, ``validate``, ``bench`` and ``sweep``.

This module holds only their arguments; each handler is imported from its own module when the subcommand runs
(:class:`pipeline.command.Command`), so that listing the commands imports neither pymunk nor SciPy.
"""

from __future__ import annotations

import argparse

from pipeline.command import Command


def _add_simulate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scene",
        metavar="SCENE.toml",
        help="scene file, or the name of a scene shipped with grainpipe (paper, small, backlit)",
    )
    parser.add_argument("-o", "--output", required=True, metavar="TRUTH.h5", help="run file to write")
    parser.add_argument("--phi", type=float, help="filling fraction φ = N (D/2R)² (overrides particles.phi)")
    parser.add_argument("--frames", type=int, help="frames to record (overrides run.frames)")
    parser.add_argument("--seed", type=int, help="random seed (overrides seed)")


def _add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("truth", metavar="TRUTH.h5", help="run file written by grainpipe simulate")
    parser.add_argument("-o", "--output", required=True, metavar="MOVIE", help="MOVIE.avi, MOVIE.tif or MOVIE.h5")
    parser.add_argument("--codec", default="raw", help="AVI codec: raw (default) and ffv1 are lossless, mjpg is lossy")
    parser.add_argument(
        "--no-crlb", action="store_true", help="skip the Cramér–Rao bounds (about 2.5x faster; truth gets no crlb_*)"
    )


def _add_validate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN.h5", help="run file with detections (and tracks)")
    parser.add_argument("--truth", metavar="TRUTH.h5", help="run file with the ground truth (default: RUN.h5 itself)")


def _add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sweep", metavar="SWEEP.toml", help="sweep file (e.g. configs/sweeps/quick.toml, or 'quick')")
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="folder for the run files and results")
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="N", help="local worker processes (default: one per core; 0: in this process)"
    )
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="an existing Dask cluster's scheduler, e.g. tcp://host:8786"
    )
    parser.add_argument("--resume", action="store_true", help="skip the movies whose run files are complete")
    parser.add_argument("--replicates", type=int, default=400, help="bootstrap replicates of the phase points")


def _add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "stages",
        nargs="*",
        metavar="STAGE",
        help="stages to measure: simulate, render, detect, link, metrics, chain, memory, hard (default: all)",
    )
    parser.add_argument(
        "-o", "--output", required=True, metavar="DIR", help="folder for REPORT.md, a CSV per table and the plots"
    )
    parser.add_argument("--quick", action="store_true", help="a smaller run of every table (minutes, not tens)")
    parser.add_argument(
        "--compare",
        metavar="EARLIER",
        help="an earlier report: each figure's ratio to it, printed and kept in COMPARE.md",
    )
    parser.add_argument("--repeats", type=int, help="interleaved repeats; medians are reported (default 3, quick 2)")
    parser.add_argument(
        "--grainpipe",
        metavar="COMMAND",
        help="the grainpipe command line the chain is timed with (default: this installation's)",
    )


SIMULATE = Command(
    "simulate",
    "simulate the driven layer of a scene with pymunk and write its ground truth",
    _add_simulate_arguments,
    "synthetic.cli:run_simulate",
)
RENDER = Command(
    "render",
    "render the movie of a simulated scene with only the effects it names; add the CRLB to its truth (the truth "
    "file then records this camera and its effects, and a later render starts from them)",
    _add_render_arguments,
    "synthetic.cli:run_render",
)
VALIDATE = Command(
    "validate",
    "compare detections and tracks with the ground truth: recall, precision, error against the Cramér–Rao bound, "
    "pixel locking, link errors, structure measures",
    _add_validate_arguments,
    "synthetic.validate:run_validate",
    takes_config=False,
)
BENCH = Command(
    "bench",
    "measure what accuracy costs in time (medians, as ratios to an anchor timed in the same run)",
    _add_bench_arguments,
    "synthetic.bench:run_bench",
    takes_config=False,
)
SWEEP = Command(
    "sweep",
    "a whole φ sweep (synthetic or recorded) through every stage on Dask, then its φ-curve and phase points",
    _add_sweep_arguments,
    "synthetic.sweep:run_sweep_command",
    takes_config=False,
)
