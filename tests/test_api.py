"""The Python API gives the CLI's answer: each stage's call against its command, on the disk, specular and
out-of-plane looks; the package's modules import on their own, without cycles; the README's Python example runs."""

from __future__ import annotations

import ast
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pipeline
from pipeline.cli import main
from pipeline.store import open_run
from tests.conftest import ROOT, simulate_truth


@pytest.fixture(scope="session")
def out_of_plane_movie(tmp_path_factory) -> Path:
    """Six frames of the small cell with its spheres moving out of the focal plane, rendered to an AVI. The layer is
    compressed past the freezing onset ten times faster than the scene's rate (0.08 s instead of 0.8 s of simulated
    compression, which is most of the simulation's time): the API and the CLI are compared on it, not its order."""
    folder = tmp_path_factory.mktemp("out_of_plane")
    truth, avi = folder / "truth.h5", folder / "movie.avi"
    simulate_truth(truth, 6, "--set", "effects.out_of_plane=true", "--set", "run.freezing_rate_per_s=0.5")
    assert main(["render", str(truth), "-o", str(avi), "--quiet", "--no-crlb"]) == 0
    return avi


@pytest.fixture(params=["disk", "specular", "out_of_plane"])
def look_movie(request, movie, specular_movie, out_of_plane_movie) -> Path:
    return {"disk": movie[1], "specular": specular_movie[1], "out_of_plane": out_of_plane_movie}[request.param]


def test_each_stage_called_from_python_gives_what_its_command_writes(tmp_path, look_movie, request):
    """D is estimated on the disk look and given on the others (estimating it twice a look costs a minute)."""
    run = tmp_path / "run.h5"
    estimated = request.node.callspec.params["look_movie"] == "disk"
    given = ["--frames", "0:3"] + ([] if estimated else ["--diameter-px", "40.65"])
    for args in (["detect", str(look_movie), "-o", str(run), *given], ["link", str(run)], ["metrics", str(run)]):
        assert main([*args, "--quiet"]) == 0
    stored = open_run(run)

    found = pipeline.detect_movie(look_movie, diameter_px=None if estimated else 40.65, frames=(0, 3))
    assert stored.table("detections").equals(found.table)
    assert found.diameter_px == stored.attrs["diameter_px"] and found.method == stored.attrs["detect_method"]
    assert (found.notes[0].topic == "diameter") == estimated  # an estimated D says so

    tracks = pipeline.link_detections(found)
    assert stored.table("tracks").equals(tracks.table)
    assert tracks.search_range_px == stored.attrs["search_range_px"]

    result = pipeline.measure(tracks.table, found.diameter_px, tuple(found.attrs["frame_px"]))
    for name, table in result.tables().items():
        assert stored.table(name).equals(table), name

    saved = tmp_path / "saved.h5"
    for stage in (found, tracks, result):
        pipeline.save(saved, stage)
    again = open_run(saved)
    assert all(again.table(name).equals(stored.table(name)) for name in stored.tables())


def test_the_method_named_is_kept_and_the_default_follows_the_look(specular_movie):
    default = pipeline.detect_movie(specular_movie[1], frames=(0, 1), workers=1)
    named = pipeline.detect_movie(specular_movie[1], method="fast", frames=(0, 1), workers=1)
    assert default.method == "profile" and "method" in {note.topic for note in default.notes}
    assert named.method == "fast" and "method" not in {note.topic for note in named.notes}


def test_frames_in_memory_are_detected_as_the_movie_file_is(movie):
    from pipeline.readers import open_movie

    with open_movie(movie[1]) as reader:
        frames = np.stack([frame for _, frame in reader])
    from_file = pipeline.detect_movie(movie[1], diameter_px=40.65, frames=(0, 3))
    from_memory = pipeline.detect_movie(frames[:3], diameter_px=40.65)
    assert from_file.table.equals(from_memory.table)


def _pipeline_modules() -> list[str]:
    return sorted(
        info.name for info in pkgutil.walk_packages(pipeline.__path__, "pipeline.") if info.name != "pipeline.configs"
    )


