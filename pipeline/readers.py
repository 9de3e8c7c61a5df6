"""Movie readers: frames one at a time, as 2-D grey arrays, with memory independent of the movie's length.

Formats, by extension (a folder is an image sequence):

* ``.avi .mp4 .mov .mkv``: OpenCV (FFmpeg); colour frames are converted to grey (ITU-R BT.601 weights).
* ``.tif .tiff``: multi-page TIFF through tifffile, 8- or 16-bit (12-bit data in the low or the high bits of
  16-bit words is read as stored), one page per frame: ImageJ hyperstacks and BigTIFF, uncompressed or compressed
  (LZW, Deflate, PackBits, JPEG and the rest of imagecodecs' codecs).
* ``.h5 .hdf5``: an HDF5 frame stack, the dataset ``frames`` (frames × height × width) or the file's only 3-D
  dataset.
* ``.cine``: Phantom cine files (Vision Research), uncompressed 8- and 16-bit grey, 12-bit packed, or 24-bit colour;
  frame rate and per-frame timestamps from the file (:class:`CineReader`).
* a folder of numbered ``.png .tif .tiff .bmp`` images (8- or 16-bit), in natural order (``img2.png`` before
  ``img10.png``).

:func:`open_movie` checks that the file can be read and knows its frame count before any frame is used; iterating a
reader yields ``(index, frame)``. A file that breaks part-way (a truncated or corrupt movie) raises
:class:`MovieBroken` after the last good frame, naming the frame where it broke, so that the frames before it are not
lost to the caller.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import struct
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import tifffile

from pipeline.errors import InputError

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv")
TIFF_SUFFIXES = (".tif", ".tiff")
HDF5_SUFFIXES = (".h5", ".hdf5")
CINE_SUFFIXES = (".cine",)
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp")


@contextlib.contextmanager
def opencv_quiet() -> Iterator[None]:
    """OpenCV's own log (and FFmpeg's, through it) silenced for the block: grainpipe says what went wrong in one line
    of its own, and a warning OpenCV prints before it ("can't be used to capture by name") would make it two.
    FFmpeg's level is read from ``OPENCV_FFMPEG_LOGLEVEL`` when OpenCV's FFmpeg backend first starts; a value the
    user set is kept."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


class MovieBroken(InputError):
    """A movie that stops being readable at frame ``frame``; frames before it were delivered."""

    def __init__(self, source: str | os.PathLike[str], frame: int, problem: str) -> None:
        self.frame = frame
        self.reason = problem
        super().__init__(source, f"{problem} at frame {frame}")

    def __reduce__(self):
        return (type(self), (self.source, self.frame, self.reason))


@dataclass(frozen=True)
class Selection:
    """Which frames (``start`` ≤ index < ``stop``) and which region (rows, columns; None for all) to read."""

    start: int = 0
    stop: int | None = None
    rows: tuple[int, int] | None = None
    columns: tuple[int, int] | None = None


def parse_frames(text: str | None) -> tuple[int, int | None]:
    """A ``--frames A:B`` range (either end may be left out) as (start, stop).

    Examples
    --------
    >>> parse_frames("10:20"), parse_frames(":5"), parse_frames("3:"), parse_frames(None)
    ((10, 20), (0, 5), (3, None), (0, None))
    """
    if text is None:
        return 0, None
    match = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", text)
    if not match:
        raise InputError("--frames", f"'{text}' is not a range A:B of frame indices")
    start = int(match.group(1)) if match.group(1) else 0
    stop = int(match.group(2)) if match.group(2) else None
    if stop is not None and stop <= start:
        raise InputError("--frames", f"'{text}' selects no frame (the end must come after the start)")
    return start, stop


PIXEL_TYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32), np.dtype(np.float64))
"""Pixel types a movie may hold: 8- and 16-bit cameras, and the floating-point stacks of synthetic renders."""


