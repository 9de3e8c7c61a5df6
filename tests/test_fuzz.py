"""Fuzzing: random bytes and truncations to every reader, random TOML to the configuration loader, random tables to
linking and the measures. Each gives a correct result or grainpipe's own error (:class:`InputError`), never another
exception. Each test asserts that every outcome was one of those, and that both were met. A few dozen examples each
run by default, the same ones every run (CI is not left to chance); ``pytest -m slow`` runs the same properties on
many more, new ones each time."""

from __future__ import annotations

import io
import math
import tempfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.config import build, merge, parse_toml, stage_settings
from pipeline.detect import DetectConfig
from pipeline.errors import InputError
from pipeline.link import link_detections
from pipeline.metrics import MetricsConfig, measure
from pipeline.readers import open_movie
from synthetic.movie import MovieWriter

ROOT = Path(__file__).resolve().parent
EXAMPLES = [25, pytest.param(400, marks=pytest.mark.slow, id="long")]
"""Examples per property: the default run's (the same every run) and the slow run's (new ones each time)."""
FRAMES = (np.random.default_rng(1).random((4, 24, 32)) * 255).astype(np.uint8)


def _valid_movies() -> dict[str, bytes]:
    """One small valid movie of each format, as bytes: the seeds of the truncations."""
    movies = {}
    with tempfile.TemporaryDirectory() as folder:
        for suffix in (".avi", ".h5"):
            path = Path(folder) / f"movie{suffix}"
            with MovieWriter(path, FRAMES.shape[1:], np.uint8, 840.0) as movie:
                for frame in FRAMES:
                    movie.write(frame)
            movies[suffix] = path.read_bytes()
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, FRAMES, photometric="minisblack", compression="zlib")
    movies[".tif"] = buffer.getvalue()
    movies[".cine"] = (ROOT / "data" / "real" / "cine_legacy.cine").read_bytes()
    return movies


MOVIES = _valid_movies()


def _fuzz(strategy: st.SearchStrategy, outcome: Callable[[object], str], examples: int) -> Counter:
    """How often each outcome ``outcome(value)`` gives over ``examples`` values drawn from ``strategy``; any other
    exception than grainpipe's own fails the run. The default run's examples are the same every time (CI is not
    left to chance); the slow run's are new each time."""
    seen: Counter = Counter()

    @settings(
        max_examples=examples,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow],
        derandomize=examples == EXAMPLES[0],
        database=None,
    )
    @given(strategy)
    def run(value) -> None:
        seen[outcome(value)] += 1

    run()
    return seen


