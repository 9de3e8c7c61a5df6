"""A long detection's committed chunks, kept beside its run file so that an interrupted run can resume.

``grainpipe detect MOVIE -o RUN.h5`` writes each chunk of its table, as it is detected, to ``RUN.h5.partial/`` — one
``.npz`` file per chunk, each written under a temporary name and renamed when complete, so a chunk on disk is always
whole, whatever interrupted the run (SIGINT, SIGKILL, a lost machine). The folder also holds the run's key: the
movie's fingerprint and every decision detection made, as JSON. ``--resume`` reads the chunks back if the key is the
same and detects from the frame after the last one; the table is then the one an uninterrupted run writes, row for
row and bit for bit, because each frame's detections depend on the frame and the decisions only. The run file itself
is written once, complete, at the end (:func:`pipeline.store.write_stage`), and the folder is then removed.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.errors import InputError
from pipeline.store import atomic_file

KEY_FILE = "key.json"
CHUNK_PATTERN = "chunk_{:06d}.npz"


def partial_folder(target: Path) -> Path:
    """Where the committed chunks of a detection into ``target`` are kept."""
    return target.with_name(target.name + ".partial")


def _plain(value: Any) -> Any:
    """A JSON-able form of a run attribute (numpy scalars and arrays to Python)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


class PartialDetection:
    """The committed chunks of one detection run (module docstring).

    Parameters
    ----------
    target
        The run file the detection writes.
    key
        What makes two runs the same run: the movie's fingerprint, the configuration and the decisions. Values must
        be JSON-able after numpy's scalars and arrays become Python's.
    """

    def __init__(self, target: Path, key: Mapping[str, Any]) -> None:
        self.folder = partial_folder(target)
        self.key = json.loads(json.dumps({name: _plain(value) for name, value in key.items()}, sort_keys=True))
        self._count = 0

    def resumed(self) -> tuple[list[pd.DataFrame], int, int]:
        """The chunks committed by an earlier run with the same key, the frames and the rows they cover.

        Raises
        ------
        InputError
            If there is nothing to resume, or what there is belongs to another movie or configuration.
        """
        key_file = self.folder / KEY_FILE
        if not key_file.is_file():
            raise InputError(self.folder, "holds no interrupted detection to resume (run without --resume)")
        try:
            recorded = json.loads(key_file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            raise InputError(key_file, f"cannot be read ({error}); remove {self.folder} and run again") from None
        if recorded.get("key") != self.key:
            changed = sorted(
                name
                for name in set(self.key) | set(recorded.get("key", {}))
                if self.key.get(name) != recorded.get("key", {}).get(name)
            )
            raise InputError(
                self.folder,
                f"is an interrupted detection of another movie or configuration (differs in {', '.join(changed)}); "
                "run without --resume to start again",
            )
        chunks, frames, rows = [], 0, 0
        for index in range(int(recorded.get("chunks", 0))):
            path = self.folder / CHUNK_PATTERN.format(index)
            try:
                with np.load(path) as data:
                    columns = [str(name) for name in data["columns"]]
                    chunk = pd.DataFrame({name: data[f"column_{k}"] for k, name in enumerate(columns)})
                    frames = int(data["frames_done"])
            except (OSError, KeyError, ValueError) as error:
                raise InputError(path, f"cannot be read ({error}); run without --resume to start again") from None
            chunks.append(chunk)
            rows += len(chunk)
        self._count = len(chunks)
        return chunks, frames, rows

    def start(self) -> bool:
        """Begin a new run: whatever an earlier one left is removed, and the key is written. Returns whether an
        interrupted run's chunks were removed."""
        earlier = any(self.folder.glob("chunk_*.npz")) if self.folder.is_dir() else False
        self.discard()
        self.folder.mkdir(parents=True)
        self._write_key()
        return earlier

    def commit(self, chunk: pd.DataFrame, frames_done: int) -> None:
        """Keep one more chunk, which ends with frame ``frames_done`` − 1 of the selection (a whole file, renamed
        into place), then the key with the new chunk count."""
        path = self.folder / CHUNK_PATTERN.format(self._count)
        columns = list(chunk.columns)
        arrays = {f"column_{k}": chunk[name].to_numpy() for k, name in enumerate(columns)}
        with atomic_file(path) as temporary, open(temporary, "wb") as handle:
            np.savez(handle, columns=np.array(columns), frames_done=np.int64(frames_done), **arrays)
        self._count += 1
        self._write_key()

    def _write_key(self) -> None:
        with atomic_file(self.folder / KEY_FILE) as temporary:
            Path(temporary).write_text(json.dumps({"key": self.key, "chunks": self._count}), encoding="utf-8")

    def discard(self) -> None:
        """Remove the folder (after the run file is complete, or to start again)."""
        if self.folder.is_dir():
            shutil.rmtree(self.folder)
        elif self.folder.exists():
            os.remove(self.folder)


def committed(chunks: Iterator[pd.DataFrame], partial: PartialDetection, frames_done: Any) -> Iterator[pd.DataFrame]:
    """``chunks`` passed through, each committed to ``partial`` first; ``frames_done()`` says how many frames of the
    selection the chunks so far cover."""
    for chunk in chunks:
        if len(chunk):
            partial.commit(chunk, frames_done())
        yield chunk