class MovieReader(ABC):
    """A movie opened for reading. Iterate it for ``(index, frame)``; ``len()`` is the number of frames selected.

    Attributes
    ----------
    path, frame_count, shape, dtype, colour
        The file, its total number of frames, the selected region's (height, width), the pixel type, and whether the
        file stores colour (converted to grey on reading).
    attrs
        What the file says of itself: ``fps`` (video containers, HDF5 stacks), and ``diameter_px`` and ``mm_per_px``
        when an HDF5 stack carries them.
    """

    def __init__(self, path: Path, frame_count: int, shape: tuple[int, int], dtype: np.dtype, colour: bool) -> None:
        self.path = path
        self.frame_count = frame_count
        self.full_shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(dtype)
        self.colour = colour
        self.selection = Selection()
        self.attrs: dict[str, float] = {}
        self._resources: list = []

    def select(self, selection: Selection) -> MovieReader:
        """Restrict reading to a frame range and region; out-of-range requests are errors naming the file."""
        stop = self.frame_count if selection.stop is None else selection.stop
        if selection.start >= self.frame_count:
            raise InputError(self.path, f"has {self.frame_count} frames; the range starts at frame {selection.start}")
        if stop > self.frame_count:
            raise InputError(self.path, f"has {self.frame_count} frames; the range ends at frame {stop}")
        height, width = self.full_shape
        for name, span, size in (("rows", selection.rows, height), ("columns", selection.columns, width)):
            if span is not None and not (0 <= span[0] < span[1] <= size):
                raise InputError(self.path, f"region {name} {span[0]}:{span[1]} is outside the frame (0:{size})")
        self.selection = Selection(selection.start, stop, selection.rows, selection.columns)
        return self

    @property
    def shape(self) -> tuple[int, int]:
        rows = self.selection.rows or (0, self.full_shape[0])
        columns = self.selection.columns or (0, self.full_shape[1])
        return rows[1] - rows[0], columns[1] - columns[0]

    def __len__(self) -> int:
        stop = self.frame_count if self.selection.stop is None else self.selection.stop
        return stop - self.selection.start

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        return self.read(self.selection.start, self.selection.stop or self.frame_count)

    def read(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        """``(index, frame)`` for the frames ``start`` ≤ index < ``stop`` of the file, cut to the selected region; a
        reader may be read any number of times."""
        rows = slice(*self.selection.rows) if self.selection.rows else slice(None)
        columns = slice(*self.selection.columns) if self.selection.columns else slice(None)
        for index, frame in self._frames(start, stop):
            if frame.shape != self.full_shape:  # a damaged frame that decodes to something else
                raise MovieBroken(self.path, index, f"the frame is {frame.shape}, not the movie's {self.full_shape}")
            yield index, frame[rows, columns]

    def first_frame(self) -> np.ndarray:
        """The first selected frame (the one every estimate of the movie's spheres starts from)."""
        for _, frame in self.read(self.selection.start, self.selection.start + 1):
            return frame
        raise MovieBroken(self.path, self.selection.start, "the frame cannot be read")

    @abstractmethod
    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        """Frames ``start`` ≤ index < ``stop`` of the whole frame, grey."""

    def close(self) -> None:
        """Release the files the reader keeps open (TIFF and HDF5 keep theirs between frames)."""
        while self._resources:
            self._resources.pop().close()

    def __enter__(self) -> MovieReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _grey(frame: np.ndarray, order: str = "bgr") -> np.ndarray:
    """Grey from colour with the BT.601 weights 0.299 R + 0.587 G + 0.114 B; ``order`` is the channel order
    (OpenCV decodes BGR, TIFF stores RGB)."""
    if frame.ndim == 2:
        return frame
    alpha = frame.shape[2] == 4
    code = {
        ("bgr", False): cv2.COLOR_BGR2GRAY,
        ("bgr", True): cv2.COLOR_BGRA2GRAY,
        ("rgb", False): cv2.COLOR_RGB2GRAY,
        ("rgb", True): cv2.COLOR_RGBA2GRAY,
    }[(order, alpha)]
    return cv2.cvtColor(frame, code)


class _VideoReader(MovieReader):
    """AVI / MP4 / MOV through OpenCV's FFmpeg backend. A grey movie is read as stored (OpenCV's conversion to BGR
    would triple the pixels and take most of the decoding time); anything else is decoded to BGR and made grey."""

    def __init__(self, path: Path) -> None:
        capture = self._open(path, raw=True)
        if not capture.isOpened():
            raise InputError(path, "is not a video OpenCV can open (corrupt, empty or not a movie)")
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        size = (int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)))
        ok, first = capture.read()
        capture.release()
        self.raw = ok and first is not None and first.ndim == 2 and first.shape == size
        if ok and not self.raw:
            capture = self._open(path, raw=False)
            ok, first = capture.read()
            capture.release()
        if not ok or first is None:
            raise InputError(path, "holds no readable frame")
        if count <= 0:
            raise InputError(path, "does not state its number of frames")
        colour = first.ndim == 3 and not (
            np.array_equal(first[..., 0], first[..., 1]) and np.array_equal(first[..., 1], first[..., 2])
        )
        super().__init__(path, count, first.shape[:2], first.dtype, colour)
        if fps > 0:
            self.attrs["fps"] = fps

    @staticmethod
    def _open(path: Path, raw: bool) -> cv2.VideoCapture:
        with opencv_quiet():
            capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        if raw:
            capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        return capture

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        capture = self._open(self.path, raw=self.raw)
        try:
            if start:
                capture.set(cv2.CAP_PROP_POS_FRAMES, start)
            for index in range(start, stop):
                ok, frame = capture.read()
                if not ok or frame is None:
                    raise MovieBroken(self.path, index, "the movie ends or is corrupt")
                yield index, _grey(frame) if frame.ndim == 3 else frame
        finally:
            capture.release()


