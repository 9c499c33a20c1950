"""``--semantics geometry``: ground and sky label maps from the map's own geometry, no model.

Without a segmentation model every pixel counts as change evidence, and the street itself (road
and pavement, whose texture changes with wear, wetness and light) and the sky are where most
false changes come from. Both can be found from what a COLMAP map already has:

  ground  The map is metric and its cameras upright (COLMAP's image y axis points down), so
          "up" is the mean of the map cameras' -y axes in world coordinates. The ground under
          a camera is the horizontal plane at the ``GROUND_QUANTILE`` quantile of the heights of
          the map's points within ``LOCAL_RADIUS_M`` of it: the road itself where it has points,
          the foot of the facades where it has none (a plain asphalt road often has hardly any;
          a plane fitted to the few it has can be a slice through the facades instead). Local,
          because streets slope. A pixel is ``road`` when its ray meets that plane in front of
          the nearest structure in its cell: the 3D points ``CLEARANCE_M`` above the ground
          projected into the image (a map image's own points; for a query, the map's points
          around its VPS pose), a z-buffer of ``CELL_PX`` cells, each empty cell taking the
          nearest depth of the cells around it, and every cell the nearest of those above it
          in its column (a facade stands on the ground: its lower part is there even where it
          has no points).
  sky     A pixel is ``sky`` when its ray points above the horizon and it lies above the highest
          structure cell of its column (one cell of margin).

Every other pixel is ``building``, which no default excludes. Cars, people and trees have no
geometric signature here; they count as change evidence as with ``none``. Label maps are ADE20K
ids like the other backends', so ``--exclude`` applies as usual. The images need poses: map
images from the model, queries from their VPS poses (``cd_queries``).
"""

from __future__ import annotations

import numpy as np
import pycolmap

from colmap_cd.errors import InputError
from colmap_cd.kernel.lens import Lens, lenses_by_image
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID

GROUND_QUANTILE = 0.02
CLEARANCE_M = 0.3  # points this far above the ground are structure
LOCAL_RADIUS_M = 25.0
MIN_LOCAL_POINTS = 50  # fewer points around a camera: the whole map's quantile
STRUCTURE_RANGE_M = 80.0  # map points farther from a query than this are not projected into it
CELL_PX = 16
FILL_CELLS = 5  # a cell without points takes the nearest structure within this many cells (square)


def up_direction(model: pycolmap.Reconstruction) -> np.ndarray:
    """(3,) unit world up: the mean of the registered images' -y camera axes."""
    axes = [-im.cam_from_world().rotation.matrix()[1] for im in model.images.values() if im.has_pose]
    if not axes:
        raise InputError("--semantics geometry: the map has no posed images")
    up = np.mean(axes, axis=0)
    return up / np.linalg.norm(up)


