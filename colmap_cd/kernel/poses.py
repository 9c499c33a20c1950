"""Camera poses: quaternions, camera centres and optical axes (world frame)."""

from __future__ import annotations

import numpy as np


def quaternions_to_rotations(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions w, x, y, z -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def centres_and_axes(R: np.ndarray, t: np.ndarray):
    """cam_from_world rotations (N, 3, 3) and translations (N, 3) -> camera centres in world
    (N, 3) and optical axes (viewing directions, unit, world) (N, 3)."""
    centres = -np.einsum("nji,nj->ni", R, t)
    return centres, R[:, 2, :]


def map_centres_and_axes(headers, image_ids):
    """Camera centres (N, 3) and optical axes (N, 3), world frame, of registered images
    (headers: the model's ModelHeaders)."""
    poses = np.array([headers.images[int(i)].cam_from_world for i in image_ids]).reshape(-1, 3, 4)
    return centres_and_axes(poses[:, :, :3], poses[:, :, 3])
