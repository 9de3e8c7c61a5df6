"""Movie writers for rendered frames: lossless AVI (uncompressed or FFV1; MJPG on request), multi-page TIFF and an
HDF5 frame stack.

A writer writes to a temporary file beside the target and moves it into place only when every frame is written, so
a failed render never leaves a partial movie and never touches an existing one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import h5py
import numpy as np
import tifffile

from pipeline.errors import InputError
from pipeline.readers import opencv_quiet
from pipeline.store import publish

AVI_CODECS = {"raw": 0, "ffv1": cv2.VideoWriter_fourcc(*"FFV1"), "mjpg": cv2.VideoWriter_fourcc(*"MJPG")}
"""Codec name → fourcc. ``raw`` (uncompressed) and ``ffv1`` are lossless; ``mjpg`` is lossy."""
FORMATS = (".avi", ".tif", ".tiff", ".h5", ".hdf5")


def check_movie_target(path: Path, dtype: np.dtype, codec: str) -> None:
    """Refuse, before any work, a movie that cannot hold frames of ``dtype`` or an unknown codec."""
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise InputError(path, f"movies are written as {', '.join(FORMATS)}, not '{suffix or 'no extension'}'")
    if codec not in AVI_CODECS:
        raise InputError("--codec", f"'{codec}' is not one of {', '.join(AVI_CODECS)}")
    if suffix == ".avi" and np.dtype(dtype) != np.uint8:
        raise InputError(path, "AVI holds 8-bit frames only: write 12-, 16-bit or floating-point frames to .tif or .h5")
    if suffix in (".tif", ".tiff") and np.dtype(dtype) == np.float32:
        raise InputError(path, "frames without quantization or saturation are floating point: write them to .h5")


class MovieWriter:
    """Write frames of one shape and dtype to ``path`` (format by extension), atomically.

    Parameters
    ----------
    path
        Target movie file.
    shape
        (height, width) of every frame.
    dtype
        uint8, uint16 or float32.
    fps
        Frame rate stored in the file.
    codec
        AVI codec: ``raw``, ``ffv1`` or ``mjpg``.
    attrs
        Metadata for the HDF5 stack (ignored by AVI and TIFF).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        shape: tuple[int, int],
        dtype: np.dtype,
        fps: float,
        codec: str = "raw",
        attrs: dict[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        check_movie_target(self.path, dtype, codec)
        self.shape = shape
        self.dtype = np.dtype(dtype)
        self.fps = fps
        self.codec = codec
        self.attrs = attrs or {}
        self.count = 0
        self.suffix = self.path.suffix.lower()
        folder = self.path.parent if str(self.path.parent) else Path(".")
        descriptor, name = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=f".tmp{self.suffix}", dir=folder)
        os.close(descriptor)
        self.temporary = Path(name)
        self._handle: Any = None

    def __enter__(self) -> MovieWriter:
        height, width = self.shape
        if self.suffix == ".avi":
            with opencv_quiet():
                self._handle = cv2.VideoWriter(
                    str(self.temporary), cv2.CAP_FFMPEG, AVI_CODECS[self.codec], self.fps, (width, height), False
                )
            if not self._handle.isOpened():
                self.temporary.unlink(missing_ok=True)
                raise InputError(self.path, f"OpenCV cannot write AVI with codec '{self.codec}' here")
        elif self.suffix in (".tif", ".tiff"):
            self._handle = tifffile.TiffWriter(self.temporary, bigtiff=True)
        else:
            self._file = h5py.File(self.temporary, "w")
            self._handle = self._file.create_dataset(
                "frames",
                shape=(0, height, width),
                maxshape=(None, height, width),
                dtype=self.dtype,
                chunks=(1, height, width),
            )
            for key, value in {"fps": self.fps, **self.attrs}.items():
                self._handle.attrs[key] = value
        return self

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != self.shape or frame.dtype != self.dtype:
            raise ValueError(f"frame {self.count} is {frame.shape} {frame.dtype}, not {self.shape} {self.dtype}")
        if self.suffix == ".avi":
            self._handle.write(frame)
        elif self.suffix in (".tif", ".tiff"):
            self._handle.write(frame, contiguous=True, metadata=None)
        else:
            self._handle.resize(self.count + 1, axis=0)
            self._handle[self.count] = frame
        self.count += 1

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        try:
            if self.suffix == ".avi":
                self._handle.release()
            elif self.suffix in (".tif", ".tiff"):
                self._handle.close()
            else:
                self._file.close()
        finally:
            if kind is None and self.count > 0:
                publish(self.temporary, self.path)
            else:
                self.temporary.unlink(missing_ok=True)