class _TiffReader(MovieReader):
    def __init__(self, path: Path) -> None:
        # tifffile raises many types for damaged files (struct.error for a header cut short, say).
        try:
            self._tiff = tifffile.TiffFile(path)
        except Exception as error:
            raise InputError(path, f"is not a readable TIFF ({error})") from None
        try:
            first = self._tiff.pages[0]
            shape, dtype = first.shape, first.dtype
            count = len(self._tiff.pages)
        except Exception as error:
            self._tiff.close()
            raise InputError(path, f"is not a readable TIFF ({error})") from None
        if not all(isinstance(extent, (int, np.integer)) and extent > 0 for extent in shape):
            self._tiff.close()
            raise InputError(path, f"is a damaged TIFF (its first page's shape is {shape})")
        colour = len(shape) == 3
        # RGB(A) pages hold their samples last (YXS) or, stored in separate planes, first (SYX).
        self._planar = colour and first.axes.startswith("S")
        samples = (shape[0] if self._planar else shape[-1]) if colour else 3
        if len(shape) not in (2, 3) or samples not in (3, 4) or dtype not in (np.uint8, np.uint16, np.float32):
            self._tiff.close()
            raise InputError(path, f"holds {dtype} pages of shape {shape}; frames must be 8- or 16-bit grey or RGB")
        super().__init__(path, count, shape[1:] if self._planar else shape[:2], dtype, colour)
        self._page_shape = shape
        self._resources.append(self._tiff)

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(start, stop):
            try:
                frame = self._tiff.pages[index].asarray()
            except Exception as error:  # tifffile raises many types for damaged pages
                problem = f"the page cannot be read: the file is truncated or damaged ({type(error).__name__})"
                raise MovieBroken(self.path, index, problem) from None
            if frame.shape != self._page_shape or frame.dtype != self.dtype:
                problem = f"the page is {frame.dtype} {frame.shape}, not the first page's: the file is damaged"
                raise MovieBroken(self.path, index, problem)
            if frame.ndim == 3:
                frame = _grey(np.ascontiguousarray(np.moveaxis(frame, 0, -1)) if self._planar else frame, "rgb")
            yield index, frame


