"""Camera poses of the synthetic traversals.

A pose is stored as ``cam_from_world`` (R (3, 3), t (3,)) with COLMAP's camera axes
(x right, y down, z forward); ``centre = -R.T @ t`` and the optical axis is ``R[2]``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_cd.kernel.lens import Lens
from colmap_cd.tools.synth.scene import CAMERA_SPACING_M, MAP_CAMERA, QUERY_CAMERA, Scene

CAMERA_HEIGHT_M = 1.6
MAP_PITCH_RAD = 0.04  # slightly up, to see more of the facades


@dataclass
class View:
    """One image to render. ``time`` is 0 for the map traversal, 1 for queries; ``active``
    the changes in effect at time 1 when they arrive over time (None: every change)."""

    name: str
    R: np.ndarray  # (3, 3) cam_from_world rotation
    t: np.ndarray  # (3,) cam_from_world translation
    camera: dict  # map_camera(k1), QUERY_CAMERA or a phone_camera()
    time: int
    source: str = ""  # how it was generated (for the dataset README / debugging)
    # Photometric nuisances of this image (the hard preset draws them per query).
    exposure: float = 1.0  # gain on top of the time's exposure
    white_balance: tuple = (1.0, 1.0, 1.0)  # BGR gains
    blur_px: float = 0.0  # length of a linear motion blur, pixels (0: none)
    blur_angle_rad: float = 0.0
    jpeg_quality: int = 95
    active: frozenset | None = None

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def axis(self) -> np.ndarray:
        return self.R[2]


def intrinsics_matrix(camera: dict) -> np.ndarray:
    """(3, 3) K of a camera dict (any COLMAP model)."""
    return camera_lens(camera).K


def camera_lens(camera: dict) -> Lens:
    """The Lens of a camera dict (identity for pinholes), made once per camera and process."""
    return _lens(camera["model"], camera["width"], camera["height"], tuple(camera["params"]))


@functools.lru_cache(maxsize=512)
def _lens(model: str, width: int, height: int, params: tuple) -> Lens:
    cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, width, height)
    cam.params = list(params)
    return Lens(cam)


def map_camera(k1: float = 0.0) -> dict:
    """The map traversal's camera: MAP_CAMERA, or with radial distortion k1 a SIMPLE_RADIAL
    camera of the same focal length and principal point (k1 < 0: barrel distortion)."""
    if k1 == 0:
        return MAP_CAMERA
    return dict(MAP_CAMERA, model="SIMPLE_RADIAL", params=tuple(MAP_CAMERA["params"]) + (float(k1),))


def look(centre, yaw: float, pitch: float = 0.0, roll: float = 0.0):
    """cam_from_world (R, t) of an upright camera at ``centre`` looking along ``yaw`` (radians
    from +x towards +y), tilted up by ``pitch`` and rolled by ``roll``."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    right, down = (np.cos(roll) * right + np.sin(roll) * down,
                   -np.sin(roll) * right + np.cos(roll) * down)
    R = np.stack([right, down, forward])
    centre = np.asarray(centre, dtype=np.float64)
    return R, -R @ centre


def rotation_angle(R_a, R_b) -> float:
    """Angle in radians of the rotation R_a @ R_b.T."""
    c = (np.trace(R_a @ R_b.T) - 1) / 2
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def axis_angle_rotation(vec) -> np.ndarray:
    """Rodrigues: rotation matrix of the axis-angle vector ``vec`` (3,)."""
    theta = np.linalg.norm(vec)
    if theta < 1e-12:
        return np.eye(3)
    k = np.asarray(vec) / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def map_views(scene: Scene, rng: np.random.Generator, camera: dict = MAP_CAMERA) -> list[View]:
    """The t0 mapping traversal: every 2 m along the street, one view of each side."""
    views = []
    xs = np.arange(0.0, scene.length_m - 1e-6, CAMERA_SPACING_M)
    for i, x in enumerate(xs):
        for side, tag in ((+1, "L"), (-1, "R")):
            centre = [x + rng.normal(0, 0.1), rng.uniform(-0.3, 0.3),
                      CAMERA_HEIGHT_M + rng.normal(0, 0.03)]
            # Nearly level and upright, as the paper's 5-DOF alignment assumes.
            R, t = look(centre, side * np.pi / 2 + rng.normal(0, 0.08),
                        MAP_PITCH_RAD + rng.normal(0, 0.01), rng.normal(0, 0.005))
            views.append(View(f"map_{i:04d}_{tag}.jpg", R, t, camera, 0, f"x={x:.0f} side={tag}"))
    return views