def _read_all(data: bytes, suffix: str) -> str:
    """Open ``data`` as a movie file of ``suffix`` and read every frame: ``"read"`` when every frame is a grey image,
    ``"refused"`` for an InputError of one line that names the file, ``"bad …"`` otherwise."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"movie{suffix}"
        path.write_bytes(data)
        try:
            with open_movie(path) as movie:
                if not all(frame.ndim == 2 and frame.size > 0 for _, frame in movie):
                    return "bad frame"
        except InputError as error:
            text = str(error)
            return "refused" if "\n" not in text and str(path) in text else f"bad message: {text}"
    return "read"


suffixes = st.sampled_from(sorted(MOVIES))


def _random_bytes(data: st.DataObject) -> str:
    suffix = data.draw(suffixes)
    prefix = data.draw(st.sampled_from([b"", MOVIES[suffix][:16]]))  # random, or behind the format's signature
    return _read_all(prefix + data.draw(st.binary(min_size=1, max_size=4096)), suffix)


def _truncated(data: st.DataObject) -> str:
    suffix = data.draw(suffixes)
    whole = MOVIES[suffix]
    cut = data.draw(st.integers(min_value=1, max_value=len(whole) - 1))
    damaged = bytearray(whole[:cut])
    if data.draw(st.booleans()) and len(damaged) > 8:  # flip a byte as well
        where = data.draw(st.integers(min_value=0, max_value=len(damaged) - 1))
        damaged[where] ^= data.draw(st.integers(min_value=1, max_value=255))
    return _read_all(bytes(damaged), suffix)


@pytest.mark.parametrize("examples", EXAMPLES)
def test_readers_meet_random_bytes_with_their_own_error(examples) -> None:
    seen = _fuzz(st.data(), _random_bytes, examples)
    assert set(seen) <= {"read", "refused"}, seen
    assert seen["refused"] >= examples // 2  # random bytes are, nearly always, no movie


@pytest.mark.parametrize("examples", EXAMPLES)
def test_readers_meet_truncated_and_damaged_files_with_their_own_error(examples) -> None:
    seen = _fuzz(st.data(), _truncated, examples)
    assert set(seen) <= {"read", "refused"}, seen
    assert seen["refused"] > 0


def test_an_hdf5_file_with_odd_datasets_is_refused_in_one_line(tmp_path) -> None:
    path = tmp_path / "odd.h5"
    with h5py.File(path, "w") as handle:
        handle.create_dataset("frames", data=np.zeros((2, 3), dtype="u1"))
    with pytest.raises(InputError, match=r"odd\.h5"):
        with open_movie(path) as movie:
            list(movie)


KEYS = ["method", "threshold", "diameter_px", "fast_steps", "polarity", "flat_field", "nope", "look", "iterations"]
VALUES = st.one_of(
    st.integers(-5, 50).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(['"fast"', '"dark"', '"x"', "true", "false", "[1, 2]", "{a = 1}", '""', "nan", "-inf"]),
)
TOML_TEXT = st.one_of(
    st.lists(st.tuples(st.sampled_from(KEYS), VALUES), max_size=6).map(
        lambda pairs: "\n".join(f"{key} = {value}" for key, value in pairs)
    ),
    st.text(max_size=200),
)


def _configuration(text: str) -> str:
    """``"built"`` for a valid configuration, ``"refused"`` for one line naming the file, ``"bad …"`` otherwise."""
    try:
        config = build(DetectConfig, merge(stage_settings("detect"), parse_toml(text, "fuzz.toml")), source="fuzz.toml")
    except InputError as error:
        return "refused" if "\n" not in str(error) and "fuzz.toml" in str(error) else f"bad message: {error}"
    return "built" if config.threshold > 0 and math.isfinite(config.threshold) else f"bad threshold {config.threshold}"


@pytest.mark.parametrize("examples", EXAMPLES)
def test_the_configuration_loader_meets_random_toml_with_its_own_error(examples) -> None:
    seen = _fuzz(TOML_TEXT, _configuration, examples)
    assert set(seen) <= {"built", "refused"}, seen
    assert seen["built"] > 0 and seen["refused"] > 0


COORDINATE = st.one_of(
    st.floats(-1e3, 1e3), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e12]), st.integers(-5, 5)
)
TABLES = st.lists(st.tuples(st.integers(0, 6), COORDINATE, COORDINATE), min_size=1, max_size=60).map(
    lambda rows: pd.DataFrame(rows, columns=["frame", "x", "y"]).astype({"x": float, "y": float})
)


def _linked(table: pd.DataFrame) -> str:
    """``"linked"`` when every row keeps its place and no particle is in one frame twice, ``"refused"`` for NaN or
    infinite positions refused as such, ``"bad …"`` otherwise."""
    finite = bool(np.isfinite(table[["x", "y"]].to_numpy()).all())
    try:
        tracks = link_detections(table, search_range_px=2.0, memory=1).table
    except InputError as error:
        return "refused" if not finite and "NaN or infinite" in str(error) else f"bad refusal: {error}"
    kept = sorted(zip(tracks.frame, tracks.x, tracks.y, strict=True)) == sorted(
        zip(table.frame, table.x, table.y, strict=True)
    )
    if not (finite and len(tracks) == len(table) and kept):
        return "bad tracks"
    return "bad duplicate" if tracks.duplicated(["frame", "particle"]).any() else "linked"


@pytest.mark.parametrize("examples", EXAMPLES)
def test_linking_meets_random_tables_with_a_correct_result_or_its_own_error(examples) -> None:
    seen = _fuzz(TABLES, _linked, examples)
    assert set(seen) <= {"linked", "refused"}, seen
    assert seen["linked"] > 0 and seen["refused"] > 0


def test_linking_a_million_rows_in_one_frame() -> None:
    rng = np.random.default_rng(3)
    table = pd.DataFrame({"frame": 0, "x": rng.random(1_000_000) * 1e4, "y": rng.random(1_000_000) * 1e4})
    tracks = link_detections(table, search_range_px=2.0).table
    assert len(tracks) == 1_000_000 and tracks.particle.nunique() == 1_000_000


METRICS_CONFIG = build(MetricsConfig, stage_settings("metrics"), source="metrics.toml")


def _measured(table: pd.DataFrame) -> str:
    """``"measured"`` when ψ6 and the class fractions lie in [0, 1] (or are NaN for no cell), ``"refused"`` for the
    measures' own one-line refusal (the command line reports it), ``"bad …"`` otherwise."""
    table = table.assign(particle=np.arange(len(table)) % 7)
    finite = bool(np.isfinite(table[["x", "y"]].to_numpy()).all())
    try:
        result = measure(table, 1.0, (40.0, 40.0), METRICS_CONFIG)
    except ValueError as error:
        return "refused" if "\n" not in str(error) else f"bad message: {error}"
    movie = result.movie_metrics.iloc[0]
    values = [movie[column] for column in ("psi6", "frac_a", "frac_b", "frac_c")]
    if not finite or not all(math.isnan(value) or -1e-12 <= value <= 1 + 1e-12 for value in values):
        return f"bad measures {values}"
    return "measured"


@pytest.mark.parametrize("examples", EXAMPLES)
def test_the_measures_meet_random_tables_with_a_result_or_their_own_error(examples) -> None:
    seen = _fuzz(TABLES, _measured, examples)
    assert set(seen) <= {"measured", "refused"}, seen
    assert seen["measured"] > 0 and seen["refused"] > 0
