"""The HDF5 run file: tables round-trip, stages replace later stages, writes are atomic."""

from __future__ import annotations

import h5py
import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.store import StreamedTable, open_run, write_stage


def table(rows: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.DataFrame(
        {
            "frame": np.arange(rows, dtype=np.int64),
            "x": rng.random(rows),
            "y": rng.random(rows),
            "ok": rng.random(rows) > 0.5,
        }
    )


def test_tables_round_trip_with_dtypes_and_attributes(tmp_path):
    path = tmp_path / "run.h5"
    detections = table(1000)
    write_stage(
        path, "detections", {"detections": detections}, attrs={"fps": 840.0, "note": "x"}, config_toml="a = 1\n"
    )
    run = open_run(path)
    assert run.tables() == ["detections"]
    pd.testing.assert_frame_equal(run.table("detections"), detections)
    assert run.attrs["fps"] == 840.0 and run.attrs["note"] == "x" and run.attrs["schema_version"] == 1
    assert run.config("detections") == "a = 1\n"
    with h5py.File(path) as handle:
        column = handle["detections/x"]
        assert column.compression == "gzip" and column.chunks is not None


def test_empty_table_round_trips(tmp_path):
    path = tmp_path / "run.h5"
    write_stage(path, "tracks", {"tracks": table(0)})
    assert len(open_run(path).table("tracks")) == 0


def test_writing_a_stage_replaces_it_and_every_later_stage(tmp_path):
    path = tmp_path / "run.h5"
    write_stage(path, "detections", {"detections": table(5)}, config_toml="d = 1\n")
    write_stage(path, "tracks", {"tracks": table(6)}, config_toml="t = 1\n")
    write_stage(path, "metrics", {"gofr": table(7), "zeta_hist": table(8)}, config_toml="m = 1\n")
    run = open_run(path)
    assert run.tables() == ["detections", "tracks", "gofr", "zeta_hist"]
    assert run.table_paths["gofr"] == "metrics/gofr"
    write_stage(path, "tracks", {"tracks": table(9, seed=1)}, config_toml="t = 2\n")
    run = open_run(path)
    assert run.tables() == ["detections", "tracks"]
    assert len(run.table("tracks")) == 9 and len(run.table("detections")) == 5
    assert run.config("tracks") == "t = 2\n" and run.config("metrics") is None and run.config("detections") == "d = 1\n"


def test_a_stage_image_stays_with_its_stage_and_is_not_a_table(tmp_path):
    path = tmp_path / "run.h5"
    frame = np.arange(12, dtype=np.uint8).reshape(3, 4)
    write_stage(path, "detections", {"detections": table(5)}, images={"first_frame": frame})
    write_stage(path, "tracks", {"tracks": table(6)})
    run = open_run(path)
    assert run.tables() == ["detections", "tracks"] and run.table("detections").equals(table(5))
    stored = run.image("first_frame")
    assert stored.dtype == np.uint8 and np.array_equal(stored, frame) and run.image("other") is None
    write_stage(path, "detections", {"detections": table(5)})  # detected again: the old frame no longer applies
    assert open_run(path).image("first_frame") is None


def test_first_stage_starts_a_new_file(tmp_path):
    path = tmp_path / "run.h5"
    write_stage(path, "detections", {"detections": table(5)}, attrs={"stale": 1})
    write_stage(path, "truth", {"truth": table(3)})
    run = open_run(path)
    assert run.tables() == ["truth"] and "stale" not in run.attrs


def test_failed_write_leaves_the_previous_file_byte_for_byte(tmp_path):
    path = tmp_path / "run.h5"
    write_stage(path, "detections", {"detections": table(50)})
    before = path.read_bytes()
    broken = pd.DataFrame({"frame": [0, 1], "label": ["a", "b"]})
    with pytest.raises(TypeError):
        write_stage(path, "tracks", {"tracks": broken})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["run.h5"]


def test_refuses_to_overwrite_a_file_that_is_not_a_run_file(tmp_path):
    path = tmp_path / "movie.h5"
    with h5py.File(path, "w") as handle:
        handle["frames"] = np.zeros((2, 4, 4), dtype=np.uint8)
    before = path.read_bytes()
    with pytest.raises(InputError, match="not a grainpipe run file"):
        write_stage(path, "detections", {"detections": table(5)})
    assert path.read_bytes() == before


def test_missing_and_foreign_files_are_named(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_run(tmp_path / "none.h5")
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    with pytest.raises(InputError, match="is not an HDF5 run file"):
        open_run(text)
    write_stage(tmp_path / "run.h5", "tracks", {"tracks": table(2)})
    with pytest.raises(InputError, match="has no table 'gofr'"):
        open_run(tmp_path / "run.h5").table("gofr")


def test_info_into_a_closed_pipe_stops_quietly(tmp_path):
    """``grainpipe info RUN.h5 | head`` : the reader goes away before the command writes; no traceback."""
    import subprocess
    import sys

    path = tmp_path / "run.h5"
    write_stage(path, "detections", {"detections": table(5)}, attrs={"fps": 840.0})
    command = [sys.executable, "-c", "from pipeline.cli import entry; entry()", "info", str(path)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process.stdout.close()  # before the interpreter has even imported the package
    error = process.stderr.read()
    assert process.wait(timeout=120) == 0 and error == ""


def test_info_and_export_commands(tmp_path, capsys):
    path = tmp_path / "run.h5"
    frame = table(20)
    write_stage(path, "tracks", {"tracks": frame}, attrs={"fps": 840.0})
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "tracks" in out and "20 rows" in out and "fps: 840.0" in out
    assert main(["export", str(path), "--table", "tracks", "-o", str(tmp_path / "t.csv"), "--quiet"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "t.csv"), frame)
    assert main(["export", str(path), "--table", "tracks", "-o", str(tmp_path / "t.parquet"), "--quiet"]) == 0
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), frame)


def test_export_errors_exit_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "run.h5"
    write_stage(path, "tracks", {"tracks": table(2)})
    assert main(["export", str(path), "--table", "nope", "-o", str(tmp_path / "t.csv")]) == 2
    assert main(["export", str(path), "--table", "tracks", "-o", str(tmp_path / "t.xlsx")]) == 2
    assert main(["export", str(path), "--table", "tracks", "-o", str(tmp_path / "missing" / "t.csv")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("grainpipe export: ") for line in lines)
    assert not (tmp_path / "t.csv").exists() and not (tmp_path / "t.xlsx").exists()


@pytest.mark.parametrize("rows_per_chunk", [1, 5, 64, 1 << 16])
def test_frames_stream_a_table_frame_by_frame_whatever_the_chunk(tmp_path, rows_per_chunk):
    rng = np.random.default_rng(1)
    frames = np.sort(rng.choice([0, 1, 2, 5, 6, 9], size=200))
    detections = pd.DataFrame({"frame": frames, "x": rng.random(200), "y": rng.random(200)})
    write_stage(tmp_path / "run.h5", "detections", {"detections": detections})
    streamed = list(open_run(tmp_path / "run.h5").frames("detections", ["x", "y"], rows_per_chunk=rows_per_chunk))
    expected = list(detections.groupby("frame"))
    assert [frame for frame, _ in streamed] == [frame for frame, _ in expected]
    for (_, columns), (_, part) in zip(streamed, expected, strict=True):
        assert np.array_equal(columns["x"], part.x.to_numpy()) and np.array_equal(columns["y"], part.y.to_numpy())


def test_frames_refuse_an_unsorted_table(tmp_path):
    write_stage(tmp_path / "run.h5", "detections", {"detections": pd.DataFrame({"frame": [0, 2, 1], "x": 0.0})})
    with pytest.raises(InputError, match="not sorted by frame"):
        list(open_run(tmp_path / "run.h5").frames("detections", ["x"], rows_per_chunk=2))


def test_a_streamed_table_with_a_derived_column_reads_back_whole(tmp_path):
    chunks = [pd.DataFrame({"frame": np.arange(k, k + 3), "particle": np.arange(3)}) for k in range(0, 9, 3)]
    total = np.bincount(np.concatenate([chunk.particle for chunk in chunks]))
    streamed = StreamedTable(iter(chunks), derived={"length": lambda chunk: total[chunk.particle.to_numpy()]})
    write_stage(tmp_path / "run.h5", "tracks", {"tracks": streamed})
    back = open_run(tmp_path / "run.h5").table("tracks")
    assert list(back.columns) == ["frame", "particle", "length"]
    assert back.frame.tolist() == list(range(9)) and (back.length == 3).all()


def test_a_failing_stream_leaves_the_run_file_as_it_was(tmp_path):
    path = tmp_path / "run.h5"
    write_stage(path, "detections", {"detections": table(10)})
    before = path.read_bytes()

    def chunks():
        yield pd.DataFrame({"frame": [0], "particle": [0]})
        raise InputError("movie", "frame 3: NaN")

    with pytest.raises(InputError):
        write_stage(path, "tracks", {"tracks": StreamedTable(chunks())})
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]
