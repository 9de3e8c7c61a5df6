"""Phantom cine files written per Vision Research's published layout, for the reader's tests."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

SETUP_SIZE = 7240
"""Bytes of the SETUP structure of current cine versions; the reader uses its length field, not this number."""


SOFTWARE_VERSION = 702
"""The SETUP's software version (byte 800): the version whose SETUP ends with the cine name, as written here."""


def pack_12bit(pixels: np.ndarray) -> bytes:
    """Two 12-bit pixels in three bytes, most significant bits first."""
    pairs = pixels.astype(np.uint16).reshape(-1, 2)
    out = np.empty((len(pairs), 3), dtype=np.uint8)
    out[:, 0] = pairs[:, 0] >> 4
    out[:, 1] = ((pairs[:, 0] & 0x0F) << 4) | (pairs[:, 1] >> 8)
    out[:, 2] = pairs[:, 1] & 0xFF
    return out.tobytes()


def write_cine(path: Path, frames: np.ndarray, fps: int, storage: str = "native", start_s: float = 1.7e9) -> Path:
    """Write ``frames`` (n × height × width, uint8 or uint16) as a grey, uncompressed cine.

    ``storage`` is ``"native"`` (8- or 16-bit words, rows bottom-up), ``"packed12"`` (12-bit packed, top-down) or
    ``"packed10"`` (10-bit packed: five bytes per four pixels, here the first bytes of the 16-bit words).
    Image i is time-stamped ``start_s + i / fps`` seconds since 1970; exposures are half a frame.
    """
    count, height, width = frames.shape
    if storage == "packed12":
        images = [pack_12bit(frame) for frame in frames]
        bit_count = 16
    elif storage == "packed10":
        images = [frame.astype(np.uint16).tobytes()[: frame.size * 10 // 8] for frame in frames]
        bit_count = 16
    else:
        images = [np.ascontiguousarray(frame[::-1]).astype("<" + frame.dtype.str[1:]).tobytes() for frame in frames]
        bit_count = 8 * frames.dtype.itemsize
    off_bitmap = 44
    off_setup = off_bitmap + 40
    base = int(start_s) << 32  # TIME64: seconds in the high word, fractions of 2⁻³² s in the low word
    times = [base + round(k * 2**32 / fps) for k in range(count)]
    time_block = struct.pack("<IHH", 8 + 8 * count, 1002, 1) + struct.pack(f"<{count}Q", *times)
    exposure = int(2**32 / (2 * fps))
    exposure_block = struct.pack("<IHH", 8 + 4 * count, 1003, 0) + struct.pack(f"<{count}I", *[exposure] * count)
    off_offsets = off_setup + SETUP_SIZE + len(time_block) + len(exposure_block)
    first_image = off_offsets + 8 * count
    pointers, position = [], first_image
    for image in images:
        pointers.append(position)
        position += 8 + len(image)
    header = struct.pack(
        "<2sHHHiIiIIIIQ", b"CI", 44, 0, 1, 0, count, 0, count, off_bitmap, off_setup, off_offsets, times[0]
    )
    bitmap = struct.pack("<IiiHHIIiiII", 40, width, height, 1, bit_count, 0, len(images[0]), 0, 0, 0, 0)
    setup = bytearray(SETUP_SIZE)
    struct.pack_into("<H", setup, 142, SETUP_SIZE)
    struct.pack_into("<I", setup, 768, fps)
    struct.pack_into("<I", setup, 800, SOFTWARE_VERSION)
    with open(path, "wb") as handle:
        handle.write(header + bitmap + bytes(setup) + time_block + exposure_block)
        handle.write(struct.pack(f"<{count}Q", *pointers))
        for image in images:
            handle.write(struct.pack("<II", 8, len(image)) + image)
    return path
