"""Bad input, every subcommand: each case exits 2 with exactly one line on standard error that names the file (or
option) and the problem — no line of OpenCV's, FFmpeg's or tifffile's own — and leaves every file as it was.

The cases run the command line in a child process, so that what C libraries print on standard error is seen too.
"""

from __future__ import annotations

import errno
import hashlib
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import tifffile

from pipeline.cli import main
from pipeline.store import SCHEMA_VERSION, write_stage

FRAMES = (np.random.default_rng(0).random((3, 48, 64)) * 255).astype(np.uint8)


def _run_file(path: Path, schema: int = SCHEMA_VERSION) -> Path:
    """A run file holding only a small truth table (no detections, tracks or measures)."""
    import pandas as pd

    table = pd.DataFrame({"frame": [0, 0], "particle": [0, 1], "x": [10.0, 30.0], "y": [10.0, 20.0]})
    write_stage(path, "truth", {"truth": table}, attrs={"diameter_px": 8.0, "sensor_px": [64, 48]})
    if schema != SCHEMA_VERSION:
        with h5py.File(path, "a") as handle:
            handle.attrs["schema_version"] = schema
    return path


def _corpus(folder: Path) -> dict[str, Path]:
    """Every bad file the cases use, written into ``folder``."""
    files = {}

    def write(name: str, data: bytes) -> None:
        files[name] = folder / name
        files[name].write_bytes(data)

    tifffile.imwrite(folder / "good.tif", FRAMES, photometric="minisblack")
    good_tiff = (folder / "good.tif").read_bytes()
    write("empty.avi", b"")
    write("text.avi", b"a text file that only says it is a movie\n")
    write("header.avi", b"RIFF\x00\x10\x00\x00AVI LIST\x00\x00")
    write("empty.tif", b"")
    write("truncated.tif", good_tiff[:600])
    write("text.tif", b"not a TIFF")
    write("text.cine", b"not a cine file")
    write("text.h5", b"not HDF5")
    write("nan_frame.csv", b"frame,particle,x,y\n0,1,10,10\n,2,20,20\n")
    write("bad.toml", b"x = [\n")
    write("unknown.toml", b"nope = 1\n")
    write("typed.toml", b'threshold = "half"\n')
    with h5py.File(folder / "no_frames.h5", "w") as handle:
        handle.create_dataset("frames", shape=(0, 48, 64), dtype="u1")
    files["no_frames.h5"] = folder / "no_frames.h5"
    with h5py.File(folder / "unwritten.h5", "w") as handle:  # a stack made for 10 frames, 3 of them written
        handle.create_dataset("frames", shape=(10, 48, 64), dtype="u1", chunks=(1, 48, 64))[:3] = FRAMES
    files["unwritten.h5"] = folder / "unwritten.h5"
    with h5py.File(folder / "no_stack.h5", "w") as handle:
        handle.create_dataset("table", data=np.arange(5))
    files["no_stack.h5"] = folder / "no_stack.h5"
    (folder / "no_images").mkdir()
    files["no_images"] = folder / "no_images"
    files["truth.h5"] = _run_file(folder / "truth.h5")
    files["newer.h5"] = _run_file(folder / "newer.h5", schema=SCHEMA_VERSION + 1)
    files["good.tif"] = folder / "good.tif"
    return files