def _stored_fraction(dataset: h5py.Dataset) -> float:
    """The fraction of a dataset's elements that were ever written (HDF5 fills the rest with zeros on reading): of
    its chunks for a chunked one, of its bytes for a contiguous one; 1 for an empty one, and for a virtual or
    external one, whose storage lies in other files."""
    if dataset.size == 0 or dataset.is_virtual or dataset.external:
        return 1.0
    if dataset.chunks is None:
        return min(1.0, dataset.id.get_storage_size() / (dataset.size * dataset.dtype.itemsize))
    grid = math.prod(-(-extent // chunk) for extent, chunk in zip(dataset.shape, dataset.chunks, strict=True))
    return min(1.0, dataset.id.get_num_chunks() / grid)


class _Hdf5Reader(MovieReader):
    def __init__(self, path: Path) -> None:
        try:
            self._file = h5py.File(path, "r")
        except OSError:
            raise InputError(path, "is not a readable HDF5 file") from None
        try:
            stacks = [name for name, item in self._file.items() if isinstance(item, h5py.Dataset) and item.ndim == 3]
            name = "frames" if "frames" in stacks else (stacks[0] if len(stacks) == 1 else None)
            if name is not None:
                self._frames_set = self._file[name]
                count, height, width = self._frames_set.shape
                stored = _stored_fraction(self._frames_set)
                known = {
                    key: float(self._frames_set.attrs[key])
                    for key in ("fps", "diameter_px", "mm_per_px")
                    if key in self._frames_set.attrs
                }
        except Exception as error:  # h5py raises OSError, RuntimeError, KeyError … for damaged metadata
            self._file.close()
            reason = str(error).split("(")[-1].rstrip(")") or type(error).__name__
            raise InputError(path, f"is a damaged HDF5 file ({reason})") from None
        if name is None:
            self._file.close()
            raise InputError(path, "has no frame stack (a 3-D dataset named 'frames', or a single 3-D dataset)")
        if stored < 1.0:
            self._file.close()
            raise InputError(
                path,
                f"is incomplete: its frame stack holds {count} frames by its shape, but only {stored:.1%} of them "
                "were ever written (a copy cut short, or a damaged file)",
            )
        super().__init__(path, count, (height, width), self._frames_set.dtype, False)
        self._resources.append(self._file)
        self.attrs.update(known)

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(start, stop):
            try:
                frame = self._frames_set[index]
            except Exception:  # h5py raises several types for a damaged chunk
                raise MovieBroken(self.path, index, "the frame cannot be read: the file is damaged") from None
            yield index, frame


class CineReader(MovieReader):
    """A Phantom cine file, read one frame at a time.

    The layout follows Vision Research's *Cine File Format* (little-endian, packed structures): a 44-byte
    CINEFILEHEADER (``"CI"``, compression, image count, and the offsets of the next three parts), a BITMAPINFOHEADER
    (width, height, bits per pixel), the camera SETUP (its own length at byte 142, the frame rate at 768), tagged
    blocks after the SETUP (1002: a TIME64 per image, 32.32 fixed-point seconds since 1970), and an array of 64-bit
    image offsets. Each image is an annotation (its size first, the image's byte count last) followed by the pixels:
    rows bottom-up for 8- and 16-bit data (as in a BMP), top-down for 12-bit packed data (two pixels in three bytes,
    high bits first).

    Attributes
    ----------
    timestamps_s
        Each frame's time in seconds from the first frame (from the file's TIME64 block), or None without it.
    """

    HEADER = struct.Struct("<2sHHHiIiIIIIQ")
    BITMAP = struct.Struct("<IiiHHIIiiII")
    SETUP_LENGTH_AT, SETUP_FRAME_RATE_AT, SETUP_MIN = 142, 768, 772
    TIME_ONLY_BLOCK = 1002

    def __init__(self, path: Path) -> None:
        self._file = open(path, "rb")  # kept open between frames; close() closes it
        self._size = os.fstat(self._file.fileno()).st_size
        try:
            self._open(path)
        except BaseException:
            self._file.close()
            raise
        self._resources.append(self._file)

    def _read_at(self, offset: int, size: int, what: str) -> bytes:
        # Offsets and sizes come from the file: a damaged one may point anywhere, or ask for more than there is.
        if not (0 <= offset and 0 <= size and offset + size <= self._size):
            raise InputError(self._path, f"is not a readable cine file: the {what} lies beyond the end of the file")
        self._file.seek(offset)
        return self._file.read(size)

    def _open(self, path: Path) -> None:
        self._path = path
        head = self._file.read(self.HEADER.size)
        if len(head) < self.HEADER.size or head[:2] != b"CI":
            raise InputError(path, "is not a Phantom cine file (no 'CI' signature)")
        (_, _, compression, _, _, _, _, count, off_bitmap, off_setup, off_offsets, _) = self.HEADER.unpack(head)
        (_, width, height, _, bits, _, _, _, _, _, _) = self.BITMAP.unpack(
            self._read_at(off_bitmap, self.BITMAP.size, "image header")
        )
        setup = self._read_at(off_setup, self.SETUP_MIN, "camera setup")
        (setup_length,) = struct.unpack_from("<H", setup, self.SETUP_LENGTH_AT)
        (frame_rate,) = struct.unpack_from("<I", setup, self.SETUP_FRAME_RATE_AT)
        if compression != 0:
            kind = {1: "JPEG-compressed", 2: "uninterpolated (raw colour)"}.get(
                compression, f"compression {compression}"
            )
            raise InputError(path, f"is a {kind} cine; grainpipe reads uncompressed cines (save as such in PCC)")
        if bits not in (8, 16, 24) or width <= 0 or height == 0:
            raise InputError(path, f"is a cine of {bits}-bit {width} × {height} images, which grainpipe does not read")
        self._width, self._height, self._bottom_up = width, abs(height), height > 0
        self._offsets = np.frombuffer(self._read_at(off_offsets, 8 * count, "image offset table"), "<u8")
        self.timestamps_s = self._timestamps(off_setup + setup_length, off_offsets, count)
        first = self._image_bytes(0) if count else None
        self._packed = False
        if first is not None:
            pixels = self._width * self._height
            stored_bits = 8 * len(first) // pixels
            if stored_bits == 10:
                raise InputError(path, "holds 10-bit packed images (log-encoded); save the cine as 16-bit in PCC")
            if stored_bits not in (8, 12, 16, 24):
                raise InputError(path, f"holds images of {8 * len(first) / pixels:g} bits per pixel")
            self._packed = stored_bits == 12
            self._dtype = np.dtype(np.uint8 if stored_bits in (8, 24) else np.uint16)
        else:
            self._dtype = np.dtype(np.uint8 if bits in (8, 24) else np.uint16)
        super().__init__(path, count, (self._height, self._width), self._dtype, bits == 24)
        if frame_rate > 0:
            self.attrs["fps"] = float(frame_rate)

    def _timestamps(self, start: int, stop: int, count: int) -> np.ndarray | None:
        offset = start
        while offset + 8 <= stop:
            block_size, kind, _ = struct.unpack("<IHH", self._read_at(offset, 8, "tagged block"))
            if block_size < 8:
                return None
            if kind == self.TIME_ONLY_BLOCK and block_size - 8 >= 8 * count:
                raw = np.frombuffer(self._read_at(offset + 8, 8 * count, "time block"), "<u8")
                if not count:
                    return np.zeros(0)
                # differences first, in integers: the absolute times (~2⁶² units of 2⁻³² s) overflow float precision
                return (raw.astype(np.int64) - np.int64(raw[0])).astype(np.float64) / 2.0**32
            offset += block_size
        return None

    def _image_bytes(self, index: int) -> bytes | None:
        """The pixel bytes of image ``index``, or None when the file ends before them (or its offsets are
        damaged)."""
        start = int(self._offsets[index])
        if not 0 <= start <= self._size - 8:
            return None
        self._file.seek(start)
        (annotation,) = struct.unpack("<I", self._file.read(4))
        if annotation < 8 or start + annotation > self._size:
            return None
        self._file.seek(start + annotation - 4)
        (size,) = struct.unpack("<I", self._file.read(4))
        if size == 0 or start + annotation + size > self._size:
            return None
        return self._file.read(size)

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(start, stop):
            data = self._image_bytes(index)
            pixels = self._width * self._height
            stored = {True: 3 * pixels // 2, False: pixels * (3 if self.colour else self._dtype.itemsize)}[self._packed]
            if data is None or len(data) != stored:
                raise MovieBroken(self.path, index, "the cine ends or is corrupt")
            if self._packed:
                frame = _unpack_12bit(np.frombuffer(data, np.uint8)).reshape(self._height, self._width)
            elif self.colour:
                frame = _grey(np.frombuffer(data, np.uint8).reshape(self._height, self._width, 3))
            else:
                frame = np.frombuffer(data, "<" + self._dtype.str[1:]).reshape(self._height, self._width)
            if self._bottom_up and not self._packed:
                frame = frame[::-1]
            yield index, np.ascontiguousarray(frame)


def _unpack_12bit(packed: np.ndarray) -> np.ndarray:
    """Two 12-bit pixels from every three bytes, most significant bits first: ``aaaaaaaa aaaabbbb bbbbbbbb``."""
    triples = packed.reshape(-1, 3).astype(np.uint16)
    out = np.empty((len(triples), 2), dtype=np.uint16)
    out[:, 0] = (triples[:, 0] << 4) | (triples[:, 1] >> 4)
    out[:, 1] = ((triples[:, 1] & 0x0F) << 8) | triples[:, 2]
    return out.ravel()


def _natural_key(path: Path) -> list[object]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


class _FolderReader(MovieReader):
    def __init__(self, path: Path) -> None:
        self._files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not self._files:
            raise InputError(path, f"is a folder with no {'/'.join(IMAGE_SUFFIXES)} images")
        first = self._read(self._files[0], 0)
        super().__init__(path, len(self._files), first.shape[:2], first.dtype, first.ndim == 3)

    def _read(self, file: Path, index: int) -> np.ndarray:
        frame = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if frame is None:
            raise MovieBroken(self.path, index, f"image {file.name} cannot be read")
        return frame

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(start, stop):
            frame = self._read(self._files[index], index)
            frame = _grey(frame) if frame.ndim == 3 else frame
            if frame.shape != self.full_shape:
                raise MovieBroken(self.path, index, f"image {self._files[index].name} has another size")
            yield index, frame


class ArrayMovie(MovieReader):
    """Frames held in memory (a 3-D array, frames × height × width, or a sequence of 2-D arrays of one shape and
    type) behind the reader interface, so that every stage treats them as it treats a movie file.

    Parameters
    ----------
    frames
        The frames; an iterator is read into a list once.
    fps
        The frame rate, if known (the search range of linking follows from it).
    name
        How errors name the frames.

    Examples
    --------
    >>> movie = ArrayMovie(np.zeros((3, 8, 8), np.uint8), fps=840.0)
    >>> len(movie), movie.shape, movie.attrs
    (3, (8, 8), {'fps': 840.0})
    """

    def __init__(self, frames, fps: float | None = None, name: str = "the frames given") -> None:
        stack = frames if isinstance(frames, np.ndarray) else list(frames)
        if not len(stack):
            raise InputError(name, "holds no frames")
        first = np.asarray(stack[0])
        if first.ndim != 2:
            raise InputError(name, f"frames must be 2-D grey images, not arrays of shape {first.shape}")
        self._stack = stack
        super().__init__(Path(name), len(stack), first.shape, first.dtype, False)
        if fps:
            self.attrs["fps"] = float(fps)

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(start, stop):
            frame = np.asarray(self._stack[index])
            if frame.dtype != self.dtype:  # the shape is checked for every reader (MovieReader.read)
                raise MovieBroken(self.path, index, f"frame {index} is {frame.dtype}, not {self.dtype} like frame 0")
            yield index, frame


class MappedMovie(MovieReader):
    """Another reader's frames passed through ``prepare`` (frame → frame of the same shape, float32), with the
    other's file, selection and attributes: how detection hands every stage the frames it prepared
    (:mod:`pipeline.detect.appearance`)."""

    def __init__(self, reader: MovieReader, prepare) -> None:
        super().__init__(reader.path, reader.frame_count, reader.full_shape, np.dtype(np.float32), reader.colour)
        self.inner = reader
        self.selection = reader.selection
        self.attrs = reader.attrs
        self.prepare = prepare

    def select(self, selection: Selection) -> MovieReader:
        self.selection = self.inner.select(selection).selection
        return self

    def read(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        for index, frame in self.inner.read(start, stop):
            yield index, self.prepare(frame)

    def _frames(self, start: int, stop: int) -> Iterator[tuple[int, np.ndarray]]:
        return self.inner._frames(start, stop)

    def close(self) -> None:
        self.inner.close()


def movie_of(source, selection: Selection | None = None) -> MovieReader:
    """A reader for a movie file or folder (:func:`open_movie`), a reader already open (with ``selection`` applied),
    or frames in memory (:class:`ArrayMovie`)."""
    if isinstance(source, MovieReader):
        return source.select(selection) if selection is not None else source
    if isinstance(source, (str, os.PathLike)):
        return open_movie(source, selection)
    return check_pixels(ArrayMovie(source)).select(selection or Selection())


def check_pixels(reader: MovieReader) -> MovieReader:
    """The reader, if its frames are of a pixel type grainpipe reads (:data:`PIXEL_TYPES`); else it is closed and an
    error names the file."""
    if reader.dtype not in PIXEL_TYPES:
        reader.close()
        raise InputError(
            reader.path, f"holds {reader.dtype} pixels; frames must be 8- or 16-bit unsigned integers or floating point"
        )
    return reader


def open_movie(path: str | os.PathLike[str], selection: Selection | None = None) -> MovieReader:
    """Open a movie for streaming; see the module's docstring for the formats.

    Raises
    ------
    InputError
        For a missing, empty or unreadable file, an unknown format, or a selection outside the movie.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir():
        reader: MovieReader = _FolderReader(path)
    else:
        if path.stat().st_size == 0:
            raise InputError(path, "is empty (0 bytes)")
        suffix = path.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            reader = _VideoReader(path)
        elif suffix in TIFF_SUFFIXES:
            reader = _TiffReader(path)
        elif suffix in HDF5_SUFFIXES:
            reader = _Hdf5Reader(path)
        elif suffix in CINE_SUFFIXES:
            reader = CineReader(path)
        else:
            known = ", ".join((*VIDEO_SUFFIXES, *TIFF_SUFFIXES, *HDF5_SUFFIXES, *CINE_SUFFIXES))
            raise InputError(path, f"is not a movie format grainpipe reads ({known}, or a folder of images)")
    if reader.frame_count == 0:
        reader.close()
        raise InputError(path, "holds no frames")
    return check_pixels(reader).select(selection or Selection())
