"""Map augmentation: re-map the changed areas by SfM and merge them into the filtered map (the
``remap`` command; the paper's "Map Augmentation" and the supplementary's "SFM to Map
Alignment").

1. The changed area: the map images significantly changed (at least 5 % of their 3D-backed
   features on changed 3D points, the ``evidence`` stage's states) and the query images paired with them by
   QMGIPS, split into sites: queries linked when their VPS centres are within ``site_radius_m`` and their optical
   axes within ``site_max_angle_rad`` (one stretch of one facade). SfM over a whole street at
   once joins sites that cannot see each other through repeated facades: on the sample street
   one model held both sides of the street and 30 m of it, and half its cameras were 7-18 m
   from their VPS positions after alignment.
2. Per site, incremental SfM (``pycolmap.incremental_mapping``) over its queries, from their
   rows of the workspace database copied with their ids into a scratch database (exhaustive
   matching there, so the workspace database gets no new rows); intrinsics are the queries'
   own and kept fixed. Every sub-model with at least ``min_images`` cameras is aligned on its
   own; it is in its own frame and scale.
3. Alignment of each sub-model to the map: the scale is the median, over pairs of registered queries, of the
   distance between their VPS camera centres over the distance between their sub-model
   centres; then 3D-3D LO-RANSAC between the scaled sub-model centres and the VPS centres
   (``pycolmap.estimate_sim3d_robust``, ``map_from_sub``); its rotation replaced by the mean of
   what the inliers' VPS orientations say (``align_rotation``; centres along one facade leave
   the rotation about that line free), scale and translation refitted; then ICP (Open3D) from the
   sub-model's points to the map's unchanged points of the area, kept only when it lowers
   the inlier RMSE without lowering the fitness and moves no camera by more than
   ``icp_max_distance_m``. Point-to-plane ICP (the issue's first choice) slides along the
   planar facades of a street: on the sample it moved sub-models by 1.5-7.6 m. Point-to-point
   (the default) stays put, but ICP between two sparse SIFT clouds with no common keypoints is
   a weak refinement: on the sample the Sim3 alone put the cameras 0.6-1.4 cm from their true
   positions and ICP 0.8-5 cm (``--icp none`` skips it).
4. Merge into the filtered map (the export with every marked observation removed): the
   queries' cameras and images with their aligned poses, and the sub-model's points; each new
   keypoint matched (mutual ratio test) to a keypoint of its paired map images whose 3D point
   is still in the map and reprojects within ``tie_max_error_px`` joins that point's track.
   Bundle adjustment then refines the new images and points with the map's points constant
   (the map's images are not in the problem), so the new part settles onto the map; a
   sub-model tied by fewer than ``MIN_TIES`` map points keeps two of its poses fixed instead.
The merged model is written to a temporary folder and renamed.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap

from colmap_cd.colmap.models import filter_model, observations_of, write_model_atomically
from colmap_cd.colmap.outputs import check_output_folder
from colmap_cd.colmap.sift_view import stage_model_dir, view_point_ids_from
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import CAMERA_SENSOR, Store, storage_faults
from colmap_cd.errors import DegenerateError, InputError
from colmap_cd.formats import validate_image_name
from colmap_cd.kernel.matching import mutual_ratio_matches
from colmap_cd.kernel.poses import centres_and_axes
from colmap_cd.options import StageOptions, option, option_of
from colmap_cd.stages.evidence import SIGNIFICANT_FRACTION, point_changes, significant_images
from colmap_cd.stages.export import ExportOptions
from colmap_cd.stages.stage import run_stage

log = logging.getLogger(__name__)


@dataclass
class RemapOptions(StageOptions):
    output: str = option("", "model folder to write", flag="--out", required=True, metavar="OUT")
    images: str | None = option(None, "folder of the query images; none: as recorded at ingestion",
                                metavar="DIR")
    significant_fraction: float = option(SIGNIFICANT_FRACTION, "share of a map image's 3D-backed features that "
                                         "makes it significantly changed", flag="--significant")
    min_images: int = option(3, "registered queries a sub-model needs")
    site_radius_m: float = option(3.0, "queries of one site are within this distance", unit="m")
    site_max_angle_deg: float = option(float(np.degrees(0.5)), "and within this optical axis angle",
                                       unit="degrees")
    sim3_max_error_m: float = option(0.5, "Sim3 RANSAC threshold between camera centres", unit="m")
    min_inlier_share: float = option(0.7, "share of a sub-model's cameras within that threshold, or it is dropped")
    # Camera centres along one line (a stretch of one facade) leave the Sim3's rotation free
    # about that line (docs/design.md).
    rotation_from: str = option("orientations", "the rotation of map_from_sub: orientations (from the VPS "
                                "orientations of the Sim3's inlier cameras) or centres (the Sim3's own)",
                                choices=("orientations", "centres"))
    icp: str = option("point", "ICP after the Sim3 alignment, kept only when it improves the fit",
                      choices=("point", "plane", "none"))
    icp_max_distance_m: float = option(0.1, "ICP's correspondence distance", unit="m")
    tie_max_error_px: float = option(4.0, "a new point ties to a map point within this reprojection error",
                                     unit="px")
    tie_max_distance_m: float = option(0.1, "and within this distance", unit="m")
    overwrite: bool = option(False, "replace an existing OUT")
    text: bool = option_of(ExportOptions, "text")
    seed: int = option(0, "random seed of the RANSAC")

    @property
    def site_max_angle_rad(self) -> float:
        return float(np.radians(self.site_max_angle_deg))

    def check(self):
        self.output = str(self.output)
        self.require("output", bool(self.output), "must name a folder")
        self.require("significant_fraction", 0 < self.significant_fraction <= 1, "must be in (0, 1]")
        self.require("min_images", self.min_images >= 3, "must be at least 3")
        self.require("sim3_max_error_m", self.sim3_max_error_m > 0, "must be positive")
        self.require("icp_max_distance_m", self.icp_max_distance_m > 0, "must be positive")
        self.require("icp", self.icp in ("point", "plane", "none"), "must be point, plane or none")
        self.require("rotation_from", self.rotation_from in ("orientations", "centres"),
                     "must be orientations or centres")


# --- alignment ------------------------------------------------------------------------------------

def median_scale(sub_centres: np.ndarray, map_centres: np.ndarray, min_baseline: float = 1e-6) -> float:
    """Median over all pairs (i, j) of |map_i - map_j| / |sub_i - sub_j|; (N, 3) each."""
    i, j = np.triu_indices(len(sub_centres), 1)
    d_sub = np.linalg.norm(sub_centres[i] - sub_centres[j], axis=1)
    d_map = np.linalg.norm(map_centres[i] - map_centres[j], axis=1)
    ok = d_sub > min_baseline * max(d_sub.max(initial=0), 1e-12)
    if not ok.any():
        raise DegenerateError("the sub-model's cameras all sit at one point: no scale can be estimated")
    return float(np.median(d_map[ok] / d_sub[ok]))


def sim3_from(scale: float, R: np.ndarray, t: np.ndarray) -> pycolmap.Sim3d:
    rotation = pycolmap.Rotation3d(np.asarray(R, np.float64))
    return pycolmap.Sim3d(scale, rotation, np.asarray(t, np.float64).reshape(3, 1))


def apply_sim3(sim3: pycolmap.Sim3d, points: np.ndarray) -> np.ndarray:
    """(N, 3) points through a Sim3d (tgt = s R x + t)."""
    m = sim3.matrix()
    return points @ m[:, :3].T + m[:, 3]


def align_centres(sub_centres: np.ndarray, map_centres: np.ndarray, max_error_m: float, seed: int = 0):
    """map_from_sub (pycolmap.Sim3d) from corresponding camera centres (N, 3): the median of
    scale ratios first, then LO-RANSAC on the scaled centres. Returns (sim3, inlier mask (N,),
    median scale)."""
    scale = median_scale(sub_centres, map_centres)
    options = pycolmap.RANSACOptions()
    options.max_error = max_error_m
    options.random_seed = seed
    result = pycolmap.estimate_sim3d_robust(sub_centres * scale, map_centres, options)
    if result is None:
        raise DegenerateError("3D-3D RANSAC found no similarity between the sub-model's and the VPS camera centres")
    found = result["tgt_from_src"]
    map_from_sub = sim3_from(found.scale * scale, found.rotation.matrix(), np.asarray(found.translation).reshape(3))
    residuals = np.linalg.norm(apply_sim3(map_from_sub, sub_centres) - map_centres, axis=1)
    return map_from_sub, residuals <= max_error_m, scale


def align_rotation(cam_from_sub: np.ndarray, cam_from_map: np.ndarray, sub_centres: np.ndarray,
                   map_centres: np.ndarray) -> pycolmap.Sim3d:
    """map_from_sub whose rotation is the chordal mean of what each camera's rotations say
    (cam_from_map = cam_from_sub sub_from_map, so map_from_sub = cam_from_map^T cam_from_sub),
    then scale and translation by least squares on the centres (N, 3) under that rotation.
    cam_from_sub, cam_from_map: (N, 3, 3) rotations of the same cameras."""
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", cam_from_map, cam_from_sub))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    a = sub_centres @ R.T
    a_mean, b_mean = a.mean(0), map_centres.mean(0)
    spread = float(((a - a_mean) ** 2).sum())
    scale = float(((a - a_mean) * (map_centres - b_mean)).sum()) / spread if spread > 0 else 1.0
    return sim3_from(scale, R, b_mean - scale * a_mean)


@dataclass
class IcpResult:
    correction: np.ndarray  # (4, 4) map_from_map: applied to the aligned sub-model when accepted
    accepted: bool
    fitness_before: float  # share of source points with a target point within the distance
    fitness: float
    rmse_before_m: float
    rmse_m: float
    max_camera_move_m: float


def icp_refine(source: np.ndarray, target: np.ndarray, cameras: np.ndarray, max_distance_m: float,
               method: str = "point") -> IcpResult:
    """ICP (Open3D, point-to-point or point-to-plane) of source (N, 3) onto target (M, 3), both
    in map coordinates; accepted when the inlier RMSE drops, the fitness does not, and no
    camera centre of (K, 3) moves by more than max_distance_m."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    src, tgt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points = o3d.utility.Vector3dVector(np.asarray(source, np.float64))
    tgt.points = o3d.utility.Vector3dVector(np.asarray(target, np.float64))
    if method == "plane":
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * max_distance_m, max_nn=30))
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint()
    before = reg.evaluate_registration(src, tgt, max_distance_m, np.eye(4))
    result = reg.registration_icp(src, tgt, max_distance_m, np.eye(4), estimation,
                                  reg.ICPConvergenceCriteria(max_iteration=50))
    T = np.asarray(result.transformation)
    move = float(np.linalg.norm(cameras @ T[:3, :3].T + T[:3, 3] - cameras, axis=1).max(initial=0))
    accepted = (result.inlier_rmse < before.inlier_rmse and result.fitness >= before.fitness
                and move <= max_distance_m)
    return IcpResult(T, accepted, float(before.fitness), float(result.fitness), float(before.inlier_rmse),
                     float(result.inlier_rmse), move)


