"""Images in the cd_ tables: masks as PNG blobs (uint8, 0 or 255, the image's full size), mean
query images as JPEG; homographies as 3x3 float64 row-major blobs."""

from __future__ import annotations

import cv2
import numpy as np


def encode_image(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, data = cv2.imencode(ext, image)
    if not ok:
        raise RuntimeError(f"could not encode an image as {ext}")
    return data.tobytes()


def decode_image(blob: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(blob, np.uint8), flags)


def decode_homography(blob: bytes) -> np.ndarray:
    """(3, 3) float64 H of a cd_alignments blob."""
    return np.frombuffer(blob, dtype=np.float64).reshape(3, 3)
