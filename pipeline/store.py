"""The HDF5 run file: one per movie, one group per stage, tables as groups of 1-D column datasets.

Layout (h5py, no PyTables)::

    /                 attributes: schema_version, package_version, config_<stage> (TOML text), input_path,
                      input_size, input_sha256, fps, mm_per_px, diameter_px, phi, ...
    /truth            table (synthetic runs only)
    /detections       table, and images/first_frame: the first frame detected (the region only), as read
    /tracks           table
    /metrics/<name>   tables frame_metrics, movie_metrics, gofr, zeta_hist, cells

Stages come in the fixed order of :data:`STAGES`. Writing a stage replaces its group and every later stage's group
(their results no longer follow from what is in the file) and drops the later stages' ``config_*`` attributes.
Every write builds a new file beside the target and moves it into place with ``os.replace``: a write that fails or is
interrupted leaves the previous file exactly as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd

from pipeline import __version__
from pipeline.errors import InputError

SCHEMA_VERSION = 1
STAGES = ("truth", "detections", "tracks", "metrics")
TABLE_ATTR = "grainpipe_table"
CONFIG_ATTR_PREFIX = "config_"
IMAGES_GROUP = "images"
COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def publish(temporary: str | os.PathLike[str], target: str | os.PathLike[str]) -> None:
    """Move a finished temporary file onto its target in one step, with the permissions a new file would get.

    Temporary files are created private (mode 0600); the published file gets 0666 less the process's umask.
    """
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(temporary, 0o666 & ~mask)
    os.replace(temporary, target)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A name beside ``path`` to write the new file under; when the block ends without an error it is moved onto
    ``path`` in one step (:func:`publish`), otherwise it is removed, so ``path`` is either as it was or complete.

    Raises
    ------
    InputError
        If the folder cannot be written.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        descriptor, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as error:
        raise InputError(path, f"cannot write here ({error.strerror})") from None
    os.close(descriptor)
    temporary = Path(name)
    temporary.unlink()  # the name is reserved; the writer creates the file
    try:
        yield temporary
        publish(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def file_fingerprint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Path, size in bytes and SHA-256 of an input file, for the run file's provenance attributes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return {"input_path": os.fspath(path), "input_size": os.path.getsize(path), "input_sha256": digest.hexdigest()}


@dataclass(frozen=True)
class RunFile:
    """A read-only view of a run file. Tables are read on demand, each as a pandas DataFrame."""

    path: Path
    attrs: Mapping[str, Any]
    table_paths: Mapping[str, str]

    def tables(self) -> list[str]:
        """Names of the tables in the file, in stage order."""
        return list(self.table_paths)

    def has_table(self, name: str) -> bool:
        return name in self.table_paths

    def _table_path(self, name: str) -> str:
        if name not in self.table_paths:
            have = ", ".join(self.table_paths) or "none"
            raise InputError(self.path, f"has no table '{name}' (tables in the file: {have})")
        return self.table_paths[name]

    def table(self, name: str) -> pd.DataFrame:
        """One table as a DataFrame, its columns in the order they were written.

        Raises
        ------
        InputError
            If the file holds no table of that name.
        """
        path = self._table_path(name)
        with _open_for_reading(self.path) as handle:
            group = handle[path]
            order = [str(column) for column in group.attrs["columns"]]
            return pd.DataFrame({column: group[column][()] for column in order})

    def frames(
        self, name: str, columns: Iterable[str], rows_per_chunk: int = 1 << 16
    ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Stream a table frame by frame: ``(frame, {column: values})`` in increasing frame order.

        Reads ``rows_per_chunk`` rows at a time, so memory is bounded by the chunk and the largest frame, not by the
        table's length. Frames without rows are not yielded.

        Raises
        ------
        InputError
            If the table is missing, lacks a column, or its ``frame`` column is not sorted.
        """
        path = self._table_path(name)
        columns = list(columns)
        with _open_for_reading(self.path) as handle:
            group = handle[path]
            missing = [column for column in ["frame", *columns] if column not in group]
            if missing:
                raise InputError(self.path, f"table '{name}' has no column {', '.join(missing)}")
            rows = int(group.attrs["rows"])
            carry: dict[str, np.ndarray] = {}
            previous = None
            for start in range(0, rows, rows_per_chunk):
                stop = min(start + rows_per_chunk, rows)
                block = {column: group[column][start:stop] for column in ["frame", *columns]}
                if carry:
                    block = {column: np.concatenate([carry[column], block[column]]) for column in block}
                frame = block["frame"]
                if np.any(np.diff(frame) < 0) or (previous is not None and len(frame) and frame[0] < previous):
                    raise InputError(self.path, f"table '{name}' is not sorted by frame")
                # the last frame of the block may continue in the next block: keep it for later
                cut = len(frame) if stop == rows else int(np.searchsorted(frame, frame[-1], side="left"))
                bounds = np.flatnonzero(np.diff(frame[:cut])) + 1
                for part in np.split(np.arange(cut), bounds) if cut else []:
                    previous = int(frame[part[0]])
                    yield previous, {column: block[column][part[0] : part[-1] + 1] for column in columns}
                carry = {column: values[cut:] for column, values in block.items()}

    def image(self, name: str) -> np.ndarray | None:
        """An image a stage kept (``first_frame``: the first frame detected), or None if no stage kept one."""
        with _open_for_reading(self.path) as handle:
            for stage in STAGES:
                dataset = handle.get(f"{stage}/{IMAGES_GROUP}/{name}")
                if isinstance(dataset, h5py.Dataset):
                    return dataset[()]
        return None

    def columns(self, name: str) -> list[str]:
        """A table's columns, in the order they were written, without reading it."""
        with _open_for_reading(self.path) as handle:
            return [str(column) for column in handle[self._table_path(name)].attrs["columns"]]

    def table_rows(self, name: str) -> int:
        """Number of rows of a table, without reading it."""
        with _open_for_reading(self.path) as handle:
            return int(handle[self.table_paths[name]].attrs["rows"])

    def config(self, stage: str) -> str | None:
        """The TOML text of the configuration the stage was run with, or None if the stage has not run."""
        value = self.attrs.get(CONFIG_ATTR_PREFIX + stage)
        return None if value is None else str(value)


