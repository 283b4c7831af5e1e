"""A PNG encoder for small RGB images (the sky), so that a participant's worker never imports
imageio and Pillow (~5 MB of its resident memory) to encode one 4 x 128 gradient.

The format (ISO/IEC 15948): the signature, then chunks of (length, type, data, CRC-32 of type
and data): IHDR (size, 8-bit depth, colour type 2 = RGB), IDAT (the zlib stream of every
scanline prefixed by its filter type, 0 = none) and an empty IEND."""

from __future__ import annotations

import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def encode_rgb(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 image."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"an (H, W, 3) uint8 image, not {image.dtype} {image.shape}")
    height, width = image.shape[:2]
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    rows = np.concatenate((np.zeros((height, 1), np.uint8), image.reshape(height, -1)), axis=1)
    return (
        SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 9))
        + _chunk(b"IEND", b"")
    )
