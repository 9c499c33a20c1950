"""The sample street's map as the maps users bring from elsewhere, for the tests and benchmarks of
init's SIFT view (colmap/sift_view.py):

- ``without_descriptors``: its database with the descriptors removed, as hloc writes a map
  (keypoints and matches in database.db, descriptors in features.h5);
- ``model_folder``: its images and model, no database (binary, or text as many exports ship);
- ``orb_map``: a map whose 3D points hang on OpenCV's ORB keypoints: ORB written as COLMAP
  keypoints and descriptors, matched between the map images that see each other (Hamming
  distance, ratio test, the known poses' epipolar constraint) and triangulated with the map's own
  poses by COLMAP (``pycolmap.triangulate_points``), with ground-truth point states from the
  street's label maps as synth's own map has (``gt_points3D_state.txt`` in the map folder).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd.colmap.models import write_model_rows
from colmap_cd.tools.synth.build import write_model_truth

ORB_FEATURES = 3000  # per image: about as many as SIFT finds on the street's photos (2,600)
ORB_RATIO = 0.8
EPIPOLAR_MAX_PX = 2.0  # Sampson distance to the known poses' epipolar line
MIN_SHARED_POINTS = 50  # map images that see at least this many 3D points together are matched


def without_descriptors(map_dir: Path, out: Path) -> Path:
    """A copy of the map at ``out`` whose database has no descriptors."""
    shutil.copytree(map_dir, out)
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        db.clear_descriptors()
    finally:
        db.close()
    return out


def model_folder(map_dir: Path, out: Path, text: bool = False) -> Path:
    """The map's images and model at ``out`` (sparse/0, text when ``text``), no database."""
    out.mkdir(parents=True)
    shutil.copytree(map_dir / "images", out / "images")
    (out / "sparse" / "0").mkdir(parents=True)
    model = pycolmap.Reconstruction(str(map_dir / "sparse" / "0"))
    (model.write_text if text else model.write_binary)(str(out / "sparse" / "0"))
    return out


def _fundamental(model: pycolmap.Reconstruction, a: int, b: int) -> np.ndarray:
    """F with x_b^T F x_a = 0 (pixels) from the model's poses and cameras (pinhole part)."""
    ia, ib = model.images[a], model.images[b]
    Ka, Kb = model.cameras[ia.camera_id].calibration_matrix(), model.cameras[ib.camera_id].calibration_matrix()
    b_from_a = ib.cam_from_world() * ia.cam_from_world().inverse()
    R, t = b_from_a.rotation.matrix(), np.asarray(b_from_a.translation).reshape(3)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(Kb).T @ tx @ R @ np.linalg.inv(Ka)


def _sampson(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    ha, hb = np.column_stack([xa, np.ones(len(xa))]), np.column_stack([xb, np.ones(len(xb))])
    Fa, Ftb = ha @ F.T, hb @ F
    num = np.sum(hb * Fa, axis=1) ** 2
    return np.sqrt(num / (Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2))


def orb_map(map_dir: Path, out: Path, gt_dir: Path, num_threads: int = -1) -> dict:
    """A map at ``out`` of the same images and poses whose 3D points hang on ORB keypoints (the
    module docstring), with its ground truth; returns counts."""
    sift = pycolmap.Reconstruction(str(map_dir / "sparse" / "0"))
    out.mkdir(parents=True)
    shutil.copytree(map_dir / "images", out / "images")
    db_path = out / "database.db"
    orb = cv2.ORB_create(nfeatures=ORB_FEATURES)
    features = {}
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.Reconstruction()
    try:
        write_model_rows(db, sift)
        for camera in sift.cameras.values():
            rec.add_camera_with_trivial_rig(camera)
        for image_id in sorted(sift.reg_image_ids()):
            image = sift.images[image_id]
            gray = cv2.imread(str(map_dir / "images" / image.name), cv2.IMREAD_GRAYSCALE)
            keypoints, descriptors = orb.detectAndCompute(gray, None)
            xy = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2) + 0.5  # COLMAP's pixel centres
            features[image_id] = (xy, descriptors)
            db.write_keypoints(image_id, xy.astype(np.float32))
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.UNDEFINED,
                                                                       descriptors))
            rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=xy, camera_id=image.camera_id,
                                                            image_id=image_id), image.cam_from_world())
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        pairs = verified = 0
        ids = sorted(features)
        seen = {i: {p.point3D_id for p in sift.images[i].points2D if p.has_point3D()} for i in ids}
        for k, a in enumerate(ids):
            for b in ids[k + 1:]:
                if len(seen[a] & seen[b]) < MIN_SHARED_POINTS:
                    continue
                pairs += 1
                (xa, da), (xb, dbs) = features[a], features[b]
                knn = matcher.knnMatch(da, dbs, k=2)
                good = np.array([[m[0].queryIdx, m[0].trainIdx] for m in knn
                                 if len(m) == 2 and m[0].distance < ORB_RATIO * m[1].distance], np.int64).reshape(-1, 2)
                if len(good):
                    good = good[_sampson(_fundamental(sift, a, b), xa[good[:, 0]], xb[good[:, 1]]) <= EPIPOLAR_MAX_PX]
                if len(good) < 15:
                    continue
                verified += 1
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                geometry.inlier_matches = good.astype(np.uint32)
                db.write_matches(a, b, good.astype(np.uint32))
                db.write_two_view_geometry(a, b, geometry)
    finally:
        db.close()
    sparse = out / "sparse" / "0"
    sparse.mkdir(parents=True)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    model = pycolmap.triangulate_points(rec, db_path, out / "images", sparse, options=options)
    model.write(str(sparse))
    write_model_truth(model, gt_dir, out / "gt_points3D_state.txt")
    return {"pairs": pairs, "verified": verified, "points3D": model.num_points3D(),
            "keypoints": int(sum(len(x) for x, _ in features.values()))}