# --- the changed area and its SfM -----------------------------------------------------------------

def changed_area(ws: Workspace, store: Store, fraction: float) -> tuple[list[int], list[int]]:
    """(significantly changed map image ids, query image ids paired with them)."""
    changed_points = (r.point3D_id for r in point_changes(store, changed_only=True))
    shares = significant_images(ws, stage_model_dir(ws, store), changed_points, fraction, view_point_ids_from(store))
    changed = sorted(i for i, share in shares.items() if share[3])
    changed_set = set(changed)
    queries = sorted({q for q, m in store.pair_image_ids() if m in changed_set})
    return changed, queries


def split_sites(centres: np.ndarray, axes: np.ndarray, radius_m: float, max_angle_rad: float) -> list[np.ndarray]:
    """Connected components of cameras (N, 3) centres and (N, 3) unit axes, two being linked
    when within radius_m and max_angle_rad of each other: index arrays, largest first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree
    pairs = cKDTree(centres).query_pairs(radius_m, output_type="ndarray") if len(centres) else np.zeros((0, 2), int)
    pairs = pairs[np.einsum("ij,ij->i", axes[pairs[:, 0]], axes[pairs[:, 1]]) >= np.cos(max_angle_rad)]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(centres),) * 2)
    _, labels = connected_components(graph, directed=False)
    sites = [np.nonzero(labels == k)[0] for k in np.unique(labels)]
    return sorted(sites, key=len, reverse=True)


def sub_models(store: Store, query_ids: list[int], image_paths: dict[int, Path], options: RemapOptions,
               scratch: Path) -> list[pycolmap.Reconstruction]:
    """Incremental SfM over the query images of one site (their database rows copied into a
    scratch database): every model with at least ``min_images`` cameras, image ids as in the
    workspace."""
    database = scratch / "database.db"
    pycolmap.Database.open(str(database)).close()  # COLMAP's schema
    copy_images_to(store, database, query_ids)
    images = scratch / "images"
    names = store.images()
    for image_id in query_ids:
        link = images / names[image_id].name
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(image_paths[image_id].resolve(), link)
    pycolmap.set_random_seed(options.seed)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    pycolmap.match_exhaustive(database, verification_options=verification, device=pycolmap.Device.cpu)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.ba_refine_focal_length = False  # the queries' intrinsics are known
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.random_seed = options.seed
    mapping.min_model_size = options.min_images
    (scratch / "sparse").mkdir()
    models = pycolmap.incremental_mapping(database, images, scratch / "sparse", mapping)
    return [r for r in models.values() if r.num_reg_images() >= options.min_images]


@dataclass
class AlignedSubModel:
    model: pycolmap.Reconstruction  # transformed into the map's frame
    map_from_sub: pycolmap.Sim3d  # before the ICP correction
    scale: float  # the median of scale ratios
    sim3_inliers: int
    icp: IcpResult | None
    centre_error_m: np.ndarray  # (N,) distance of each camera centre to its VPS position


def align_sub_model(sub: pycolmap.Reconstruction, vps_centres: dict[int, np.ndarray],
                    vps_rotations: dict[int, np.ndarray], map_points: np.ndarray,
                    options: RemapOptions) -> AlignedSubModel | None:
    """Align one sub-model to the map (median scale, Sim3 RANSAC on camera centres, the
    rotation from the inliers' VPS orientations (``rotation_from``; vps_rotations: (3, 3)
    cam_from_world), ICP onto the map's unchanged points of the area, (P, 3)); None when too few
    of its cameras agree with their VPS positions (``min_inlier_share``)."""
    registered = sorted(sub.reg_image_ids())
    sub_centres = np.array([sub.images[i].projection_center() for i in registered])
    target = np.array([vps_centres[i] for i in registered])
    try:
        map_from_sub, inliers, scale = align_centres(sub_centres, target, options.sim3_max_error_m, options.seed)
    except DegenerateError as e:
        log.info("sub-model of %d cameras dropped: %s", len(registered), e)
        return None
    if inliers.mean() < options.min_inlier_share:
        log.info("sub-model of %d cameras dropped: %d agree with their VPS positions within %g m",
                 len(registered), int(inliers.sum()), options.sim3_max_error_m)
        return None
    if options.rotation_from == "orientations":
        kept = [i for i, ok in zip(registered, inliers) if ok]
        map_from_sub = align_rotation(np.array([sub.images[i].cam_from_world().rotation.matrix() for i in kept]),
                                      np.array([vps_rotations[i] for i in kept]), sub_centres[inliers], target[inliers])
    sub.transform(map_from_sub)
    source = np.array([p.xyz for p in sub.points3D.values()]).reshape(-1, 3)
    icp = None
    if options.icp != "none" and len(map_points) >= 10 and len(source) >= 10:
        cameras = np.array([sub.images[i].projection_center() for i in registered])
        icp = icp_refine(source, map_points, cameras, options.icp_max_distance_m, options.icp)
        if icp.accepted:
            sub.transform(sim3_from(1.0, icp.correction[:3, :3], icp.correction[:3, 3]))
    error = np.linalg.norm(np.array([sub.images[i].projection_center() for i in registered]) - target, axis=1)
    return AlignedSubModel(sub, map_from_sub, scale, int(inliers.sum()), icp, error)


# --- merge -----------------------------------------------------------------------------------------

MIN_TIES = 3  # map points a sub-model needs tied before bundle adjustment may move it


def merge(filtered: pycolmap.Reconstruction, subs: list[pycolmap.Reconstruction], store: Store,
          paired_map_images: dict[int, list[int]], tie_max_error_px: float, tie_max_distance_m: float) -> dict:
    """Add the aligned sub-models' cameras, images and points to ``filtered`` in place, tie
    new keypoints to the map's points, and bundle-adjust the new part with the map's points
    constant. Returns counts."""
    new_ids, new_points = [], 0
    for sub in subs:
        for image_id in sorted(sub.reg_image_ids()):
            image = sub.images[image_id]
            camera = sub.cameras[image.camera_id]  # the workspace's camera: ids were kept
            if not filtered.exists_camera(camera.camera_id):
                filtered.add_camera_with_trivial_rig(camera)
            keypoints = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
            new = pycolmap.Image(name=image.name, keypoints=keypoints, camera_id=camera.camera_id, image_id=image_id)
            filtered.add_image_with_trivial_frame(new, image.cam_from_world())
            new_ids.append(image_id)
        for point in sub.points3D.values():
            track = pycolmap.Track()
            for el in point.track.elements:
                track.add_element(el.image_id, el.point2D_idx)
            filtered.add_point3D(point.xyz, track, point.color)
            new_points += 1
    tied_points = _tie_to_map(filtered, store, new_ids, paired_map_images, tie_max_error_px, tie_max_distance_m)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in new_ids:
        config.add_image(image_id)
        config.set_constant_cam_intrinsics(filtered.images[image_id].camera_id)
    for point_id in tied_points:
        config.add_constant_point(point_id)
    # Each sub-model is its own part of the problem: one held by fewer than MIN_TIES map points
    # keeps two of its aligned poses fixed instead (a single point leaves it free to turn).
    held = 0
    for sub in subs:
        ids = set(sub.reg_image_ids())
        ties = sum(any(el.image_id in ids for el in filtered.points3D[p].track.elements) for p in tied_points)
        if ties < MIN_TIES:
            held += 1
            for image_id in sorted(ids)[:2]:
                config.set_constant_rig_from_world_pose(filtered.images[image_id].frame_id)
    summary = pycolmap.create_default_bundle_adjuster(pycolmap.BundleAdjustmentOptions(), config, filtered).solve()
    return {"new_images": len(new_ids), "new_points3D": new_points, "map_points_tied": len(tied_points),
            "sub_models_held_by_poses": held, "bundle_adjustment": str(summary.termination_type).split(".")[-1]}


def _tie_to_map(rec, store: Store, new_ids, paired_map_images: dict[int, list[int]], max_error_px: float,
                max_distance_m: float) -> set[int]:
    """Join new keypoints to the map's 3D points: each new keypoint matched (mutual ratio test)
    to a keypoint of a paired map image whose 3D point is still in the map and reprojects
    within max_error_px. A keypoint without a 3D point joins the map point's track; one whose
    sub-model point lies within max_distance_m of the map point has its point merged into the
    map point, which keeps the map's position. A map keypoint of a SIFT view stands for the
    model's point2D its cd_map_features row names. Returns the ids of the map points now tied."""
    new = set(new_ids)
    view = store.view_point2D_idx()
    tied = set()
    map_descriptors = {}  # one map image is paired with many new images
    for image_id in new_ids:
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        R, t = pose.rotation.matrix(), np.asarray(pose.translation).reshape(3)
        descriptors = store.descriptors(image_id)
        for map_id in paired_map_images.get(image_id, []):
            if map_id not in rec.images or map_id in new:
                continue
            map_image = rec.images[map_id]
            if map_id not in map_descriptors:
                map_descriptors[map_id] = store.descriptors(map_id)
            matches, _ = mutual_ratio_matches(descriptors, map_descriptors[map_id])
            for i, j in matches.tolist():
                j = int(view[map_id][j]) if map_id in view else j
                if j < 0 or not map_image.points2D[j].has_point3D():
                    continue
                map_point = map_image.points2D[j].point3D_id
                xyz = rec.points3D[map_point].xyz.copy()
                in_camera = R @ xyz + t
                if in_camera[2] <= 0 or np.linalg.norm(camera.img_from_cam(in_camera[None])[0]
                                                       - image.points2D[i].xy) > max_error_px:
                    continue
                if any(el.image_id == image_id for el in rec.points3D[map_point].track.elements):
                    continue  # one observation per image and point
                if not image.points2D[i].has_point3D():
                    rec.add_observation(map_point, pycolmap.TrackElement(image_id, i))
                    tied.add(map_point)
                    continue
                new_point = image.points2D[i].point3D_id
                if new_point in tied or np.linalg.norm(rec.points3D[new_point].xyz - xyz) > max_distance_m:
                    continue
                if any(rec.images[el.image_id].image_id not in new for el in rec.points3D[new_point].track.elements):
                    continue  # already a map point
                merged = rec.merge_points3D(map_point, new_point)
                rec.points3D[merged].xyz = xyz
                tied.discard(map_point)
                tied.add(merged)
    return tied


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    if not c["remapped"]:
        yield f"nothing to re-map: {c['nothing_to_remap']}; {o.output} not written"
        return
    yield (f"{o.output}: {c['new_images']} query images of {c['sites']} sites ({c['area_queries']} in the changed "
           f"area of {c['changed_map_images']} map images) merged with {c['new_points3D']} new 3D points, "
           f"{c['map_points_tied']} map points tied; camera centres {c['median_centre_error_to_vps_after_ba_m']:.3f} m "
           f"from their VPS positions (median); {c['sub_models_dropped']} sub-models dropped")


