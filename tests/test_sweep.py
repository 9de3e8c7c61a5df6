"""Whole sweeps: the video path's φ-curve against the truth's, a LocalCluster against one process, resume, and bad
sweep files refused before any work."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.store import open_run

TINY = """scene = "small"
phi = [0.60, 0.80]
frames = 24
seed = 2
set = ["run.equilibration_min_s=0.05", "run.steady_tolerance=0.1"]
"""


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory) -> tuple[Path, Path]:
    """A two-movie synthetic sweep run in this process, and its folder."""
    folder = tmp_path_factory.mktemp("sweep")
    sweep = folder / "tiny.toml"
    sweep.write_text(TINY)
    assert (
        main(["sweep", str(sweep), "-o", str(folder / "out"), "--workers", "0", "--replicates", "10", "--quiet"]) == 0
    )
    return sweep, folder / "out"


def test_the_video_path_curve_matches_the_truth_and_the_layer_orders(tiny_sweep):
    _, out = tiny_sweep
    video, truth = pd.read_csv(out / "results" / "curve.csv"), pd.read_csv(out / "results" / "from_truth" / "curve.csv")
    assert video.phi.tolist() == [0.60, 0.80] == truth.phi.tolist()
    assert np.all(np.abs(video.psi6 - truth.psi6) <= 0.01)
    for name in ("frac_a", "frac_b", "frac_c"):
        assert np.all(np.abs(video[name] - truth[name]) <= 0.01), name
    assert video.psi6.iloc[0] < 0.3 and video.psi6.iloc[1] > 0.7
    assert (out / "results" / "phase_points.csv").is_file() and (out / "results" / "curve.h5").is_file()
    figures = {"lindemann", "gofr", "contact", "psi6", "zeta_map", "zeta_sections", "classes", "regimes"}
    drawn = {path.name for path in (out / "results" / "figures").iterdir()}
    assert drawn == {f"{name}.{kind}" for name in figures for kind in ("png", "pdf")}


def test_a_run_keeps_the_first_frame_its_centres_were_found_in(tiny_sweep):
    _, out = tiny_sweep
    run = open_run(out / "runs" / "phi_0.8000.h5")
    image, truth = run.image("first_frame"), run.table("truth")
    assert image.shape == (512, 512) and image.dtype == np.uint8 and run.attrs["first_frame_index"] == 0
    # the spheres of frame 0 are bright at their centres, the plate between them dark
    first = truth[(truth.frame == 0) & truth.x.between(1, 510) & truth.y.between(1, 510)]
    on_centres = image[first.y.round().astype(int), first.x.round().astype(int)]
    assert np.percentile(on_centres, 1) > 0.85 * np.percentile(image, 99) > 2 * np.percentile(image, 5)


@pytest.mark.slow
def test_a_local_cluster_gives_the_tables_one_process_gives(tiny_sweep, tmp_path):
    sweep, out = tiny_sweep
    assert main(["sweep", str(sweep), "-o", str(tmp_path), "--workers", "2", "--replicates", "10", "--quiet"]) == 0
    for run in sorted((out / "runs").iterdir()):
        one, other = open_run(run), open_run(tmp_path / "runs" / run.name)
        assert one.tables() == other.tables()
        for name in one.tables():
            assert one.table(name).equals(other.table(name)), (run.name, name)
    assert (
        pd.read_csv(out / "results" / "curve.csv")
        .drop(columns="movie")
        .equals(pd.read_csv(tmp_path / "results" / "curve.csv").drop(columns="movie"))
    )


def test_resume_redoes_only_the_movies_not_complete(tiny_sweep, tmp_path, capsys):
    import shutil

    sweep, out = tiny_sweep
    shutil.copytree(out / "runs", tmp_path / "runs")
    (tmp_path / "runs" / "phi_0.6000.h5").unlink()  # the fluid movie: the quicker of the two to redo
    kept = (tmp_path / "runs" / "phi_0.8000.h5").stat().st_mtime_ns
    status = main(["sweep", str(sweep), "-o", str(tmp_path), "--workers", "0", "--resume", "--replicates", "10"])
    said = capsys.readouterr().out
    assert status == 0 and "1 of 2 movies are complete; running 1" in said
    stages = [line.split(": ")[1].split(" (")[0] for line in said.splitlines() if line.startswith("phi_0.6000: ")]
    assert stages == ["simulate", "render", "detect", "link", "metrics", "truth", "done"]
    assert "phi_0.6000: done (1/1 movies done)" in said and "phi_0.8000" not in said
    assert (tmp_path / "runs" / "phi_0.8000.h5").stat().st_mtime_ns == kept
    redone, first = open_run(tmp_path / "runs" / "phi_0.6000.h5"), open_run(out / "runs" / "phi_0.6000.h5")
    assert redone.table("detections").equals(first.table("detections"))


def test_a_recorded_sweep_runs_each_movie_as_grainpipe_run_does(tmp_path, movie):
    _, avi = movie
    sweep, out = tmp_path / "lab.toml", tmp_path / "out"
    entries = "".join(f'[[movie]]\npath = "{avi.as_posix()}"\nphi = {phi}\n\n' for phi in (0.72, 0.70))
    sweep.write_text(entries + "[detect]\ndiameter_px = 40.65\n")
    assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "--replicates", "5", "--quiet"]) == 0
    alone = tmp_path / "alone.h5"
    assert main(["run", str(avi), "-o", str(alone), "--phi", "0.72", "--diameter-px", "40.65", "--quiet"]) == 0
    swept, alone = open_run(out / "runs" / "phi_0.7200.h5"), open_run(alone)
    assert swept.tables() == alone.tables()
    for name in alone.tables():
        assert swept.table(name).equals(alone.table(name)), name
    assert pd.read_csv(out / "results" / "curve.csv").phi.tolist() == [0.70, 0.72]
    assert not (out / "truth").exists()


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ('scene = "small"\nphi = [0.6, 0.7, 0.6]\nframes = 5\n', "φ = 0.6 is given more than once"),
        ('scene = "small"\nphi = [0.6, 0.95]\nframes = 5\n', "φ = 0.95 is not a filling fraction in (0, π/(2√3)"),
        ('scene = "small"\nphi = [0.0]\nframes = 5\n', "φ = 0.0 is not a filling fraction"),
        ('scene = "small"\nphi = [0.6]\nframes = 5\ncolour = 1\n', "unknown key 'colour'"),
        ('[[movie]]\npath = "nowhere.avi"\nphi = 0.7\n', "movie nowhere.avi does not exist"),
        ('scene = "no-such-scene"\nphi = [0.6]\n', "scene 'no-such-scene' is neither a file nor a scene shipped"),
    ],
)
def test_a_bad_sweep_file_exits_2_with_one_line_before_any_work(tmp_path, text, problem, capsys):
    sweep = tmp_path / "bad.toml"
    sweep.write_text(text)
    status = main(["sweep", str(sweep), "-o", str(tmp_path / "out")])
    error = capsys.readouterr().err
    assert status == 2 and error.count("\n") == 1, error
    assert problem in error and str(sweep) in error
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_leaves_it_complete_with_nothing_duplicated(tiny_sweep, tmp_path):
    import signal
    import time

    import psutil

    sweep, out = tiny_sweep
    command = [
        sys.executable,
        "-c",
        "from pipeline.cli import entry; entry()",
        "sweep",
        str(sweep),
        "-o",
        str(tmp_path),
    ]
    process = subprocess.Popen([*command, "--workers", "2", "--replicates", "10"], stdout=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and process.poll() is None:
        time.sleep(1)
        workers = [child for child in psutil.Process(process.pid).children() if "spawn" in " ".join(child.cmdline())]
        busy = [worker for worker in workers if worker.cpu_percent(interval=0.5) > 50]
        if busy and time.monotonic() > deadline - 100:  # a movie is being worked on
            killed = busy[0].pid
            os.kill(killed, signal.SIGKILL)
    assert killed is not None
    assert process.wait(timeout=600) == 0
    runs = sorted((tmp_path / "runs").iterdir())
    assert [run.name for run in runs] == ["phi_0.6000.h5", "phi_0.8000.h5"]
    for run in runs:
        assert open_run(run).table("detections").equals(open_run(out / "runs" / run.name).table("detections"))
        assert open_run(run).table("movie_metrics").equals(open_run(out / "runs" / run.name).table("movie_metrics"))


def test_a_movie_that_shows_no_spheres_is_left_out_and_the_rest_is_finished(tmp_path, movie, capsys):
    """A recorded sweep with a real bubble movie among its movies: the others are measured and their curve
    written, the bubble movie is named in one line, and the sweep exits 2."""
    _, avi = movie
    bubbles = Path(__file__).parent / "data" / "real" / "cine_781.cine"
    sweep, out = tmp_path / "lab.toml", tmp_path / "out"
    entries = "".join(f'[[movie]]\npath = "{avi.as_posix()}"\nphi = {phi}\n\n' for phi in (0.72, 0.70))
    sweep.write_text(entries + f'[[movie]]\npath = "{bubbles.as_posix()}"\nphi = 0.75\n\n')
    assert main(["sweep", str(sweep), "-o", str(out), "--workers", "0", "--replicates", "5", "--quiet"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(bubbles) in lines[0] and "left out of the curve" in lines[0]
    assert pd.read_csv(out / "results" / "curve.csv").phi.tolist() == [0.70, 0.72]
    assert not (out / "runs" / "phi_0.7500.h5").exists()


def test_the_kernels_compiling_in_the_workers_is_said_once(tmp_path, monkeypatch):
    """Each worker process of a fresh install says when it starts compiling; the sweep says it once, beside the
    movie that waits for it."""
    from pipeline.compiled import COMPILE_NOTE
    from synthetic import sweep

    def compiling_then_detecting(task, folder, cores, on_stage):
        on_stage(task.key, sweep.COMPILING)
        on_stage(task.key, "detect")
        return str(Path(folder, "runs", f"{task.key}.h5"))

    monkeypatch.setattr(sweep, "run_task", compiling_then_detecting)
    said: list[str] = []
    tasks = [sweep.MovieTask(0.6, scene="small"), sweep.MovieTask(0.7, scene="small")]
    sweep.run_sweep(tasks, tmp_path, 0, None, False, said.append)
    assert said[0] == f"phi_0.6000: {COMPILE_NOTE}" and sum(COMPILE_NOTE in line for line in said) == 1
    assert [line for line in said if "detect" in line] == [
        "phi_0.6000: detect (0/2 movies done)",
        "phi_0.7000: detect (1/2 movies done)",
    ]