def _open_for_reading(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as error:
        raise InputError(path, f"is not an HDF5 run file ({_h5_reason(error)})") from None


def _h5_reason(error: OSError) -> str:
    text = str(error)
    if "signature" in text:
        return "no HDF5 signature"
    if "truncated" in text:
        return "truncated file"
    return text.split("(")[0].strip() or "unreadable"


def open_run(path: str | os.PathLike[str]) -> RunFile:
    """Open a run file and list its tables and attributes.

    Raises
    ------
    InputError
        If the file is missing, not HDF5, not a grainpipe run file, or written by a newer grainpipe whose run-file
        schema this one does not know (reading it could misread it; adding to it would lose what it knows).
    """
    path = Path(path)
    with _open_for_reading(path) as handle:
        if "schema_version" not in handle.attrs:
            raise InputError(path, "is an HDF5 file but not a grainpipe run file (no schema_version)")
        schema = handle.attrs["schema_version"]
        if not isinstance(schema, (int, np.integer)) or schema > SCHEMA_VERSION:
            writer = _plain(handle.attrs.get("package_version", "unknown"))
            raise InputError(
                path,
                f"was written with run-file schema {schema}, newer than this grainpipe's ({SCHEMA_VERSION}): "
                f"read it with the grainpipe that wrote it (version {writer})",
            )
        attrs = {key: _plain(value) for key, value in handle.attrs.items()}
        table_paths: dict[str, str] = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and obj.attrs.get(TABLE_ATTR, False):
                table_paths[name.rsplit("/", 1)[-1]] = name

        handle.visititems(visit)
    ordered = dict(sorted(table_paths.items(), key=lambda item: _stage_rank(item[1].split("/", 1)[0])))
    return RunFile(path=path, attrs=attrs, table_paths=ordered)


def _stage_rank(stage: str) -> int:
    return STAGES.index(stage) if stage in STAGES else len(STAGES)


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


@dataclass(frozen=True)
class StreamedTable:
    """A table written chunk by chunk, for stages whose output is larger than memory should hold.

    ``chunks`` yields DataFrames with the same columns. ``derived`` adds columns known only once every chunk has been
    produced (a track's length, say): after the last chunk, each function is called on the written table chunk by
    chunk and returns that chunk's values of its column.
    """

    chunks: Iterable[pd.DataFrame]
    derived: Mapping[str, Callable[[pd.DataFrame], np.ndarray]] = field(default_factory=dict)


def write_stage(
    path: str | os.PathLike[str],
    stage: str,
    tables: Mapping[str, pd.DataFrame | StreamedTable | Callable[[], pd.DataFrame]],
    attrs: Mapping[str, Any] | None = None,
    config_toml: str | None = None,
    late_attrs: Callable[[], Mapping[str, Any]] | None = None,
    images: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write one stage's tables into a run file, atomically.

    Parameters
    ----------
    path
        The run file; created if it does not exist.
    stage
        One of :data:`STAGES`. Its group and those of later stages are replaced.
    tables
        Table name to DataFrame, :class:`StreamedTable`, or a function that returns the DataFrame once the tables
        before it are written (a movie's measures, settled by streaming its per-cell table). A single table named
        like the stage is stored as the stage's group itself (``/truth``); otherwise each table is a subgroup
        (``/metrics/gofr``), written in the mapping's order.
    attrs
        Root attributes to set (scalars, strings or 1-D arrays).
    config_toml
        The stage's full configuration as TOML text, kept as the root attribute ``config_<stage>``.
    late_attrs
        Called after the tables are written, for root attributes that a streamed table's production settles (how
        many frames it covered, say).
    images
        Image name to 2-D array, kept in the stage's group as ``images/<name>`` (:meth:`RunFile.image`).

    Raises
    ------
    InputError
        If an existing file at ``path`` is not a run file (or is one of a newer schema), the folder cannot be
        written, or writing fails (a full disk): the file at ``path`` is then as it was.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; stages are {STAGES}")
    path = Path(path)
    later = STAGES[STAGES.index(stage) :]
    previous = open_run(path) if path.exists() else None
    if stage == STAGES[0]:
        previous = None  # the first stage starts a new run: nothing of an older one still follows from it
    try:
        _write_run(path, stage, later, previous, tables, attrs, config_toml, late_attrs, images)
    except OSError as error:
        # A full disk or a failing device: the file at ``path`` is as it was (atomic_file), and the user is told so.
        problem = f"cannot be written ({_os_reason(error)}); the file there, if any, is unchanged"
        raise InputError(path, problem) from None


def _os_reason(error: OSError) -> str:
    """What an operating-system error says, in a few words (HDF5's own carry the system's message inside)."""
    if error.strerror:
        return error.strerror
    found = re.search(r"error message = '([^']+)'", str(error))
    return found.group(1) if found else (str(error).split("(")[0].strip() or type(error).__name__)


def _write_run(
    path: Path,
    stage: str,
    later: tuple[str, ...],
    previous: RunFile | None,
    tables: Mapping[str, pd.DataFrame | StreamedTable | Callable[[], pd.DataFrame]],
    attrs: Mapping[str, Any] | None,
    config_toml: str | None,
    late_attrs: Callable[[], Mapping[str, Any]] | None,
    images: Mapping[str, np.ndarray] | None,
) -> None:
    """The body of :func:`write_stage`: the new file written beside ``path`` and moved onto it when complete."""
    with atomic_file(path) as temporary, h5py.File(temporary, "w") as out:
        if previous is not None:
            with h5py.File(path, "r") as source:
                for key, value in source.attrs.items():
                    if not any(key == CONFIG_ATTR_PREFIX + name for name in later):
                        out.attrs[key] = value
                for name in source:
                    if name not in later:
                        source.copy(source[name], out, name=name)
        out.attrs["schema_version"] = SCHEMA_VERSION
        out.attrs["package_version"] = __version__
        for key, value in (attrs or {}).items():
            out.attrs[key] = value
        if config_toml is not None:
            out.attrs[CONFIG_ATTR_PREFIX + stage] = config_toml
        if set(tables) == {stage}:
            _write_table(out.create_group(stage), tables[stage])
        else:
            group = out.create_group(stage)
            for name, frame in tables.items():
                _write_table(group.create_group(name), frame)
        for name, image in (images or {}).items():
            out[stage].require_group(IMAGES_GROUP).create_dataset(name, data=np.asarray(image), **COMPRESSION)
        for key, value in (late_attrs() if late_attrs else {}).items():
            out.attrs[key] = value


def _write_table(group: h5py.Group, frame: pd.DataFrame | StreamedTable | Callable[[], pd.DataFrame]) -> None:
    if callable(frame):
        frame = frame()
    if isinstance(frame, StreamedTable):
        _write_streamed_table(group, frame)
        return
    group.attrs[TABLE_ATTR] = True
    group.attrs["columns"] = [str(column) for column in frame.columns]
    group.attrs["rows"] = len(frame)
    for column in frame.columns:
        values = np.ascontiguousarray(frame[column].to_numpy())
        if values.dtype == object:
            raise TypeError(f"column {column!r} holds Python objects; tables store numbers only")
        if len(values):
            group.create_dataset(str(column), data=values, chunks=(min(len(values), 1 << 16),), **COMPRESSION)
        else:
            group.create_dataset(str(column), data=values)


def _write_streamed_table(group: h5py.Group, table: StreamedTable, rows_per_chunk: int = 1 << 16) -> None:
    columns: list[str] | None = None
    rows = 0
    for chunk in table.chunks:
        if columns is None:
            columns = [str(column) for column in chunk.columns]
            for column in columns:
                dtype = chunk[column].to_numpy().dtype
                if dtype.kind == "O":
                    raise TypeError(f"column {column!r} holds Python objects; tables store numbers only")
                group.create_dataset(
                    column, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(rows_per_chunk,), **COMPRESSION
                )
        elif [str(column) for column in chunk.columns] != columns:
            raise ValueError(f"chunk columns {list(chunk.columns)} differ from the first chunk's {columns}")
        count = len(chunk)
        for column in columns:
            dataset = group[column]
            dataset.resize((rows + count,))
            dataset[rows:] = chunk[column].to_numpy()
        rows += count
    if columns is None:
        raise ValueError("a streamed table needs at least one chunk (it may be empty) to know its columns")
    for name, compute in table.derived.items():
        first = compute(pd.DataFrame({column: group[column][:0] for column in columns}))
        dataset = group.create_dataset(
            name,
            shape=(rows,),
            maxshape=(None,),
            dtype=np.asarray(first).dtype,
            chunks=(rows_per_chunk,),
            **COMPRESSION,
        )
        for start in range(0, rows, rows_per_chunk):
            stop = min(start + rows_per_chunk, rows)
            dataset[start:stop] = compute(pd.DataFrame({column: group[column][start:stop] for column in columns}))
    group.attrs[TABLE_ATTR] = True
    group.attrs["columns"] = [*columns, *table.derived]
    group.attrs["rows"] = rows


def save(path: str | os.PathLike[str], result: Any) -> None:
    """Write what a stage's Python call returned into a run file, as its command would (atomically; the stage's group
    and every later one are replaced): :class:`pipeline.detect.Detections`, :class:`pipeline.link.Tracks` or
    :class:`pipeline.metrics.MovieResult`, each of which names its ``stage`` and gives its ``tables()``, ``attrs``,
    ``config`` and ``images()``."""
    from pipeline.config import to_mapping, to_toml

    config_toml = to_toml(to_mapping(result.config))
    write_stage(
        path, result.stage, result.tables(), attrs=result.attrs, config_toml=config_toml, images=result.images()
    )


def write_tables(path: str | os.PathLike[str], tables: Mapping[str, pd.DataFrame], attrs: Mapping[str, Any]) -> None:
    """Write a results file (not a run file: a φ-curve and its phase points, say) atomically: one group per table, as
    in a run file, and root attributes.

    Raises
    ------
    InputError
        If the folder cannot be written.
    """
    with atomic_file(path) as temporary, h5py.File(temporary, "w") as out:
        out.attrs["schema_version"] = SCHEMA_VERSION
        out.attrs["package_version"] = __version__
        for key, value in attrs.items():
            out.attrs[key] = value
        for name, frame in tables.items():
            _write_table(out.create_group(name), frame)


def write_table_file(table: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    """A table written to CSV or, for a ``.parquet`` path, Parquet, atomically (an interrupted write leaves the
    previous file as it was)."""
    with atomic_file(path) as temporary:
        if Path(path).suffix.lower() == ".parquet":
            table.to_parquet(temporary, index=False)
        else:
            table.to_csv(temporary, index=False)