def main(ws: Workspace, options: RemapOptions) -> dict:
    """Re-map the changed area into ``options.output``; returns counts and residuals."""
    out = Path(options.output)
    check_output_folder(out, options.overwrite)

    def body(ctx):
        store, model = ctx.store, ctx.model
        changed, queries = changed_area(ws, store, options.significant_fraction)
        ctx.counts.update(changed_map_images=len(changed), area_queries=len(queries), remapped=False)
        if len(queries) < options.min_images:
            ctx.counts["nothing_to_remap"] = (f"the changed area has {len(queries)} query images ({len(changed)} "
                                              f"significantly changed map images), fewer than {options.min_images}")
            return
        paths = _query_paths(store, queries, options.images, ws)
        vps_ids, vps_R, vps_t = store.query_poses()
        vps_c, vps_a = centres_and_axes(vps_R, vps_t)
        vps = dict(zip(vps_ids.tolist(), vps_c))
        vps_rotation = dict(zip(vps_ids.tolist(), vps_R))
        axis = dict(zip(vps_ids.tolist(), vps_a))
        q = np.array(queries)
        sites = [q[idx].tolist() for idx in split_sites(np.array([vps[i] for i in queries]),
                                                       np.array([axis[i] for i in queries]),
                                                       options.site_radius_m, options.site_max_angle_rad)]
        sites = [site for site in sites if len(site) >= options.min_images]
        # ICP target: the map's points seen by the changed images that are not changed.
        changed_points = {r.point3D_id for r in point_changes(store, changed_only=True)}
        area_points = {model.images[i].points2D[j].point3D_id for i in changed
                       for j in model.images[i].get_observation_point2D_idxs()}
        map_points = np.array([model.points3D[p].xyz for p in sorted(area_points - changed_points)]).reshape(-1, 3)
        aligned, dropped = [], 0
        for k, site in enumerate(sites):
            log.info("site %d of %d: SfM over %d query images", k + 1, len(sites), len(site))
            scratch = Path(tempfile.mkdtemp(prefix="colmap_cd_remap_"))
            try:
                for sub in sub_models(store, site, paths, options, scratch):
                    result = align_sub_model(sub, vps, vps_rotation, map_points, options)
                    dropped += result is None
                    if result is not None:
                        aligned.append(result)
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
        ctx.counts.update(sites=len(sites), sub_models=len(aligned), sub_models_dropped=dropped)
        if not aligned:
            ctx.counts["nothing_to_remap"] = (f"no sub-model of the {len(sites)} sites of the changed area "
                                              f"({len(queries)} query images) registered {options.min_images} "
                                              "cameras that agree with their VPS positions")
            return
        filtered = pycolmap.Reconstruction(ctx.input_model)
        filter_counts = filter_model(filtered, observations_of(filtered, changed_points))
        paired = {}
        for query_id, map_id in store.pair_image_ids():
            paired.setdefault(query_id, []).append(map_id)
        merge_counts = merge(filtered, [a.model for a in aligned], store, paired, options.tie_max_error_px,
                             options.tie_max_distance_m)
        new_ids = [i for a in aligned for i in sorted(a.model.reg_image_ids())]
        after = np.linalg.norm(np.array([filtered.images[i].projection_center() for i in new_ids])
                               - np.array([vps[i] for i in new_ids]), axis=1)
        ctx.counts.update(
            registered_queries=len(new_ids), median_scale=[a.scale for a in aligned],
            sim3_inliers=[a.sim3_inliers for a in aligned],
            icp=[None if a.icp is None else {"accepted": a.icp.accepted,
                                             "fitness": [a.icp.fitness_before, a.icp.fitness],
                                             "rmse_m": [a.icp.rmse_before_m, a.icp.rmse_m],
                                             "max_camera_move_m": a.icp.max_camera_move_m} for a in aligned],
            median_centre_error_to_vps_m=float(np.median(np.concatenate([a.centre_error_m for a in aligned]))),
            median_centre_error_to_vps_after_ba_m=float(np.median(after)),
            points3D_filtered=filter_counts["points3D_after"], points3D_merged=filtered.num_points3D(),
            images_merged=filtered.num_reg_images(), output=str(out), remapped=True, **merge_counts)
        write_model_atomically(filtered, out, options.overwrite, options.text)

    return run_stage(ws, "remap", options, body)


