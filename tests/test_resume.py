"""Interruption and resume: an interrupted stage leaves its run file as it was; ``grainpipe detect --resume`` goes on
from the last committed chunk, and its table equals an uninterrupted run's bit for bit."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import pipeline.detect.movie as detect_movie
import pipeline.partial as partial_module
from pipeline.cli import main
from pipeline.partial import partial_folder
from pipeline.store import open_run

ENTRY = [sys.executable, "-c", "from pipeline.cli import entry; entry()"]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def assert_tables_identical(path: Path, reference: Path) -> None:
    ours, theirs = open_run(path).table("detections"), open_run(reference).table("detections")
    assert list(ours.columns) == list(theirs.columns) and len(ours) == len(theirs)
    for column in ours.columns:
        assert ours[column].dtype == theirs[column].dtype
        assert np.array_equal(ours[column].to_numpy(), theirs[column].to_numpy(), equal_nan=True), column


@pytest.fixture()
def small_chunks(monkeypatch) -> None:
    """About one frame per committed chunk (the small cell's window holds ~200 spheres)."""
    monkeypatch.setattr(detect_movie, "ROWS_PER_CHUNK", 150)


def _interrupt_after(monkeypatch, commits: int) -> None:
    """SIGINT's KeyboardInterrupt, arriving once ``commits`` chunks are committed."""
    original = partial_module.PartialDetection.commit
    count = {"n": 0}

    def commit(self, chunk, frames_done):
        original(self, chunk, frames_done)
        count["n"] += 1
        if count["n"] == commits:
            raise KeyboardInterrupt

    monkeypatch.setattr(partial_module.PartialDetection, "commit", commit)


def test_resume_after_an_interrupt_equals_an_uninterrupted_run(movie, tmp_path, monkeypatch, small_chunks, capsys):
    _, avi = movie
    reference, target = tmp_path / "reference.h5", tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(reference), "--quiet", "--workers", "2"]) == 0
    assert not partial_folder(reference).exists()

    with monkeypatch.context() as patch:
        _interrupt_after(patch, commits=3)
        assert main(["detect", str(avi), "-o", str(target), "--quiet", "--workers", "2"]) == 130
    assert not target.exists(), "an interrupted detection wrote its run file"
    assert len(list(partial_folder(target).glob("chunk_*.npz"))) == 3
    assert "--resume" in capsys.readouterr().err

    assert main(["detect", str(avi), "-o", str(target), "--resume", "--workers", "1"]) == 0
    assert "resuming after frame 3" in capsys.readouterr().err
    assert not partial_folder(target).exists()
    assert_tables_identical(target, reference)
    assert open_run(target).attrs["detected_frames"] == open_run(reference).attrs["detected_frames"]


def test_resume_refuses_another_configuration_and_nothing_to_resume(movie, tmp_path, monkeypatch, small_chunks, capsys):
    _, avi = movie
    target = tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(target), "--resume", "--quiet"]) == 2
    assert "no interrupted detection to resume" in capsys.readouterr().err
    with monkeypatch.context() as patch:
        _interrupt_after(patch, commits=2)
        assert main(["detect", str(avi), "-o", str(target), "--quiet"]) == 130
    capsys.readouterr()
    arguments = ["detect", str(avi), "-o", str(target), "--resume", "--quiet", "--set", "threshold=0.45"]
    assert main(arguments) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "another movie or configuration" in error and "config" in error
    assert len(list(partial_folder(target).glob("chunk_*.npz"))) == 2, "a refused resume must keep the chunks"
    # Without --resume the chunks are removed, and the user is told so.
    assert main(["detect", str(avi), "-o", str(target)]) == 0
    assert "were removed and detection starts again" in capsys.readouterr().err
    assert not partial_folder(target).exists()


def test_an_interrupted_detection_keeps_an_existing_run_file(movie, tmp_path, monkeypatch, small_chunks):
    truth, avi = movie
    run = tmp_path / "truth.h5"
    run.write_bytes(truth.read_bytes())
    before = _digest(run)
    _interrupt_after(monkeypatch, commits=2)
    assert main(["detect", str(avi), "-o", str(run), "--quiet"]) == 130
    assert _digest(run) == before


def _kill_when(process: subprocess.Popen, ready, timeout: float = 120.0) -> None:
    started = time.monotonic()
    while not ready():
        assert process.poll() is None, "the command ended before it could be killed"
        assert time.monotonic() - started < timeout
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()


@pytest.mark.slow
def test_resume_after_sigkill_equals_an_uninterrupted_run(tmp_path):
    """A real kill -9 mid-detection of a movie long enough for several chunks of the shipped size."""
    truth, avi = tmp_path / "truth.h5", tmp_path / "movie.avi"
    quick = ["--set", "run.equilibration_min_s=0.02", "--set", "run.steady_tolerance=0.2"]
    assert main(["simulate", "small", "-o", str(truth), "--frames", "1000", "--quiet", *quick]) == 0
    assert main(["render", str(truth), "-o", str(avi), "--no-crlb", "--quiet"]) == 0
    reference, target = tmp_path / "reference.h5", tmp_path / "run.h5"
    assert main(["detect", str(avi), "-o", str(reference), "--quiet"]) == 0
    process = subprocess.Popen([*ENTRY, "detect", str(avi), "-o", str(target), "--quiet"])
    _kill_when(process, lambda: any(partial_folder(target).glob("chunk_000001.npz")))
    assert not target.exists()
    done = subprocess.run([*ENTRY, "detect", str(avi), "-o", str(target), "--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "resuming after frame" in done.stderr
    assert_tables_identical(target, reference)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["simulate", "link"])
def test_sigkill_during_a_stage_leaves_the_run_file_as_it_was(tmp_path, stage):
    """The run file is written beside its name and moved into place only when complete."""
    truth = tmp_path / "truth.h5"
    quick = ["--set", "run.equilibration_min_s=0.02", "--set", "run.steady_tolerance=0.2"]
    assert main(["simulate", "small", "-o", str(truth), "--frames", "600", "--quiet", *quick]) == 0
    if stage == "link":
        avi = tmp_path / "movie.avi"
        assert main(["render", str(truth), "-o", str(avi), "--no-crlb", "--quiet"]) == 0
        assert main(["detect", str(avi), "-o", str(truth), "--quiet"]) == 0
        command = [*ENTRY, "link", str(truth), "--quiet"]
    else:
        command = [*ENTRY, "simulate", "small", "-o", str(truth), "--frames", "2000", "--quiet"]
    before = _digest(truth)
    process = subprocess.Popen(command)
    # Killed once the new file is being written beside the old one.
    _kill_when(process, lambda: any(tmp_path.glob(".truth.h5.*.tmp")))
    assert _digest(truth) == before
