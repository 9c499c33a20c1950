"""Lens distortion: a camera's image pixels and its pinhole pixels, and transfers between images.

A homography relates two images only when both cameras are pinholes. For a camera with
distortion (SIMPLE_RADIAL, RADIAL, OPENCV, ...) the homographies of QMALIGN hold between
*pinhole pixels*: where the same camera without its distortion would see a point,
``K @ cam_from_img(p)`` with the camera's own calibration matrix K. Keypoints, label maps,
segments and masks stay in each image's own pixels; ``ImageTransfer`` carries points and
rasters from one image's pixels to another's through the pinhole pixels of both. For cameras
without distortion pinhole pixels are the image's pixels, and every transfer is exactly the
plain homography of ``homography.py``.

Pixel coordinates follow COLMAP: the centre of the top-left pixel is (0.5, 0.5).
"""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap

from colmap_cd.kernel.homography import footprint, transfer, warp_image

# A point of pinhole pixels that does not come back within this distance after distortion and
# undistortion lies where the distortion polynomial folds over (far outside the image for mild
# distortion): it has no place in the image.
ROUND_TRIP_TOLERANCE_PX = 0.01
# Pinhole pixels farther than this fraction of the image's size outside the image's own
# footprint in pinhole pixels are not distorted at all (inf): nothing there is in the image,
# and the polynomial is least trustworthy there.
DOMAIN_MARGIN = 0.25
# ImageTransfer.source_coords with a distorted lens: exact every this many pixels, bilinear between.
LATTICE_PX = 4


def camera_from_db(camera) -> pycolmap.Camera:
    """A pycolmap.Camera from a database camera row (store.DbCamera)."""
    cam = pycolmap.Camera.create_from_model_name(camera.camera_id, camera.model, 1.0, camera.width, camera.height)
    cam.params = camera.params
    return cam


