"""Movie readers: every format read back exactly, streaming, frame ranges and regions, and broken files."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import tifffile

from pipeline.errors import InputError
from pipeline.readers import MovieBroken, Selection, open_movie, parse_frames
from synthetic.movie import MovieWriter
from tests.cine_files import write_cine


def frames(count=6, shape=(48, 64), dtype=np.uint8, seed=0):
    rng = np.random.default_rng(seed)
    top = np.iinfo(dtype).max if np.issubdtype(dtype, np.integer) else 1.0
    return [rng.integers(0, top, shape, endpoint=True).astype(dtype) for _ in range(count)]


def read_all(path, selection=None):
    with open_movie(path, selection) as movie:
        return [frame for _, frame in movie]


@pytest.mark.parametrize(
    ("suffix", "dtype"),
    [(".avi", np.uint8), (".tif", np.uint8), (".tif", np.uint16), (".h5", np.uint16), (".h5", np.float32)],
)
def test_written_movies_read_back_exactly(tmp_path, suffix, dtype):
    path = tmp_path / f"movie{suffix}"
    images = frames(dtype=dtype)
    with MovieWriter(path, images[0].shape, dtype, 840.0) as movie:
        for image in images:
            movie.write(image)
    with open_movie(path) as movie:
        assert len(movie) == 6 and movie.shape == (48, 64) and movie.dtype == dtype and not movie.colour
        got = list(movie)
    assert [index for index, _ in got] == list(range(6))
    assert all(np.array_equal(a, b) for (_, a), b in zip(got, images, strict=True))


def test_folder_of_images_in_natural_order(tmp_path):
    images = frames(count=12, dtype=np.uint16)
    for index, image in enumerate(images):
        cv2.imwrite(str(tmp_path / f"img{index}.png"), image)
    (tmp_path / "notes.txt").write_text("not an image")
    got = read_all(tmp_path)
    assert len(got) == 12 and all(np.array_equal(a, b) for a, b in zip(got, images, strict=True))


def test_colour_is_converted_to_grey_with_a_note(tmp_path):
    path = tmp_path / "colour.tif"
    rgb = np.zeros((2, 16, 16, 3), dtype=np.uint8)
    rgb[..., 0] = 200  # pure red
    tifffile.imwrite(path, rgb, photometric="rgb")
    with open_movie(path) as movie:
        assert movie.colour
        _, frame = next(iter(movie))
    assert frame.shape == (16, 16) and frame.dtype == np.uint8
    assert frame.min() == frame.max() == round(0.299 * 200)  # BT.601 luma of red


def test_colour_stored_in_separate_planes_is_converted_to_grey(tmp_path):
    """An RGB TIFF may hold its samples as three planes (3, height, width) per page, not as the last axis."""
    path = tmp_path / "planar.tif"
    planes = np.zeros((3, 16, 24), dtype=np.uint8)
    planes[1] = 100  # pure green
    tifffile.imwrite(path, planes, photometric="rgb", planarconfig="separate")
    with open_movie(path) as movie:
        assert movie.colour and movie.shape == (16, 24)
        _, frame = next(iter(movie))
    assert frame.shape == (16, 24) and frame.min() == frame.max() == round(0.587 * 100)


def test_frame_range_and_region(tmp_path):
    path = tmp_path / "movie.h5"
    images = frames(count=10)
    with h5py.File(path, "w") as handle:
        handle["frames"] = np.stack(images)
    selection = Selection(start=3, stop=7, rows=(10, 20), columns=(5, 45))
    with open_movie(path, selection) as movie:
        assert len(movie) == 4 and movie.shape == (10, 40)
        got = list(movie)
    assert [index for index, _ in got] == [3, 4, 5, 6]
    assert np.array_equal(got[0][1], images[3][10:20, 5:45])
    assert parse_frames("2:9") == (2, 9)
    with pytest.raises(InputError, match="selects no frame"):
        parse_frames("5:5")
    with pytest.raises(InputError, match="has 10 frames; the range ends at frame 12"):
        open_movie(path, Selection(start=0, stop=12))
    with pytest.raises(InputError, match="has 10 frames; the range starts at frame 10"):
        open_movie(path, Selection(start=10))
    with pytest.raises(InputError, match="region rows 40:60 is outside the frame"):
        open_movie(path, Selection(rows=(40, 60)))


def test_truncated_avi_reports_the_frame_where_it_breaks_after_delivering_the_rest(tmp_path):
    path = tmp_path / "movie.avi"
    images = frames(count=20, shape=(64, 64))
    with MovieWriter(path, images[0].shape, np.uint8, 840.0) as movie:
        for image in images:
            movie.write(image)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    delivered = []
    with pytest.raises(MovieBroken) as broken, open_movie(path) as movie:
        for index, frame in movie:
            delivered.append(index)
            assert np.array_equal(frame, images[index])
    assert 0 < broken.value.frame < 20 and delivered == list(range(broken.value.frame))
    assert f"at frame {broken.value.frame}" in str(broken.value) and str(path) in str(broken.value)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.avi", b"", "is empty (0 bytes)"),
        ("text.avi", b"this is not a movie\n" * 50, "is not a video OpenCV can open"),
        ("text.tif", b"this is not a tiff\n" * 50, "is not a readable TIFF"),
        ("text.h5", b"this is not hdf5\n" * 50, "is not a readable HDF5 file"),
        ("movie.xyz", b"data", "is not a movie format grainpipe reads"),
    ],
)
def test_bad_files_are_named_with_their_problem(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=re.escape(message)) as caught:
        open_movie(path)
    assert str(caught.value).startswith(str(path))


def test_missing_file_empty_folder_and_stack_without_frames(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_movie(tmp_path / "none.avi")
    with pytest.raises(InputError, match="folder with no"):
        open_movie(tmp_path)
    path = tmp_path / "stack.h5"
    with h5py.File(path, "w") as handle:
        handle["frames"] = np.zeros((0, 8, 8), dtype=np.uint8)
    with pytest.raises(InputError, match="holds no frames"):
        open_movie(path)
    with h5py.File(path, "w") as handle:
        handle["table"] = np.zeros(5)
    with pytest.raises(InputError, match="has no frame stack"):
        open_movie(path)


@pytest.mark.parametrize("dtype", [np.int32, np.uint32, np.bool_, np.complex64])
def test_pixels_of_a_type_no_camera_writes_are_refused(tmp_path, dtype):
    path = tmp_path / "stack.h5"
    with h5py.File(path, "w") as handle:
        handle["frames"] = np.zeros((2, 8, 8), dtype=dtype)
    with pytest.raises(InputError, match=f"holds {np.dtype(dtype)} pixels"):
        open_movie(path)


def _random_frames(dtype, high, count=5, shape=(24, 32), seed=0):
    return np.random.default_rng(seed).integers(0, high, (count, *shape)).astype(dtype)


@pytest.mark.parametrize(
    ("dtype", "high", "storage"),
    [(np.uint8, 256, "native"), (np.uint16, 65536, "native"), (np.uint16, 4096, "packed12")],
)
def test_cine_frames_rate_and_timestamps_read_back_exactly(tmp_path, dtype, high, storage):
    frames = _random_frames(dtype, high)
    path = write_cine(tmp_path / "movie.cine", frames, fps=840, storage=storage)
    with open_movie(path) as movie:
        assert len(movie) == 5 and movie.attrs["fps"] == 840.0 and movie.dtype == np.dtype(dtype)
        for index, frame in movie:
            assert np.array_equal(frame, frames[index])
        assert np.allclose(movie.timestamps_s, np.arange(5) / 840.0, atol=1e-9)
    with open_movie(path, Selection(start=2, stop=4, rows=(3, 10), columns=(5, 20))) as movie:
        assert [index for index, _ in movie] == [2, 3]


@pytest.mark.parametrize(("dtype", "high", "storage"), [(np.uint8, 256, "native"), (np.uint16, 4096, "packed12")])
def test_cine_reader_agrees_with_pims(tmp_path, dtype, high, storage):
    pims = pytest.importorskip("pims")
    frames = _random_frames(dtype, high, seed=1)
    path = write_cine(tmp_path / "movie.cine", frames, fps=840, storage=storage)
    reference = pims.Cine(str(path))
    try:
        assert reference.frame_rate == 840 and len(reference) == 5
        with open_movie(path) as movie:
            for index, frame in movie:
                assert np.array_equal(frame, np.asarray(reference[index]))
                # pims adds seconds since 1970 in floating point, which keeps only ~0.2 µs
                pims_s = reference.get_time_to_trigger(index) - reference.get_time_to_trigger(0)
                assert movie.timestamps_s[index] == pytest.approx(pims_s, abs=1e-6)
    finally:
        reference.close()


def test_a_truncated_cine_breaks_at_its_first_incomplete_frame(tmp_path):
    frames = _random_frames(np.uint8, 256, count=6)
    path = write_cine(tmp_path / "movie.cine", frames, fps=840)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 10])  # the last frame loses its end
    delivered = []
    with open_movie(path) as movie, pytest.raises(MovieBroken) as broken:
        for index, frame in movie:
            delivered.append(index)
            assert np.array_equal(frame, frames[index])
    assert broken.value.frame == 5 and delivered == [0, 1, 2, 3, 4]


def test_cines_grainpipe_cannot_read_are_named(tmp_path):
    text = tmp_path / "text.cine"
    text.write_bytes(b"no cine here\n" * 40)
    with pytest.raises(InputError, match="no 'CI' signature"):
        open_movie(text)
    ten_bit = write_cine(tmp_path / "ten.cine", _random_frames(np.uint16, 1024), fps=840, storage="packed10")
    with pytest.raises(InputError, match="10-bit packed"):
        open_movie(ten_bit)
    short = write_cine(tmp_path / "cut.cine", _random_frames(np.uint8, 256), fps=840)
    short.write_bytes(short.read_bytes()[:200])
    with pytest.raises(InputError, match="beyond the end of the file"):
        open_movie(short)


def _stack(dtype=np.uint16, high=65536, count=5, shape=(40, 56), seed=3):
    return np.random.default_rng(seed).integers(0, high, (count, *shape)).astype(dtype)


@pytest.mark.parametrize("compression", [None, "lzw", "zlib", "packbits"])
@pytest.mark.parametrize("bits", ["16", "12 in the low bits", "12 in the high bits"])
def test_compressed_tiffs_read_equal_to_their_pixels(tmp_path, compression, bits):
    stack = _stack(high=4096 if bits.startswith("12") else 65536)
    if bits == "12 in the high bits":
        stack = stack << 4  # what many 12-bit cameras write: values in steps of 16
    path = tmp_path / "movie.tif"
    tifffile.imwrite(path, stack, compression=compression, photometric="minisblack")
    assert np.array_equal(np.stack(read_all(path)), stack)


def test_jpeg_compressed_tiff_reads_as_its_decoder_gives_it(tmp_path):
    stack = _stack(np.uint8, 256, shape=(64, 64))
    path = tmp_path / "movie.tif"
    tifffile.imwrite(path, stack, compression="jpeg", photometric="minisblack")
    assert np.array_equal(np.stack(read_all(path)), tifffile.imread(path))


def test_imagej_hyperstack_and_bigtiff_read_frame_by_frame(tmp_path):
    stack = _stack()
    hyperstack = tmp_path / "hyper.tif"
    tifffile.imwrite(hyperstack, stack[:, None, None], imagej=True, metadata={"axes": "TZCYX"})
    big = tmp_path / "big.tif"
    tifffile.imwrite(big, stack, bigtiff=True, compression="zlib")
    for path in (hyperstack, big):
        assert np.array_equal(np.stack(read_all(path)), stack)


def test_folder_of_16_bit_pngs_reads_exactly(tmp_path):
    stack = _stack()
    for index, frame in enumerate(stack):
        cv2.imwrite(str(tmp_path / f"frame_{index}.png"), frame)
    with open_movie(tmp_path) as movie:
        assert movie.dtype == np.uint16
    assert np.array_equal(np.stack(read_all(tmp_path)), stack)


REAL = Path(__file__).parent / "data" / "real"


@pytest.mark.parametrize("name", ["cine_legacy.cine", "cine_781.cine"])
def test_real_phantom_cines_read_as_pims_reads_them(name):
    """Two cine files from real Phantom cameras (2008 and 2019), frame for frame as pims 0.7 reads them (its
    answer kept in ``cine_pims.json``: each frame's SHA-256, the frame rate and the times from the first frame)."""
    reference = json.loads((REAL / "cine_pims.json").read_text())[name]
    with open_movie(REAL / name) as movie:
        assert len(movie) == reference["frames"] and movie.attrs["fps"] == reference["frame_rate"]
        assert list(movie.shape) == reference["shape"] and movie.dtype == np.dtype(reference["dtype"])
        digests = [hashlib.sha256(np.ascontiguousarray(frame).tobytes()).hexdigest() for _, frame in movie]
        assert digests == reference["sha256"]
        assert np.allclose(movie.timestamps_s, reference["seconds_from_first"], rtol=0, atol=1e-6)


def test_a_virtual_hdf5_stack_reads_and_an_unwritten_one_is_refused(tmp_path):
    """A virtual dataset keeps its frames in other files (its own storage is empty): it is not an incomplete one."""
    frames = np.arange(3 * 4 * 5, dtype=np.uint8).reshape(3, 4, 5)
    with h5py.File(tmp_path / "source.h5", "w") as handle:
        handle["frames"] = frames
    layout = h5py.VirtualLayout(shape=frames.shape, dtype=frames.dtype)
    layout[:] = h5py.VirtualSource(str(tmp_path / "source.h5"), "frames", shape=frames.shape)
    with h5py.File(tmp_path / "virtual.h5", "w") as handle:
        handle.create_virtual_dataset("frames", layout)
    with open_movie(tmp_path / "virtual.h5") as movie:
        assert np.array_equal(np.stack([frame for _, frame in movie]), frames)
    with h5py.File(tmp_path / "unwritten.h5", "w") as handle:
        handle.create_dataset("frames", shape=(4, 4, 5), dtype="u1", chunks=(1, 4, 5))[:1] = frames[:1]  # 1 of 4
    with pytest.raises(InputError, match="is incomplete"):
        open_movie(tmp_path / "unwritten.h5")