class GeometrySemantics:
    """Ground and sky labels of a workspace's map and query images (see the module)."""

    spec = "geometry"

    @classmethod
    def from_workspace(cls, ws) -> GeometrySemantics:
        from colmap_cd.colmap.sift_view import stage_model_dir
        from colmap_cd.colmap.workspace import read_model
        from colmap_cd.db.store import Store
        with Store(ws.database, readonly=True) as store:
            return cls(read_model(stage_model_dir(ws, store)), store)

    def __init__(self, model: pycolmap.Reconstruction, store):
        from scipy.spatial import cKDTree
        self.up = up_direction(model)
        self.xyz = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)
        if len(self.xyz) < MIN_LOCAL_POINTS:
            raise InputError(f"--semantics geometry: the map has {len(self.xyz)} 3D points")
        self.heights = self.xyz @ self.up
        self.tree = cKDTree(self.xyz)
        self.lenses = lenses_by_image(store.images(), store.cameras())
        self.poses: dict[str, tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = {}
        for i, im in model.images.items():
            if not im.has_pose:
                continue
            observed = np.array([model.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()])
            pose = im.cam_from_world()
            self.poses[im.name] = (i, pose.rotation.matrix(), np.asarray(pose.translation).reshape(3),
                                   observed.reshape(-1, 3))
        names = {image_id: image.name for image_id, image in store.images().items()}
        for image_id, R, t in zip(*store.query_poses()):
            self.poses.setdefault(names[int(image_id)], (int(image_id), R, t, None))

    def ground_height(self, centre: np.ndarray) -> float:
        """Height (along up) of the ground under a camera at centre (3,)."""
        near = self.tree.query_ball_point(centre, LOCAL_RADIUS_M)
        heights = self.heights[near] if len(near) >= MIN_LOCAL_POINTS else self.heights
        return float(np.quantile(heights, GROUND_QUANTILE))

    def predict(self, name: str, image: np.ndarray) -> np.ndarray:
        if name not in self.poses:
            raise InputError(f"--semantics geometry: image {name!r} has no pose (not a map image or a query)")
        image_id, R, t, observed = self.poses[name]
        lens: Lens = self.lenses[image_id]
        w, h = lens.size
        if image.shape[:2] != (h, w):
            raise InputError(f"the image is {image.shape[1]}x{image.shape[0]}, its camera {w}x{h}", path=name)
        centre = -R.T @ t
        ground = self.ground_height(centre)
        if observed is None:  # a query: the map's points around its pose
            observed = self.xyz[self.tree.query_ball_point(centre, STRUCTURE_RANGE_M)]
        structure = observed[observed @ self.up - ground > CLEARANCE_M]
        return label_map(lens, R, t, self.up, ground, structure)


def label_map(lens: Lens, R: np.ndarray, t: np.ndarray, up: np.ndarray, ground: float,
              structure: np.ndarray) -> np.ndarray:
    """(h, w) uint8 ADE20K ids (road, sky, building) of a camera at cam_from_world (R, t) with
    the ground plane up . X = ground and structure points (K, 3) above it."""
    from scipy.ndimage import minimum_filter
    w, h = lens.size
    rows, cols = -(-h // CELL_PX), -(-w // CELL_PX)
    # Nearest structure depth per cell (a z-buffer of the points), inf where none.
    cam = structure @ R.T + t
    cam = cam[cam[:, 2] > 0.1]
    depth = np.full((rows, cols), np.inf)
    if len(cam):
        pix = np.asarray(lens.camera.img_from_cam(cam), np.float64)
        inside = np.all(np.isfinite(pix), axis=1) & (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & \
            (pix[:, 1] < h)
        r, c = (pix[inside, 1] // CELL_PX).astype(int), (pix[inside, 0] // CELL_PX).astype(int)
        np.minimum.at(depth, (r, c), cam[inside, 2])
    # Textureless walls have no points: the structure around them stands for them; and a
    # facade goes down to the ground, so below a structure cell the ground is no farther.
    depth = minimum_filter(depth, size=FILL_CELLS, mode="nearest")
    reaches = np.minimum.accumulate(depth, axis=0)
    # Each pixel's ray (camera frame, z = 1) and where it meets the ground, as a depth.
    pinhole = lens.pinhole_grid()
    ray = np.concatenate([(pinhole - lens.K[:2, 2]) / np.diag(lens.K)[:2], np.ones((h, w, 1))], axis=2)
    up_cam = R @ up
    below = ground - up @ (-R.T @ t)  # the ground's height relative to the camera: < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        ground_depth = below / (ray @ up_cam)
    ground_depth = np.where(ground_depth > 0, ground_depth, np.inf)
    cell_depth = np.repeat(np.repeat(reaches, CELL_PX, 0), CELL_PX, 1)[:h, :w]
    labels = np.full((h, w), ADE20K_ID["building"], np.uint8)
    labels[np.isfinite(ground_depth) & (ground_depth < cell_depth)] = ADE20K_ID["road"]
    # Sky: above the horizon and above the column's highest structure cell, less one cell.
    has = np.isfinite(depth)
    top_cell = np.where(has.any(0), has.argmax(0), rows)
    top_px = np.repeat(np.maximum(top_cell - 1, 0) * CELL_PX, CELL_PX)[:w]
    above = np.arange(h)[:, None] < top_px[None]
    labels[above & (ray @ up_cam > 0)] = ADE20K_ID["sky"]
    return labels