CASES = [
    # (arguments, with {name} for the corpus' files and {out} for an output, the fragments the line must hold)
    (["detect", "{empty.avi}", "-o", "{out}"], ["empty.avi", "is empty (0 bytes)"]),
    (["detect", "{text.avi}", "-o", "{out}"], ["text.avi", "is not a video OpenCV can open"]),
    (["detect", "{header.avi}", "-o", "{out}"], ["header.avi", "is not a video OpenCV can open"]),
    (["detect", "{empty.tif}", "-o", "{out}"], ["empty.tif", "is empty (0 bytes)"]),
    (["detect", "{truncated.tif}", "-o", "{out}"], ["truncated.tif", "truncated or damaged", "frame 0"]),
    (["detect", "{text.tif}", "-o", "{out}"], ["text.tif", "is not a readable TIFF"]),
    (["detect", "{text.cine}", "-o", "{out}"], ["text.cine", "is not a Phantom cine file"]),
    (["detect", "{no_frames.h5}", "-o", "{out}"], ["no_frames.h5", "holds no frames"]),
    (["detect", "{no_stack.h5}", "-o", "{out}"], ["no_stack.h5", "has no frame stack"]),
    (["detect", "{unwritten.h5}", "-o", "{out}"], ["unwritten.h5", "is incomplete", "30.0% of them"]),
    (["detect", "{no_images}", "-o", "{out}"], ["no_images", "is a folder with no"]),
    (["detect", "{missing.avi}", "-o", "{out}"], ["missing.avi", "no such file"]),
    (["detect", "{good.tif}", "-o", "{out}", "--frames", "5:2"], ["--frames", "selects no frame"]),
    (["detect", "{good.tif}", "-o", "{out}", "--set", "nope=1"], ["detect.toml", "unknown key 'nope'"]),
    (["detect", "{good.tif}", "-o", "{out}", "--set", "threshold=abc"], ["'threshold' must be a number"]),
    (["detect", "{good.tif}", "-o", "{out}", "--set", "threshold=-1"], ["'threshold' must be greater than 0"]),
    (["detect", "{good.tif}", "-o", "{out}", "--config", "{bad.toml}"], ["bad.toml", "not valid TOML"]),
    (["detect", "{good.tif}", "-o", "{out}", "--config", "{unknown.toml}"], ["unknown.toml", "unknown key 'nope'"]),
    (["detect", "{good.tif}", "-o", "{out}", "--config", "{typed.toml}"], ["typed.toml", "must be a number"]),
    (["detect", "{good.tif}", "-o", "{out}", "--config", "{missing.toml}"], ["missing.toml", "no such file"]),
    (["detect", "{good.tif}", "-o", "{missing_folder}/run.h5"], ["does not exist"]),
    (["link", "{truth.h5}"], ["truth.h5", "has no detections to link"]),
    (["link", "{text.h5}", "-o", "{out}"], ["text.h5", "is not an HDF5 run file"]),
    (["link", "{newer.h5}"], ["newer.h5", "newer than this grainpipe's"]),
    (["metrics", "{truth.h5}"], ["truth.h5", "has no tracks to measure"]),
    (["metrics", "{newer.h5}", "--source", "truth"], ["newer.h5", "newer than this grainpipe's"]),
    (
        ["metrics", "{nan_frame.csv}", "-o", "{out}", "--diameter-px", "5", "--window-px", "100", "100"],
        ["nan_frame.csv", "column frame must hold whole numbers"],
    ),
    (["curve", "{truth.h5}", "-o", "{out}"], ["truth.h5", "has no measures"]),
    (["info", "{text.h5}"], ["text.h5", "is not an HDF5 run file"]),
    (["info", "{newer.h5}"], ["newer.h5", "newer than this grainpipe's"]),
    (["export", "{truth.h5}", "--table", "nope", "-o", "{out}.csv"], ["truth.h5", "has no table 'nope'"]),
    (["validate", "{truth.h5}"], ["truth.h5", "has no detections or tracks to validate"]),
    (["render", "{truth.h5}", "-o", "{out}.avi"], ["truth.h5", "has no ground truth to render"]),
    (["annotate", "{good.tif}", "{truth.h5}", "-o", "{out}.png"], ["truth.h5"]),
    (["simulate", "small", "-o", "{out}", "--phi", "0.95"], ["'particles.phi'", "densest packing"]),
    (["simulate", "{missing.toml}", "-o", "{out}"], ["missing.toml"]),
    (["sweep", "{missing.toml}", "-o", "{out}"], ["missing.toml"]),
]


def _fingerprints(folder: Path) -> dict[str, str]:
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, dict[str, Path]]:
    folder = tmp_path_factory.mktemp("bad")
    return folder, _corpus(folder)


@pytest.mark.parametrize(("arguments", "fragments"), CASES, ids=[" ".join(case[0][:2]) for case in CASES])
def test_bad_input_exits_2_with_one_line_and_touches_nothing(corpus, tmp_path, arguments, fragments) -> None:
    folder, files = corpus
    names = {**{name: str(path) for name, path in files.items()}, "out": str(tmp_path / "out.h5")}
    names |= {"missing.avi": str(folder / "missing.avi"), "missing.toml": str(folder / "missing.toml")}
    names["missing_folder"] = str(tmp_path / "missing_folder")
    filled = [re.sub(r"\{([^}]+)\}", lambda found: names[found.group(1)], argument) for argument in arguments]
    before = _fingerprints(folder)
    done = subprocess.run(
        [sys.executable, "-c", "from pipeline.cli import entry; entry()", *filled],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and done.stderr.startswith(f"grainpipe {arguments[0]}: "), done.stderr
    for fragment in fragments:
        assert fragment in done.stderr
    assert _fingerprints(folder) == before
    assert not any(tmp_path.iterdir()), "an output was written"


def test_a_full_disk_leaves_the_run_file_as_it_was(tmp_path, monkeypatch, capsys) -> None:
    """A write error injected part-way through writing a stage: exit 2, one line naming the file, the file intact."""
    run = _run_file(tmp_path / "run.h5")
    before = hashlib.sha256(run.read_bytes()).hexdigest()
    written = h5py.Group.create_dataset

    def full(self, name, *args, **kwargs):
        if name == "g":  # the metrics' g(r) column, after other tables have been written
            raise OSError(errno.ENOSPC, "No space left on device")
        return written(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", full)
    assert main(["metrics", str(run), "--source", "truth", "--quiet"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and str(run) in error and "No space left on device" in error
    assert hashlib.sha256(run.read_bytes()).hexdigest() == before
    assert [path.name for path in tmp_path.iterdir()] == ["run.h5"]
