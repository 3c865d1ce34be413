"""JPEG decode and resize on OpenCV's fast path.

Large sources are decoded with libjpeg's DCT scaling (`IMREAD_REDUCED_COLOR_2/4/8`)
when the target is at most that fraction of the source, then area-resized: close to a
full decode + INTER_AREA at a fraction of the cost.  Output is RGB uint8 HxWx3.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from base.errors import UserError

_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
# Start-of-frame markers that carry the image size (baseline, progressive, ...).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def configure_threads() -> None:
    """OpenCV threads off before any cv2 work: safe in forked and spawned workers alike."""
    cv2.setNumThreads(0)
    cv2.ocl.setUseOpenCL(False)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from the JPEG's SOF header, or None if it cannot be read."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if marker in _SOF:
            if pos + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return (h, w)
        pos += 2 + length
    return None


def decode_resized(data: bytes, size_hw: tuple[int, int], where: str) -> np.ndarray:
    """Decode JPEG bytes to RGB uint8 (H, W, 3) at `size_hw`; UserError naming `where`."""
    th, tw = size_hw
    src = jpeg_size(data)
    flag = cv2.IMREAD_COLOR
    if src is not None:
        for factor, reduced in _REDUCED:
            if src[0] >= th * factor and src[1] >= tw * factor:
                flag = reduced
                break
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise UserError(f"{where}: JPEG does not decode ({len(data)} bytes)")
    if img.shape[:2] != (th, tw):
        img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
    # cvtColor gives a fresh contiguous array (no negative strides for torch.from_numpy).
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
