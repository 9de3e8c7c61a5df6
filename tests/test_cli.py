"""The grainpipe command line: simulate end to end, help for every subcommand, and bad input."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from pipeline.cli import discover_commands, main
from pipeline.store import open_run
from tests.conftest import QUICK_START, SCENES

QUICK = ["--set", "run.frames=5", *QUICK_START]


def grainpipe(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "from pipeline.cli import entry; entry()", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_simulate_writes_truth_and_attributes(tmp_path):
    out = tmp_path / "truth.h5"
    args = ["simulate", str(SCENES / "small.toml"), "-o", str(out), "--phi", "0.3", "--seed", "4", "--quiet", *QUICK]
    assert main(args) == 0
    run = open_run(out)
    truth = run.table("truth")
    assert list(truth.columns[:6]) == ["frame", "particle", "x", "y", "x_mm", "y_mm"]
    assert truth.frame.nunique() == 5
    assert run.attrs["phi"] == 0.3 and run.attrs["seed"] == 4 and run.attrs["fps"] == 840.0
    assert run.attrs["n_particles"] == round(0.3 * (2 * 21.0 / 1.191) ** 2)
    assert run.attrs["diameter_px"] == pytest.approx(1.191 / (15.0 / 512))
    assert "phi = 0.3" in run.config("truth") and "frames = 5" in run.config("truth")
    assert np.isfinite(truth.to_numpy()).all()


def test_every_subcommand_has_help(capsys):
    """Each subcommand's help in this process (a fresh interpreter per command costs seconds each), and the
    console entry's own in a fresh one."""
    for command in discover_commands():
        with pytest.raises(SystemExit) as stopped:
            main([command.name, "--help"])
        assert stopped.value.code == 0, command.name
        assert "--quiet" in capsys.readouterr().out, command.name
    result = grainpipe("--help")
    assert result.returncode == 0 and all(command.name in result.stdout for command in discover_commands())


@pytest.mark.parametrize(
    ("scene_text", "message"),
    [
        ('extends = "paper.toml"\ncolour = "red"\n', "unknown key 'colour'"),
        ('extends = "paper.toml"\n[particles]\nphi = 0.95\n', "'particles.phi': 0.95 is not below π/(2√3) = 0.9069"),
        ('extends = "paper.toml"\n[particles]\nphi = 0.9069\n', "is not below π/(2√3)"),
        ('extends = "paper.toml"\n[particles]\nphi = 0.0\n', "'particles.phi' must be greater than 0"),
        ('extends = "paper.toml"\n[particles]\nphi = -0.2\n', "'particles.phi' must be greater than 0"),
        ('extends = "paper.toml"\n[particles]\ndiameter_mm = 0\n', "'particles.diameter_mm' must be greater than 0"),
        ('extends = "paper.toml"\n[camera]\ncenter_mm = [45.0, 0.0]\n', "'camera.window_mm': the window reaches"),
        ('extends = "paper.toml"\n[run]\nframes = "many"\n', "'run.frames' must be a whole number"),
    ],
)
def test_bad_scenes_exit_2_with_one_line_and_no_output(tmp_path, scene_text, message):
    scene = tmp_path / "bad.toml"
    scene.write_text(scene_text.replace("paper.toml", str(SCENES / "paper.toml")))
    out = tmp_path / "truth.h5"
    result = grainpipe("simulate", str(scene), "-o", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"grainpipe simulate: {scene}: ")
    assert message in lines[0]
    assert not out.exists() and list(tmp_path.iterdir()) == [scene]


def test_missing_scene_and_bad_options_exit_2(tmp_path):
    missing = tmp_path / "nowhere.toml"
    result = grainpipe("simulate", str(missing), "-o", str(tmp_path / "t.h5"))
    assert result.returncode == 2 and result.stderr.strip() == f"grainpipe simulate: {missing}: no such file"
    result = grainpipe("simulate", str(SCENES / "small.toml"), "-o", str(tmp_path / "t.h5"), "--set", "run.frames")
    assert result.returncode == 2 and "'run.frames' is not of the form key=value" in result.stderr
    result = grainpipe("simulate", str(SCENES / "small.toml"), "-o", str(tmp_path / "no" / "t.h5"))
    assert result.returncode == 2 and "folder" in result.stderr and "does not exist" in result.stderr
    result = grainpipe("simulate", str(SCENES / "small.toml"), "--phi", "abc", "-o", str(tmp_path / "t.h5"))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_failed_simulation_keeps_an_existing_output(tmp_path):
    out = tmp_path / "truth.h5"
    assert main(["simulate", str(SCENES / "small.toml"), "-o", str(out), "--phi", "0.2", "--quiet", *QUICK]) == 0
    before = out.read_bytes()
    status = main(["simulate", str(SCENES / "small.toml"), "-o", str(out), "--phi", "0.95", "--quiet"])
    assert status == 2 and out.read_bytes() == before


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"hello, this is text\n", "is not a video OpenCV can open"),
        (b"RIFF\x00\x10\x00\x00AVI LIST", "is not a video OpenCV can open"),
    ],
)
def test_a_movie_opencv_cannot_open_gives_one_line_and_no_opencv_warning(tmp_path, content, message):
    """OpenCV prints its own warning on standard error from C before grainpipe's line; it must be silenced."""
    movie = tmp_path / "movie.avi"
    movie.write_bytes(content)
    done = grainpipe("detect", str(movie), "-o", str(tmp_path / "r.h5"))
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and message in done.stderr and str(movie) in done.stderr
    assert not (tmp_path / "r.h5").exists()


def _kernel_of(module: str):
    """A fresh compiled kernel that numba sees as defined in ``module`` (never cached: no ``cache=True``)."""
    import numba

    def twice(value):
        return 2 * value

    twice.__module__ = module
    return numba.njit(twice)


def test_the_first_compilation_is_told_once_from_whichever_thread_compiles():
    from pipeline.compiled import first_compilation
    from pipeline.parallel import ordered_map

    told, kernels = [], [_kernel_of("pipeline.probe") for _ in range(4)]
    with first_compilation(lambda: told.append(threading.get_ident())):
        assert list(ordered_map(lambda kernel: kernel(3), kernels, 2, batch=1)) == [6] * 4
    assert len(told) == 1
    assert _kernel_of("pipeline.probe")(1) == 2 and len(told) == 1  # outside the context: not told


@pytest.mark.parametrize("quiet, terminal", [(False, True), (True, True), (False, False)])
def test_the_first_compilation_of_a_kernel_is_said_once_on_a_terminal(capsys, monkeypatch, quiet, terminal):
    import argparse

    from pipeline.command import compile_note

    monkeypatch.setattr(sys.stderr, "isatty", lambda: terminal)
    outside, kernel = _kernel_of("elsewhere"), _kernel_of("pipeline.probe")
    with compile_note(argparse.Namespace(quiet=quiet)):
        assert outside(1) == 2
        said_before = capsys.readouterr().err
        assert kernel(1) == 2 and kernel(1.5) == 3.0  # two compilations of a grainpipe kernel
    assert said_before == ""
    said = capsys.readouterr().err.splitlines()
    assert said == ([said[0]] if terminal and not quiet else []) and all("compiling" in line for line in said)
    assert kernel(2j) == 4j  # outside the context: nothing said
    assert capsys.readouterr().err == ""
