"""Ground-truth geometry of the synthetic street: pixel correspondences between two views
from the known scene and poses (for checking alignments)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap

from colmap_cd.db.store import Store
from colmap_cd.formats import read_intrinsics, read_poses
from colmap_cd.kernel.lens import ImageTransfer, lenses_by_image
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.stages.align import alignments
from colmap_cd.tools.synth.cameras import View, camera_lens, intrinsics_matrix
from colmap_cd.tools.synth.render import pixel_rays, ray_cast
from colmap_cd.tools.synth.scene import Scene, build_scene


def facade_correspondences(scene: Scene, view_a: View, view_b: View, step: int = 8,
                           depth_tolerance: float = 0.02):
    """Pixels of view_a on building facades, and where the same 3D points appear in view_b.

    Samples view_a every ``step`` pixels (at pixel centres), keeps hits on facades (class
    building) that view_b sees unoccluded (its own ray hits the same quad at the same depth).
    Each view sees the scene at its own time. Returns (points_a (N, 2), points_b (N, 2)) in
    COLMAP's pixel convention.
    """
    Ka, Kb = intrinsics_matrix(view_a.camera), intrinsics_matrix(view_b.camera)
    lens_a, lens_b = camera_lens(view_a.camera), camera_lens(view_b.camera)
    wa, ha = view_a.camera["width"], view_a.camera["height"]
    wb, hb = view_b.camera["width"], view_b.camera["height"]
    rays_a = pixel_rays(Ka, wa, ha, lens_a)
    (layer_a,) = ray_cast(scene.quads, [scene.members(view_a.time, False)], scene.alphas, Ka,
                          view_a.R, view_a.t, wa, ha, rays_a, lens_a)
    (layer_b,) = ray_cast(scene.quads, [scene.members(view_b.time, False)], scene.alphas, Kb,
                          view_b.R, view_b.t, wb, hb, lens=lens_b)
    building = np.array([q.label == ADE20K_ID["building"] for q in scene.quads] + [False])
    rows, cols = np.mgrid[step // 2:ha:step, step // 2:wa:step]
    rows, cols = rows.ravel(), cols.ravel()
    quad = layer_a.quad_index[rows, cols]
    keep = building[quad]
    rows, cols, quad = rows[keep], cols[keep], quad[keep]
    rays = rays_a[rows, cols].astype(np.float64)
    points_cam_a = rays * layer_a.depth[rows, cols, None]
    world = (points_cam_a - view_a.t) @ view_a.R  # R^T (p - t)
    cam_b = world @ view_b.R.T + view_b.t
    in_front = cam_b[:, 2] > 0.1
    proj = cam_b @ Kb.T
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_b = lens_b.to_image(proj[:, :2] / proj[:, 2:3])
    inside = in_front & (xy_b[:, 0] >= 0) & (xy_b[:, 0] < wb) & (xy_b[:, 1] >= 0) & (xy_b[:, 1] < hb)
    xy_b, cam_b, quad = xy_b[inside], cam_b[inside], quad[inside]
    pa = np.column_stack([cols[inside] + 0.5, rows[inside] + 0.5])
    ib = np.clip(np.floor(xy_b).astype(int), 0, [wb - 1, hb - 1])
    seen_quad = layer_b.quad_index[ib[:, 1], ib[:, 0]]
    seen_depth = layer_b.depth[ib[:, 1], ib[:, 0]]
    visible = (seen_quad == quad) & (np.abs(seen_depth - cam_b[:, 2]) < depth_tolerance * cam_b[:, 2])
    return pa[visible], xy_b[visible]


def pair_transfer_errors(street: Path, ws) -> dict[int, float]:
    """Median ground-truth transfer error (pixels) of every aligned pair of workspace ``ws``
    built on the sample street ``street``: {pair_id: error}. Facade points from the known
    scene and the queries' true poses."""
    summary = json.loads((street / "summary.json").read_text())
    scene = build_scene(summary["seed"], summary["size"], summary.get("preset", "default"),
                        summary.get("rebuilt", "facade"))
    true = {e.name: e for e in read_poses(street / "gt" / "queries_poses_true.txt")}
    intr = {e.name: e for e in read_intrinsics(street / "queries" / "intrinsics.txt")}
    model = pycolmap.Reconstruction(ws.sparse)
    with Store(ws.database) as s:
        images = s.images()
        names = {i.image_id: i.name for i in images.values()}
        lens = lenses_by_image(images, s.cameras())
        rows = alignments(s)
    out = {}
    for row in rows:
        qname, mimage = names[row["query_image_id"]], model.images[row["map_image_id"]]
        q, qi = true[qname], intr[qname]
        vq = View(qname, q.cam_from_world.rotation.matrix(), q.tvec,
                  dict(model=qi.model, width=qi.width, height=qi.height, params=tuple(qi.params)), 1)
        cam = model.cameras[mimage.camera_id]
        pose = mimage.cam_from_world()
        vm = View(mimage.name, pose.rotation.matrix(), np.asarray(pose.translation).reshape(3),
                  dict(model=cam.model.name, width=cam.width, height=cam.height, params=tuple(cam.params)), 0)
        pq, pm = facade_correspondences(scene, vq, vm)
        if len(pq):
            to_map = ImageTransfer(row["H"], lens[row["query_image_id"]], lens[row["map_image_id"]])
            out[row["pair_id"]] = float(np.median(np.linalg.norm(to_map.points(pq) - pm, axis=1)))
    return out
