"""The working size: detect and compare judge a photo larger than ``working_size`` pixels on its
longer side at that size, and give its masks back at the photo's own size.

Their pixel options (search radii, blob, hole and segment sizes) hold in working pixels: for the
photos they were tuned on (640 to 1024 pixels wide) those are the photos' own, and a 3072 x 2048
phone photo is judged as its 1024 x 683 version would be, in a ninth of the time. Keypoints and
votes stay the photo's: a keypoint is the same row at any size, only its coordinates (x s) and
frame's scale are moved into the working frame; homographies between photos' pinhole pixels are
conjugated by the two scalings, and so are lenses (COLMAP's pixel convention, the top-left
corner at 0, and OpenCV's resize agree that scaling is x' = sx x, y' = sy y).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from colmap_cd.kernel.lens import Lens
from colmap_cd.kernel.pair_inputs import SideInputs


def working_size_of(size, working_size: int) -> tuple[int, int]:
    """(w', h') of a (w, h) photo judged at ``working_size`` on its longer side (0: its own)."""
    w, h = int(size[0]), int(size[1])
    if working_size <= 0 or max(w, h) <= working_size:
        return w, h
    s = working_size / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def scaling(photo_size, size) -> np.ndarray:
    """(2,) x and y factors from photo pixels to working pixels."""
    return np.array([size[0] / photo_size[0], size[1] / photo_size[1]], np.float64)


def resized(image: np.ndarray, size, labels: bool = False) -> np.ndarray:
    """An image (area-averaged) or a label or segment map (nearest) at ``size`` (w, h)."""
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    interpolation = cv2.INTER_NEAREST if labels else cv2.INTER_AREA
    if labels and image.dtype not in (np.uint8, np.uint16, np.float32):  # OpenCV's nearest takes no int32
        return image[_nearest_rows(image.shape[0], size[1])][:, _nearest_rows(image.shape[1], size[0])]
    return cv2.resize(image, tuple(int(v) for v in size), interpolation=interpolation)


def _nearest_rows(n: int, m: int) -> np.ndarray:
    """The source index of each of m samples of n, by pixel centres."""
    return np.minimum(((np.arange(m) + 0.5) * n / m).astype(np.int64), n - 1)


class ScaledLens:
    """A photo's lens seen in its working frame: working pixels are the photo's scaled by
    (sx, sy), and so are its pinhole pixels. Exact for every camera model, where a rescaled
    camera with one focal length could not scale x and y apart. Lens's interface as
    ImageTransfer uses it."""

    def __init__(self, photo: Lens, size):
        self.photo, self.size = photo, (int(size[0]), int(size[1]))
        self.scale = scaling(photo.size, self.size)
        self.distorted = photo.distorted

    def to_pinhole(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) working image pixels -> (N, 2) working pinhole pixels; non-finite stay inf."""
        return self.photo.to_pinhole(np.asarray(points, np.float64).reshape(-1, 2) / self.scale) * self.scale

    def to_image(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) working pinhole pixels -> (N, 2) working image pixels (inf where none)."""
        return self.photo.to_image(np.asarray(points, np.float64).reshape(-1, 2) / self.scale) * self.scale


def rescaled_lens(lens: Lens | None, size):
    """The lens of a photo in a working frame of ``size`` (w, h); None stays None."""
    if lens is None or lens.size == tuple(size):
        return lens
    return ScaledLens(lens, size)


def to_working(side: SideInputs, working_size: int) -> SideInputs:
    """The side's inputs in its working frame (itself when the photo is small enough).

    ``side`` is at the photo's size; its image-sized fields (gray, labels, segments) are
    resized; ``photo_size`` keeps the photo's (w, h). Segments are better computed on the
    working image than resized (``segments``: see detect and compare)."""
    size = working_size_of(side.size, working_size)
    if size == tuple(side.size):
        return side
    s = scaling(side.size, size)
    frames = side.frames.copy() if side.frames is not None else None
    if frames is not None:
        frames[:, 0] *= np.sqrt(s[0] * s[1])
    project = None
    if side.project is not None:
        def project(xyz, _project=side.project):
            return _project(xyz) * s
    return replace(side, kp=side.kp * s, frames=frames, size=size, photo_size=tuple(side.size),
                   gray=resized(side.gray, size) if side.gray is not None else None,
                   labels=resized(side.labels, size, labels=True) if side.labels is not None else None,
                   segments=resized(side.segments, size, labels=True) if side.segments is not None else None,
                   lens=rescaled_lens(side.lens, size), project=project)


def _to_working(side: SideInputs) -> np.ndarray:
    """(3, 3) working_from_photo pixels of a side."""
    return np.diag([*scaling(side.photo_size or side.size, side.size), 1.0])


def homography_to_working(target_from_source: np.ndarray, target: SideInputs, source: SideInputs) -> np.ndarray:
    """(3, 3) target_from_source between the photos' pinhole pixels -> between working pixels."""
    return _to_working(target) @ np.asarray(target_from_source, np.float64) @ np.linalg.inv(_to_working(source))


def homography_to_photo(target_from_source: np.ndarray, target: SideInputs, source: SideInputs) -> np.ndarray:
    """The inverse of homography_to_working: between working pixels -> between the photos'."""
    return np.linalg.inv(_to_working(target)) @ np.asarray(target_from_source, np.float64) @ _to_working(source)


def mask_to_photo(mask: np.ndarray, side: SideInputs) -> np.ndarray:
    """A working-size mask of the side at its photo's size (nearest)."""
    return resized(mask, side.photo_size, labels=True) if side.photo_size is not None else mask


def offset_to_photo(offset, side: SideInputs) -> tuple:
    """(dx, dy) in the side's working pixels -> its photo's pixels."""
    if side.photo_size is None:
        return tuple(map(float, offset))
    return tuple(map(float, np.asarray(offset, np.float64) / scaling(side.photo_size, side.size)))