class Lens:
    """One camera's map between its image pixels and its pinhole pixels (same K, no distortion)."""

    def __init__(self, camera: pycolmap.Camera):
        self.camera = camera
        self.K = np.asarray(camera.calibration_matrix(), np.float64)
        self.size = (int(camera.width), int(camera.height))
        self._grid = None
        # Whether the lens moves any pixel, measured rather than read from the model name: an
        # OPENCV camera with zero coefficients is a pinhole.
        w, h = self.size
        probe = np.stack(np.meshgrid(np.linspace(0, w, 9), np.linspace(0, h, 9)), -1).reshape(-1, 2)
        self.distorted = bool(np.abs(self._undistort(probe) - probe).max() > 1e-6)
        if self.distorted:
            t = np.linspace(0, 1, 65)[:, None]
            border = np.concatenate([np.column_stack([t[:, 0] * w, np.zeros(len(t))]),
                                     np.column_stack([t[:, 0] * w, np.full(len(t), h)]),
                                     np.column_stack([np.zeros(len(t)), t[:, 0] * h]),
                                     np.column_stack([np.full(len(t), w), t[:, 0] * h])])
            seen = self._undistort(border)
            margin = DOMAIN_MARGIN * np.array([w, h], np.float64)
            self.domain = (seen.min(0) - margin, seen.max(0) + margin)  # pinhole pixels, (lo, hi)

    @classmethod
    def from_db(cls, camera) -> "Lens":
        return cls(camera_from_db(camera))

    def _undistort(self, points: np.ndarray) -> np.ndarray:
        normalized = np.asarray(self.camera.cam_from_img(np.ascontiguousarray(points, np.float64)), np.float64)
        return normalized @ self.K[:2, :2].T + self.K[:2, 2]

    def to_pinhole(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) image pixels -> (N, 2) pinhole pixels; non-finite points stay inf."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        if not self.distorted:
            return p.copy()
        out = np.full(p.shape, np.inf)
        ok = np.all(np.isfinite(p), axis=1)
        if ok.any():
            out[ok] = self._undistort(p[ok])
        return out

    def to_image(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pinhole pixels -> (N, 2) image pixels; inf where the lens has no image of the
        point (non-finite, far outside the image, or where the distortion folds over)."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        if not self.distorted:
            return p.copy()
        out = np.full(p.shape, np.inf)
        lo, hi = self.domain
        idx = np.nonzero(np.all((p >= lo) & (p <= hi), axis=1))[0]
        if len(idx) == 0:
            return out
        normalized = (p[idx] - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
        image = np.asarray(self.camera.img_from_cam(np.column_stack([normalized, np.ones(len(idx))])), np.float64)
        finite = np.all(np.isfinite(image), axis=1)
        back = np.full(image.shape, np.inf)
        back[finite] = self._undistort(image[finite])
        good = finite & (np.linalg.norm(back - p[idx], axis=1) <= ROUND_TRIP_TOLERANCE_PX)
        out[idx[good]] = image[good]
        return out

    def pinhole_grid(self) -> np.ndarray:
        """(h, w, 2) float64 pinhole pixels of every pixel centre of this camera's image."""
        if self._grid is None:
            w, h = self.size
            u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            self._grid = self.to_pinhole(np.column_stack([u.ravel(), v.ravel()])).reshape(h, w, 2)
        return self._grid


def lenses_by_image(images: dict, cameras: dict) -> dict[int, Lens]:
    """{image_id: Lens} from the store's images and cameras (one Lens per camera)."""
    by_camera = {cid: Lens.from_db(c) for cid, c in cameras.items()}
    return {image_id: by_camera[image.camera_id] for image_id, image in images.items()}


def _transfer_in_front(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Like homography.transfer, and inf where H sends the point behind (w <= 0)."""
    p = np.asarray(points, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        h = p @ H[:, :2].T + H[:, 2]
    out = np.full((len(p), 2), np.inf)
    front = h[:, 2] > 0
    out[front] = h[front, :2] / h[front, 2:3]
    out[~np.all(np.isfinite(out), axis=1)] = np.inf
    return out


class ImageTransfer:
    """target_from_source between two images' own pixels: the source lens undistorts, H (3, 3)
    takes source pinhole pixels to target pinhole pixels, the target lens distorts. A lens of
    None is a pinhole camera."""

    def __init__(self, H: np.ndarray, source: Lens | None = None, target: Lens | None = None):
        self.H = np.asarray(H, np.float64)
        self.source = source if source is not None and source.distorted else None
        self.target = target if target is not None and target.distorted else None
        self._source_coords = {}
        self._maps = {}

    @property
    def plain(self) -> bool:
        """Both cameras are pinholes: the transfer is the homography itself."""
        return self.source is None and self.target is None

    def inverse(self) -> "ImageTransfer":
        return ImageTransfer(np.linalg.inv(self.H), self.target, self.source)

    def source_pinhole(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) source image pixels -> the source's pinhole pixels, where H applies."""
        return self.source.to_pinhole(points) if self.source is not None else np.asarray(points, np.float64)

    def target_pinhole(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) target image pixels -> the target's pinhole pixels, where H lands."""
        return self.target.to_pinhole(points) if self.target is not None else np.asarray(points, np.float64)

    def points(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) source image pixels -> (N, 2) target image pixels (inf where none)."""
        if self.plain:
            return transfer(self.H, points)
        p = _transfer_in_front(self.H, self.source_pinhole(points))
        return self.target.to_image(p) if self.target is not None else p

    def source_coords(self, target_size) -> np.ndarray:
        """(h, w, 2) source image pixels seen by each pixel centre of the target image (inf
        where none): the inverse map a warp samples by.

        With a distorted lens the map is computed exactly on a lattice of every
        ``LATTICE_PX``-th pixel centre and interpolated bilinearly in between: the map is smooth
        (a homography and a low-order polynomial), so the interpolation is off by less than
        0.01 px (k1 = -0.12 at 4 px), and a sixteenth of the pixels go through the lens. Pixels next
        to a lattice node without a source get none either.
        """
        key = tuple(int(v) for v in target_size)
        if key not in self._source_coords:
            w, h = key
            rows, cols = (LATTICE_PX * np.arange(max(2, -(-(n - 1) // LATTICE_PX) + 1)) for n in (h, w))
            u, v = np.meshgrid(cols + 0.5, rows + 0.5)
            grid = np.column_stack([u.ravel(), v.ravel()])
            if self.target is not None:
                grid = self.target.to_pinhole(grid)
            p = _transfer_in_front(np.linalg.inv(self.H), grid)
            if self.source is not None:
                p = self.source.to_image(p)
            lattice = np.where(np.isfinite(p), p, np.nan).reshape(len(rows), len(cols), 2)
            from colmap_cd.kernel import lens_loops
            self._source_coords[key] = lens_loops.bilinear(lattice, LATTICE_PX, h, w)
        return self._source_coords[key]

    def _remap_maps(self, target_size) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap's (h, w) float32 x and y maps of source_coords, kept for every warp."""
        key = tuple(int(v) for v in target_size)
        if key not in self._maps:
            from colmap_cd.kernel import lens_loops
            self._maps[key] = lens_loops.remap_of(self.source_coords(target_size))
        return self._maps[key]

    def footprint(self, source_size, target_size) -> np.ndarray:
        """(h, w) bool: where the source image of size (w', h') lands in the target image."""
        if self.plain:
            return footprint(self.H, source_size, target_size)
        from colmap_cd.kernel import lens_loops
        return lens_loops.inside(self.source_coords(target_size), float(source_size[0]), float(source_size[1]))

    def warp(self, image: np.ndarray, target_size, nearest: bool = False) -> np.ndarray:
        """The source image (h', w'[, c]) resampled into the target's raster of size (w, h);
        pixels with no source are 0. nearest: nearest-neighbour (masks, labels)."""
        if self.plain:
            return warp_image(image, self.H, target_size, nearest)
        map_x, map_y = self._remap_maps(target_size)
        return cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