def phone_camera(rng: np.random.Generator) -> dict:
    """A phone's camera as the hard preset draws one per query: focal length 500 px +- 20 %,
    the principal point up to 16 px off the centre, and one phone in three PINHOLE with fy
    within 3 % of fx."""
    f = QUERY_CAMERA["params"][0] * rng.uniform(0.8, 1.2)
    cx, cy = (np.array(QUERY_CAMERA["params"][1:3]) + rng.uniform(-16, 16, 2)).tolist()
    if rng.uniform() < 1 / 3:
        return dict(QUERY_CAMERA, model="PINHOLE", params=(f, f * rng.uniform(0.97, 1.03), cx, cy))
    return dict(QUERY_CAMERA, params=(f, cx, cy))


def with_phone_nuisances(view: View, rng: np.random.Generator) -> View:
    """``view`` as a phone takes it in the hard preset: its own camera (phone_camera), exposure
    x 0.6-1.6 (log-normal, sigma 0.25), white balance x 0.88-1.12 per channel, a linear motion
    blur of 3-9 px for three images in ten, JPEG quality 70-95."""
    blur = rng.uniform() < 0.3
    return View(view.name, view.R, view.t, phone_camera(rng), view.time, view.source,
                exposure=float(np.clip(np.exp(rng.normal(0, 0.25)), 0.6, 1.6)),
                white_balance=tuple(rng.uniform(0.88, 1.12, 3).tolist()),
                blur_px=float(rng.uniform(3, 9)) if blur else 0.0, blur_angle_rad=float(rng.uniform(0, np.pi)),
                jpeg_quality=int(rng.integers(70, 96)))


def perturbed(view: View, rng, max_offset_m: float, max_angle_rad: float):
    """A pose within max_offset_m and max_angle_rad of ``view``: mostly yaw, with the small
    pitch and roll (about 0.01 rad) of a phone held upright."""
    direction = rng.normal(size=3) * [1.0, 1.0, 0.2]
    direction /= np.linalg.norm(direction)
    centre = view.centre + direction * rng.uniform(0, max_offset_m)
    yaw = rng.uniform(-1, 1) * max_angle_rad
    small = rng.normal(0, 0.01, 2)
    delta = axis_angle_rotation([small[0], small[1], 0.0]) @ axis_angle_rotation([0, yaw, 0])
    R = delta @ view.R  # rotate in the camera frame: yaw about the camera's y (down) axis
    if rotation_angle(R, view.R) > max_angle_rad:
        R = axis_angle_rotation([0, yaw, 0]) @ view.R
    return R, -R @ centre


def query_views(scene: Scene, maps: list[View], hot: list[int], per_hot: int, rng) -> list[View]:
    """t1 queries: ``per_hot`` near each hot map view, one near every map view, and a few
    whose pose is beyond the pairing thresholds of every map view."""
    views = []

    def add(R, t, source):
        views.append(View(f"query_{len(views):04d}.jpg", R, t, QUERY_CAMERA, 1, source))

    for idx in hot:
        for _ in range(per_hot):
            add(*perturbed(maps[idx], rng, 0.85, 0.17), f"near {maps[idx].name} (hot)")
    for m in maps:
        add(*perturbed(m, rng, 0.6, 0.12), f"near {m.name}")
    centres = np.array([m.centre for m in maps])
    axes = np.array([m.axis for m in maps])
    beyond = 0
    while beyond < max(4, len(hot)):
        x = rng.uniform(0, scene.length_m)
        side = rng.choice([-1, 1])
        yaw = side * np.pi / 2 + rng.choice([-1, 1]) * rng.uniform(0.35, 0.7)
        R, t = look([x, rng.uniform(-3.5, 3.5), CAMERA_HEIGHT_M], yaw, MAP_PITCH_RAD)
        c = -R.T @ t
        close = np.linalg.norm(centres - c, axis=1) <= 1.0
        aligned = np.arccos(np.clip(axes @ R[2], -1, 1)) <= 0.2
        if not (close & aligned).any():
            add(R, t, "beyond the pairing thresholds of every map image")
            beyond += 1
    return views


def vps_pose(view: View, rng, position_sigma_m=0.03, rotation_sigma_rad=0.003):
    """The pose a positioning service would return: the true pose with a few cm of noise."""
    R = axis_angle_rotation(rng.normal(0, rotation_sigma_rad, 3)) @ view.R
    centre = view.centre + rng.normal(0, position_sigma_m, 3)
    return R, -R @ centre


def localization_views(scene: Scene, count: int, rng) -> list[View]:
    """Held-apart t1 images for localisation tests, anywhere along the street."""
    views = []
    for i in range(count):
        x = rng.uniform(1.0, scene.length_m - 1.0)
        side = rng.choice([-1, 1])
        R, t = look([x, rng.uniform(-1.5, 1.5), CAMERA_HEIGHT_M + rng.normal(0, 0.05)],
                    side * np.pi / 2 + rng.uniform(-0.35, 0.35), MAP_PITCH_RAD + rng.normal(0, 0.02))
        views.append(View(f"loc_{i:04d}.jpg", R, t, QUERY_CAMERA, 1, "localisation"))
    return views