def test_every_module_imports_on_its_own_in_a_fresh_interpreter():
    """Each module imported first, as if alone: in a fresh interpreter, every module of the package is dropped from
    ``sys.modules`` before the next is imported (the libraries it uses stay loaded; they cannot make a cycle)."""
    modules = _pipeline_modules()
    assert "pipeline.detect.edge_fit" in modules and len(modules) > 20
    script = (
        "import importlib, sys, traceback\n"
        f"for name in {modules!r}:\n"
        "    for loaded in [m for m in sys.modules if m == 'pipeline' or m.startswith('pipeline.')]:\n"
        "        del sys.modules[loaded]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as error:\n"
        "        print(name, type(error).__name__, error)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout == "", result.stdout + result.stderr


def test_the_package_has_no_import_cycle():
    """The graph of module-level imports between the package's modules has no cycle (a cycle may import in one
    order and fail in another)."""
    modules = set(_pipeline_modules()) | {"pipeline"}
    graph = {}
    for name in modules:
        path = Path(pipeline.__file__).parent.joinpath(*name.split(".")[1:])
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        imported = set()
        for node in ast.parse(path.read_text()).body:  # module level only: imports inside functions are lazy
            if isinstance(node, ast.ImportFrom) and node.module:
                imported |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
            elif isinstance(node, ast.Import):
                imported |= {alias.name for alias in node.names}
        graph[name] = imported & modules - {name}
    seen, stack = set(), []

    def visit(name: str) -> None:
        assert name not in stack, f"import cycle: {' -> '.join([*stack[stack.index(name) :], name])}"
        if name in seen:
            return
        stack.append(name)
        for other in sorted(graph[name]):
            visit(other)
        stack.pop()
        seen.add(name)

    for name in sorted(graph):
        visit(name)


def test_the_readme_python_example_runs(tmp_path, monkeypatch, movie):
    """The README's "From Python" block, run in a folder holding the movie it names."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## From Python") :]
    block = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    (tmp_path / "movie.avi").symlink_to(movie[1])
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "README.md", "exec"), {})
    tables = {"detections", "tracks", "frame_metrics", "movie_metrics", "gofr", "zeta_hist", "cells"}
    assert set(open_run(tmp_path / "run.h5").tables()) == tables


@pytest.mark.slow
def test_a_regular_install_runs_detect_from_a_folder_outside_the_source_tree(tmp_path, movie):
    """``pip install .`` (not editable: a built wheel, its package data included) into a folder of its own; its
    ``grainpipe`` detects a movie from another folder, with the configuration defaults the install ships."""
    site = tmp_path / "site"
    install = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(ROOT)]
    subprocess.run(install, check=True, capture_output=True, timeout=600)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    environment = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run(
        [sys.executable, "-c", "import pipeline.config as c; print(c.__file__); print(c.defaults_folder())"],
        cwd=elsewhere,
        env=environment,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert all(Path(path).is_relative_to(site) for path in where), where
    # The installed copy compiles its kernels afresh; a model-free method with D given needs the fewest of them.
    options = ["--frames", "0:2", "--diameter-px", "40.65", "--method", "centroid", "--set", "flat_field=false"]
    detect = [str(site / "bin" / "grainpipe"), "detect", str(movie[1]), "-o", "run.h5", *options, "--quiet"]
    result = subprocess.run(detect, cwd=elsewhere, env=environment, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert open_run(elsewhere / "run.h5").table("detections").frame.nunique() == 2


def test_run_gives_what_the_three_commands_give_and_run_movie_the_same(tmp_path, movie):
    """``grainpipe run`` is detect → link → metrics in one command; ``pipeline.run_movie`` is it in one call."""
    stages, chained = tmp_path / "stages.h5", tmp_path / "run.h5"
    options = ["--diameter-px", "40.65", "--quiet"]
    assert main(["detect", str(movie[1]), "-o", str(stages), *options]) == 0
    assert main(["link", str(stages), "--quiet", "--memory", "1"]) == 0
    assert main(["metrics", str(stages), "--quiet", "--phi", "0.72"]) == 0
    run = ["run", str(movie[1]), "-o", str(chained), "--phi", "0.72", "--set", "link.memory=1", *options]
    assert main(run) == 0
    one, other = open_run(stages), open_run(chained)
    assert one.tables() == other.tables()
    assert all(one.table(name).equals(other.table(name)) for name in one.tables())

    result = pipeline.run_movie(movie[1], {"link": {"memory": 1}}, diameter_px=40.65, phi=0.72)
    assert result.detections.table.equals(other.table("detections"))
    assert result.tracks.table.equals(other.table("tracks"))
    assert result.metrics.movie_metrics.equals(other.table("movie_metrics"))
    assert float(result.metrics.movie_metrics.phi.iloc[0]) == 0.72
    for name in ("frame_metrics", "gofr", "zeta_hist", "cells"):
        assert getattr(result.metrics, name).equals(other.table(name)), name

    streamed = tmp_path / "streamed.h5"
    measures = pipeline.run_into(movie[1], streamed, {"link": {"memory": 1}}, diameter_px=40.65, phi=0.72)
    assert measures.movie_metrics.equals(other.table("movie_metrics"))
    assert all(open_run(streamed).table(name).equals(other.table(name)) for name in one.tables())


def test_run_refuses_a_configuration_table_that_names_no_stage(tmp_path, movie, capsys):
    status = main(["run", str(movie[1]), "-o", str(tmp_path / "run.h5"), "--set", "linking.memory=1"])
    error = capsys.readouterr().err
    assert status == 2 and error.count("\n") == 1 and "unknown table 'linking'" in error
    assert not (tmp_path / "run.h5").exists()