def _query_paths(store: Store, queries: list[int], images: str | None, ws: Workspace) -> dict[int, Path]:
    names, dirs = store.images(), store.query_image_dirs()
    paths = {}
    for q in queries:
        path = (Path(images) if images else Path(dirs[q])) / validate_image_name(names[q].name, str(ws.database))
        if not path.is_file():
            raise InputError("query image of the changed area is missing (pass --images)", path=path)
        paths[q] = path
    return paths


def copy_images_to(store: Store, database: Path, image_ids) -> None:
    """Copy images with their ids into another COLMAP database of the same schema (an empty
    one): their cameras, rigs, frames, keypoints and descriptors (remap's scratch database)."""
    ids = sorted({int(i) for i in image_ids})
    marks = ",".join("?" * len(ids))
    with storage_faults(Path(database)):
        store.conn.execute("ATTACH DATABASE ? AS scratch", (str(database),))
        try:
            store.conn.execute("BEGIN")
            frames = f"SELECT frame_id FROM frame_data WHERE data_id IN ({marks}) AND sensor_type = {CAMERA_SENSOR}"
            rigs = f"SELECT rig_id FROM frames WHERE frame_id IN ({frames})"
            for table, where in (
                    ("cameras", f"camera_id IN (SELECT camera_id FROM images WHERE image_id IN ({marks}))"),
                    ("rigs", f"rig_id IN ({rigs})"), ("rig_sensors", f"rig_id IN ({rigs})"),
                    ("frames", f"frame_id IN ({frames})"), ("frame_data", f"frame_id IN ({frames})"),
                    ("images", f"image_id IN ({marks})"), ("keypoints", f"image_id IN ({marks})"),
                    ("descriptors", f"image_id IN ({marks})")):
                # Named columns: a database upgraded from before COLMAP 3.12 keeps its old column
                # order and extra columns (images.prior_qw, ...), the scratch database has 3.12's.
                cols = ", ".join(r[1] for r in store.conn.execute(f"PRAGMA scratch.table_info({table})"))
                store.conn.execute(f"INSERT INTO scratch.{table} ({cols}) SELECT {cols} FROM main.{table}"  # noqa: S608
                                   f" WHERE {where}", ids * (where.count("?") // len(ids)))
            store.conn.execute("COMMIT")
        except BaseException:
            store._rollback()
            raise
        finally:
            store.conn.execute("DETACH DATABASE scratch")
