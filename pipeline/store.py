"""The HDF5 run file: one per movie, one group per stage, tables as groups of 1-D column datasets.

Layout (h5py, no PyTables)::

    /                 attributes: schema_version, package_version, config_<stage> (TOML text), input_path,
                      input_size, input_sha256, fps, mm_per_px, diameter_px, phi, ...
    /truth            table (synthetic runs only)
    /detections       table
    /tracks           table
    /metrics/<name>   tables frame_metrics, movie_metrics, gofr, zeta_hist

Stages come in the fixed order of :data:`STAGES`. Writing a stage replaces its group and every later stage's group
(their results no longer follow from what is in the file) and drops the later stages' ``config_*`` attributes.
Every write builds a new file beside the target and moves it into place with ``os.replace``: a write that fails or is
interrupted leaves the previous file exactly as it was.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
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
COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def publish(temporary: str | os.PathLike[str], target: str | os.PathLike[str]) -> None:
    """Move a finished temporary file onto its target in one step, with the permissions a new file would get.

    Temporary files are created private (mode 0600); the published file gets 0666 less the process's umask.
    """
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(temporary, 0o666 & ~mask)
    os.replace(temporary, target)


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

    def table(self, name: str) -> pd.DataFrame:
        """One table as a DataFrame, its columns in the order they were written.

        Raises
        ------
        InputError
            If the file holds no table of that name.
        """
        if name not in self.table_paths:
            have = ", ".join(self.table_paths) or "none"
            raise InputError(self.path, f"has no table '{name}' (tables in the file: {have})")
        with _open_for_reading(self.path) as handle:
            group = handle[self.table_paths[name]]
            order = [str(column) for column in group.attrs["columns"]]
            return pd.DataFrame({column: group[column][()] for column in order})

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
        If the file is missing, not HDF5, or not a grainpipe run file.
    """
    path = Path(path)
    with _open_for_reading(path) as handle:
        if "schema_version" not in handle.attrs:
            raise InputError(path, "is an HDF5 file but not a grainpipe run file (no schema_version)")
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


def write_stage(
    path: str | os.PathLike[str],
    stage: str,
    tables: Mapping[str, pd.DataFrame],
    attrs: Mapping[str, Any] | None = None,
    config_toml: str | None = None,
) -> None:
    """Write one stage's tables into a run file, atomically.

    Parameters
    ----------
    path
        The run file; created if it does not exist.
    stage
        One of :data:`STAGES`. Its group and those of later stages are replaced.
    tables
        Table name to DataFrame. A single table named like the stage is stored as the stage's group itself
        (``/truth``); otherwise each table is a subgroup (``/metrics/gofr``).
    attrs
        Root attributes to set (scalars, strings or 1-D arrays).
    config_toml
        The stage's full configuration as TOML text, kept as the root attribute ``config_<stage>``.

    Raises
    ------
    InputError
        If an existing file at ``path`` is not a run file, or the folder cannot be written.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; stages are {STAGES}")
    path = Path(path)
    later = STAGES[STAGES.index(stage) :]
    previous = open_run(path) if path.exists() else None
    if stage == STAGES[0]:
        previous = None  # the first stage starts a new run: nothing of an older one still follows from it
    folder = path.parent if str(path.parent) else Path(".")
    try:
        descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as error:
        raise InputError(path, f"cannot write here ({error.strerror})") from None
    os.close(descriptor)
    try:
        with h5py.File(temporary, "w") as out:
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
        publish(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _write_table(group: h5py.Group, frame: pd.DataFrame) -> None:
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
