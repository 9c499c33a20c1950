"""A SIFT view of a map whose own features are not SIFT as queries are described.

colmap_cd compares a query's SIFT with its paired map images' and reads which 3D point each map
keypoint sees. A map made by hloc (keypoints in the database, SuperPoint, DISK or SIFT
descriptors in features.h5), a model folder without a database, or a database of other keypoints
(ORB, AKAZE written as COLMAP keypoints) gives no SIFT to compare with. ``init`` then builds the
map's SIFT view: SIFT extracted from every registered map image with the options queries are
extracted with, each keypoint tied to the model's observation (a point2D with a 3D point) nearest
to it, mutual nearest within ``ASSOCIATION_RADIUS_PX``. Its rows are cd_map_features; COLMAP's
rows and the model are never changed. An observation no keypoint stands for takes the votes of the
keypoint nearest to it within the same radius (``extra_ties``) and the masks of its image's
aligned pairs (``untied_observations``; both read by ``evidence``). When the view stands for
few of the model's observations (another detector's map), its keypoints that stand for none are
matched between co-visible map images and triangulated with the model's poses into points of
its own (``triangulate_view_points``, cd_view_points): detect judges them as it judges the
model's points, and evidence reads them as the neighbours of the model's points, reporting only
the model's.

The stages read the view through ``Store.keypoints`` / ``Store.descriptors`` (the view's rows for
its map images) and the view model (``stage_model_dir``): the workspace's model with each map
image's points2D replaced by its SIFT keypoints, each carrying the 3D point of the observation it
stands for; the same cameras, poses, 3D point ids and positions (a point no SIFT keypoint stands
for keeps its place with an empty track, and takes its neighbours' state in ``evidence``). It is
built from the model and the rows into ``WS/cd_cache/sift_view/<key>/`` when first needed.

An hloc map made with hloc's ``sift`` configuration holds SIFT in its ``features.h5``: with
``init --features FILE.h5`` those keypoints (hloc's, the database's less 0.5 px) and descriptors
(float, (128, N) per image, rootsift as COLMAP's L1_ROOT) become the view as they are, each
keypoint standing for its own point2D (``read_h5_view``).

``export`` and releases filter the workspace's own model: a 3D point has one id in both, and an
observation marked in the view is the model's point2D its keypoint stands for
(``model_observations``).
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import pycolmap

from colmap_cd.colmap.map_geometry import MapGeometry, ModelHeaders, cached_folder, headers_of, map_geometry, model_key
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError

log = logging.getLogger(__name__)

SIFT_DIM = 128  # a COLMAP SIFT descriptor's bytes
# A SIFT keypoint stands for an observation this close in the image (pixels). The same SIFT finds
# its own keypoints again at 0 px; another detector's corners lie a few pixels from SIFT's blob
# centres on the same structure (benchmarks/README.md, "Issue 33").
ASSOCIATION_RADIUS_PX = 6.0
# Breaks ties between keypoints at one place (SIFT's orientations of one blob) by their shape:
# this many pixels per unit of COLMAP's affine shape (a11, a12, a21, a22).
SHAPE_WEIGHT = 0.05
ASSOCIATION_ROUNDS = 4
MIN_COVERAGE = 0.5  # below this share of 3D points with a SIFT observation init warns
# The view gets points of its own when fewer of the model's observations than this have a SIFT
# keypoint standing for them: the map's features are another detector's. A map of COLMAP's SIFT
# (hloc's sift, a model folder) finds its own keypoints again and keeps its points as they are.
OWN_POINTS_BELOW_TIED = 0.95
MIN_SHARED_POINTS = 15  # map images matched for the view's own points: this many model points in both
CHUNK = 32  # map images extracted and written per transaction (init resumes from the last)


def reason_for_view(store: Store, image_ids) -> str | None:
    """Why the database's own features of the map images ``image_ids`` cannot be compared with
    queries' SIFT (None when they can): no descriptors, or descriptors that are not SIFT's."""
    shapes = store.descriptor_shapes()
    counts = store.keypoint_counts()
    missing = [i for i in image_ids if shapes.get(i, (0, 0))[0] == 0 and counts.get(i, 0) > 0]
    if missing:
        return f"{len(missing)} of its {len(image_ids)} registered images have keypoints but no descriptors"
    widths = sorted({shapes[i][1] for i in image_ids if i in shapes} - {SIFT_DIM})
    if widths:
        return f"its descriptors are {widths[0]} values long, not SIFT's {SIFT_DIM}"
    return None


def associate(sift: np.ndarray, observed: np.ndarray, radius_px: float = ASSOCIATION_RADIUS_PX) -> np.ndarray:
    """For each SIFT keypoint the row of ``observed`` it stands for, -1 none: mutual nearest
    neighbours within ``radius_px``. sift (N, 2 or 6) and observed (M, 2 or 6) in COLMAP's
    keypoint layout, pixels; with 6 columns on both sides the affine shape breaks ties."""
    out = np.full(len(sift), -1, np.int32)
    if len(sift) == 0 or len(observed) == 0:
        return out
    from scipy.spatial import cKDTree
    cols = 6 if sift.shape[1] >= 6 and observed.shape[1] >= 6 else 2
    scale = np.array([1.0, 1.0] + [SHAPE_WEIGHT] * (cols - 2))
    a, b = np.asarray(sift[:, :cols], np.float64) * scale, np.asarray(observed[:, :cols], np.float64) * scale
    free_a, free_b = np.arange(len(a)), np.arange(len(b))
    # Rounds of mutual nearest neighbours among the keypoints and observations left: keypoints at
    # one place (SIFT's orientations of one blob) tie, and each round settles one of them.
    for _ in range(ASSOCIATION_ROUNDS):
        if not len(free_a) or not len(free_b):
            break
        distance, nearest = cKDTree(b[free_b]).query(a[free_a], distance_upper_bound=radius_px)
        _, back = cKDTree(a[free_a]).query(b[free_b])
        rows = np.nonzero(np.isfinite(distance))[0]
        rows = rows[np.linalg.norm(a[free_a[rows], :2] - b[free_b[nearest[rows]], :2], axis=1) <= radius_px]
        mutual = rows[back[nearest[rows]] == rows]
        if not len(mutual):
            break
        out[free_a[mutual]] = free_b[nearest[mutual]]
        free_a = np.setdiff1d(free_a, free_a[mutual])
        free_b = np.setdiff1d(free_b, free_b[nearest[mutual]])
    return out


def extract_view(ws, store: Store, model: pycolmap.Reconstruction, options: pycolmap.FeatureExtractionOptions,
                 progress: bool = True) -> dict:
    """Extract and tie the SIFT view of every registered map image not in cd_map_features yet,
    CHUNK images a transaction (a killed init resumes), then record its coverage in cd_meta
    (``sift_view``, the key the view is known by). Returns the coverage (``coverage``)."""
    from tqdm import tqdm

    from colmap_cd.colmap.features import extract_sift
    done = set(store.view_point2D_idx(complete=False))
    todo = [int(i) for i in sorted(model.reg_image_ids()) if int(i) not in done]
    bar = tqdm(total=len(todo), desc="SIFT view", unit="img", disable=not progress)
    for start in range(0, len(todo), CHUNK):
        chunk = todo[start:start + CHUNK]
        names = [model.images[i].name for i in chunk]
        sizes = {model.images[i].name: (model.images[i].camera.width, model.images[i].camera.height) for i in chunk}
        extracted = extract_sift(ws.images, names, options, progress=False, sizes=sizes)
        rows = []
        for image_id in chunk:
            image = model.images[image_id]
            (n, cols, kp_blob), (_, _, _, desc_blob) = extracted[image.name]
            keypoints = np.frombuffer(kp_blob, np.float32).reshape(n, cols)
            idx = np.array(image.get_observation_point2D_idxs(), np.int64)
            # The database's keypoints are the model's points2D (validate), with their shapes when it has them.
            tied = associate(keypoints, store.database_keypoints(image_id)[idx])
            point2D_idx = np.where(tied >= 0, idx[np.maximum(tied, 0)] if len(idx) else -1, -1).astype(np.int32)
            rows.append((image_id, n, _keypoints6(keypoints).tobytes(), desc_blob, point2D_idx.tobytes()))
        _insert_rows(store, rows)
        bar.update(len(chunk))
    bar.close()
    return finish_view_with_points(ws, store, model)


def finish_view_with_points(ws, store: Store, model: pycolmap.Reconstruction, **extra) -> dict:
    """Triangulate the view's own points (triangulate_view_points), then record the view
    finished (cd_meta ``sift_view``, with ``extra``); returns that summary."""
    return _finish_view(store, model, **extra, **triangulate_view_points(ws, store, model))


H5_KEYPOINT_TOLERANCE_PX = 0.01  # features.h5's keypoints + 0.5 against the database's


def read_h5_view(store: Store, model: pycolmap.Reconstruction, path: Path) -> list[tuple]:
    """The SIFT view's cd_map_features rows from hloc's features.h5 (module docstring): every
    registered map image's group (its name), its keypoints checked against the database's, its
    descriptors as COLMAP's uint8 (min(255, round(512 x)), as COLMAP converts float SIFT).
    InputError for a file that is not hloc's SIFT of this map; nothing is written."""
    import h5py
    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except OSError as e:
        raise InputError(f"not an HDF5 file ({e})", path=path) from None
    rows = []
    with h5:
        for image_id in sorted(model.reg_image_ids()):
            name = model.images[image_id].name
            group = h5.get(name)
            if group is None or "keypoints" not in group or "descriptors" not in group:
                raise InputError(f"no keypoints and descriptors for the map image {name!r}", path=path)
            keypoints = np.asarray(group["keypoints"], np.float64).reshape(-1, 2) + 0.5  # COLMAP's pixel centres
            descriptors = np.asarray(group["descriptors"], np.float32)
            if descriptors.ndim != 2 or descriptors.shape[0] != SIFT_DIM:
                raise InputError(f"{name!r} has descriptors of shape {descriptors.shape}, not SIFT's ({SIFT_DIM}, N): "
                                 "init without --features builds a SIFT view", path=path)
            own = store.database_keypoints(image_id)
            if len(own) != len(keypoints) or len(keypoints) != descriptors.shape[1] or (
                    len(own) and np.abs(own[:, :2] - keypoints).max() > H5_KEYPOINT_TOLERANCE_PX):
                raise InputError(f"the keypoints of {name!r} are not the database's ({len(keypoints)} in the file, "
                                 f"{len(own)} in {store.path})", path=path)
            uint8 = np.minimum(255, np.round(512 * np.maximum(descriptors.T, 0))).astype(np.uint8)
            n = len(own)
            rows.append((image_id, n, _keypoints6(own).tobytes(), np.ascontiguousarray(uint8).tobytes(),
                         np.arange(n, dtype=np.int32).tobytes()))
    return rows


def write_h5_view(ws, store: Store, model: pycolmap.Reconstruction, rows: list[tuple], path: Path) -> dict:
    """Write read_h5_view's rows in one transaction, then the coverage as extract_view does."""
    _insert_rows(store, rows)
    return finish_view_with_points(ws, store, model, source=str(path))


def _insert_rows(store: Store, rows: list[tuple]) -> None:
    """cd_map_features rows (image_id, rows, keypoints, descriptors, point2D_idx), one transaction."""
    with store.transaction():
        store.conn.executemany("INSERT OR REPLACE INTO cd_map_features (image_id, rows, keypoints, descriptors, "
                               "point2D_idx) VALUES (?, ?, ?, ?, ?)", rows)


def covisible_image_pairs(model: pycolmap.Reconstruction, min_shared: int = MIN_SHARED_POINTS) -> list[tuple]:
    """(image_id, image_id) pairs of registered map images that see at least ``min_shared`` of the
    model's 3D points both, smaller id first, sorted."""
    shared = {}
    for point in model.points3D.values():
        ids = sorted({el.image_id for el in point.track.elements})
        for k, a in enumerate(ids):
            for b in ids[k + 1:]:
                shared[a, b] = shared.get((a, b), 0) + 1
    return sorted(pair for pair, n in shared.items() if n >= min_shared)


def triangulate_view_points(ws, store: Store, model: pycolmap.Reconstruction) -> dict:
    """The view's own points (cd_view_points), when its keypoints stand for fewer than
    OWN_POINTS_BELOW_TIED of the model's observations: its SIFT matched between co-visible map
    images (covisible_image_pairs) and verified by COLMAP, triangulated with the model's poses
    (pycolmap.triangulate_points, as COLMAP's point_triangulator); each track's keypoints that
    stand for no observation, two or more, make one point. Detect judges them as it judges the
    model's, and evidence reads their states as the neighbours of the model's points (a map of
    ORB corners has few judged points around each; the view's SIFT has a SIFT map's). Returns
    {"view_points", "view_point_observations", "view_point_ids_from"} for cd_meta's sift_view."""
    import tempfile

    stands_for = store.view_point2D_idx(complete=False)
    tied = sum(int((p >= 0).sum()) for p in stands_for.values())
    observations = int(model.compute_num_observations())
    first_id = max(model.point3D_ids(), default=0) + 1
    rows = []
    if observations and tied < OWN_POINTS_BELOW_TIED * observations:
        pairs = covisible_image_pairs(model)
        log.info("the SIFT view's own points: matching %d co-visible map image pairs, then triangulating",
                 len(pairs))
        scratch = Path(ws.root) / "cd_cache"
        scratch.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=scratch, prefix=".view-points-") as tmp:
            tracks = _view_tracks(ws, store, model, pairs, Path(tmp))
        for xyz, elements in tracks:
            own = [(i, k) for i, k in elements if stands_for[i][k] < 0]
            if len(own) >= 2:
                rows.append((len(rows), *map(float, xyz), np.array(own, np.int32).tobytes()))
    with store.transaction():
        store.replace_view_points(rows)
    return {"view_points": len(rows), "view_point_observations": sum(len(r[4]) // 8 for r in rows),
            "view_point_ids_from": first_id}


def _view_tracks(ws, store: Store, model: pycolmap.Reconstruction, pairs: list[tuple], tmp: Path) -> list[tuple]:
    """[(xyz (3,), [(image_id, keypoint row), ...])]: the view's SIFT matched and verified over
    ``pairs`` in a COLMAP database under ``tmp`` and triangulated with the model's fixed poses."""
    from colmap_cd.colmap.models import write_model_rows
    db_path, pairs_path = tmp / "database.db", tmp / "pairs.txt"
    keypoints = {i: store.view_keypoints(i) for i in sorted(model.reg_image_ids())}
    db = pycolmap.Database.open(str(db_path))
    try:
        write_model_rows(db, model)
        for image_id, image_keypoints in keypoints.items():
            db.write_keypoints(image_id, np.ascontiguousarray(image_keypoints))
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(store.view_descriptors(image_id))))
    finally:
        db.close()
    pairs_path.write_text("".join(f"{model.images[a].name} {model.images[b].name}\n" for a, b in pairs))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.match_image_pairs(db_path, matching_options=pycolmap.FeatureMatchingOptions(),
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pairs_path)),
                               verification_options=verification, device=pycolmap.Device.cpu)
    rec = _posed_images(model, keypoints)
    options = pycolmap.IncrementalPipelineOptions()
    # One thread and fixed seeds: the same map gives the same points (synth/build.py, _colmap_map).
    options.num_threads = 1
    options.random_seed = options.mapper.random_seed = options.triangulation.random_seed = 0
    (tmp / "sparse").mkdir()
    rec = pycolmap.triangulate_points(rec, db_path, Path(ws.images), tmp / "sparse", options=options)
    return [(point.xyz, [(el.image_id, el.point2D_idx) for el in point.track.elements])
            for _, point in sorted(rec.points3D.items())]


def _finish_view(store: Store, model: pycolmap.Reconstruction, **extra) -> dict:
    """Record the view finished: its coverage, ``extra`` and the model's digest as cd_meta
    ``sift_view``; returns that summary."""
    summary = dict(coverage(model, store), **extra, model=model_digest(headers_of(model)))
    with store.transaction():
        store.set_meta("sift_view", json.dumps(summary, sort_keys=True))
    store.forget_sift_view()
    return summary


def model_digest(headers: ModelHeaders) -> str:
    """What the view's rows depend on in the model: its registered images and their points2D
    counts, and its number of 3D points (cd_meta ``sift_view``'s ``model``)."""
    parts = [f"{i}:{headers.images[i].num_points2D}" for i in sorted(headers.images)] + [str(headers.num_points3D)]
    return hashlib.sha1(" ".join(parts).encode()).hexdigest()[:16]


def check_view_model(store: Store, headers: ModelHeaders) -> None:
    """InputError when the model is not the one the SIFT view was built from."""
    recorded = json.loads(store.meta()["sift_view"]).get("model")
    if recorded is not None and recorded != model_digest(headers):
        raise InputError("the model is not the one init built the map's SIFT view from (its images, keypoints or "
                         "3D points differ): initialise a new workspace for it", path=store.path)


def _keypoints6(keypoints: np.ndarray) -> np.ndarray:
    """(N, 6) float32 keypoints in COLMAP's layout, from 2, 4 or 6 columns."""
    if keypoints.shape[1] == 6:
        return np.ascontiguousarray(keypoints, np.float32)
    out = np.zeros((len(keypoints), 6), np.float32)
    out[:, :2] = keypoints[:, :2]
    out[:, 2] = out[:, 5] = 1.0
    return out


def coverage(model: pycolmap.Reconstruction, store: Store) -> dict:
    """How well the SIFT view covers the map: {"points3D", "points_seen" (with at least one SIFT
    keypoint standing for an observation), "share_seen", "points_seen_twice", "observations"
    (the model's), "observations_tied", "keypoints" (the view's), "median_offset_px" (from the
    keypoint to its observation), "median_reprojection_px" / "mean_reprojection_px" (of its 3D
    point through the model's camera)}."""
    seen = {}
    offsets, errors = [], []
    keypoints = 0
    for image_id, point2D_idx in store.view_point2D_idx(complete=False).items():
        image = model.images[image_id]
        camera = model.cameras[image.camera_id]
        sift = store.view_keypoints(image_id)
        keypoints += len(sift)
        rows = np.array([k for k, p in enumerate(point2D_idx.tolist())
                         if p >= 0 and image.points2D[p].has_point3D()], np.int64)
        if not len(rows):
            continue
        ids = np.array([image.points2D[int(p)].point3D_id for p in point2D_idx[rows]], np.int64)
        xy = np.array([image.points2D[int(p)].xy for p in point2D_idx[rows]], np.float64)
        offsets.append(np.linalg.norm(sift[rows, :2] - xy, axis=1))
        xyz = np.array([model.points3D[int(p)].xyz for p in ids])
        projected = camera.img_from_cam(image.cam_from_world() * xyz)
        errors.append(np.linalg.norm(np.asarray(projected, np.float64) - sift[rows, :2], axis=1))
        for p in ids.tolist():
            seen[p] = seen.get(p, 0) + 1
    offsets = np.concatenate(offsets) if offsets else np.zeros(0)
    errors = np.concatenate(errors) if errors else np.zeros(0)
    points = model.num_points3D()
    return {"points3D": points, "points_seen": len(seen), "share_seen": round(len(seen) / max(points, 1), 4),
            "points_seen_twice": sum(1 for n in seen.values() if n >= 2),
            "observations": int(model.compute_num_observations()), "observations_tied": len(offsets),
            "keypoints": keypoints, "radius_px": ASSOCIATION_RADIUS_PX,
            "median_offset_px": round(float(np.median(offsets)), 3) if len(offsets) else None,
            "median_reprojection_px": round(float(np.median(errors)), 3) if len(errors) else None,
            "mean_reprojection_px": round(float(np.mean(errors)), 3) if len(errors) else None}


def _posed_images(model: pycolmap.Reconstruction, keypoints: dict[int, np.ndarray]) -> pycolmap.Reconstruction:
    """The model's cameras and its registered images at their poses, image_id's points2D
    ``keypoints[image_id]`` ((N, 2 or more) pixels), and no 3D points."""
    out = pycolmap.Reconstruction()
    for camera in model.cameras.values():
        out.add_camera_with_trivial_rig(camera)
    for image_id, image_keypoints in keypoints.items():
        image = model.images[image_id]
        xy = image_keypoints[:, :2].astype(np.float64)
        out.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=xy, camera_id=image.camera_id,
                                                        image_id=image_id), image.cam_from_world())
    return out


def view_model(model: pycolmap.Reconstruction, store: Store) -> pycolmap.Reconstruction:
    """The model with its registered images' points2D replaced by their SIFT view, each keypoint
    carrying the 3D point of the observation it stands for (module docstring)."""
    point2D_idx = store.view_point2D_idx()
    for image_id in sorted(model.reg_image_ids()):
        if image_id not in point2D_idx:
            raise InputError(f"map image {model.images[image_id].name!r} has no SIFT view; run 'colmap-cd init' "
                             "again", path=store.path)
    view = _posed_images(model, {i: store.keypoints(i) for i in sorted(model.reg_image_ids())})
    for point_id, point in model.points3D.items():
        copy = pycolmap.Point3D()
        copy.xyz, copy.color = point.xyz, point.color
        view.add_point3D_with_id(point_id, copy)
    for image_id, idx in point2D_idx.items():
        image = model.images[image_id]
        for k in np.nonzero(idx >= 0)[0].tolist():
            point2D = image.points2D[int(idx[k])]
            if point2D.has_point3D():
                view.add_observation(point2D.point3D_id, pycolmap.TrackElement(image_id, k))
    first_id = view_point_ids_from(store)
    for view_point_id, xyz, observations in store.view_points() if first_id is not None else ():
        point = pycolmap.Point3D()
        point.xyz = xyz
        view.add_point3D_with_id(first_id + view_point_id, point)
        for image_id, row in observations.tolist():
            view.add_observation(first_id + view_point_id, pycolmap.TrackElement(image_id, row))
    return view


def view_point_ids_from(store: Store) -> int | None:
    """The first 3D point id of the view's own points in the view model (the model's largest
    id + 1; cd_meta ``sift_view``), or None when the map has none: a point id below it is the
    model's."""
    if not store.has_sift_view():
        return None
    summary = json.loads(store.meta()["sift_view"])
    return summary.get("view_point_ids_from") if summary.get("view_points") else None


def untied_observations(ws, store: Store):
    """The model's observations no view keypoint stands for, per map image of the view:
    [(image_id, xy (K, 2) float pixels, point3D_ids (K,) int64)], or None without a view."""
    point2D_idx = store.view_point2D_idx()
    if not point2D_idx:
        return None
    # Its own cache folder: map_geometry keeps one model per folder, and the stages' is the view's.
    own = MapGeometry(map_geometry(Path(ws.root) / "cd_cache" / "input_model", ws.sparse).folder)
    registered = set(np.asarray(own.image_ids).tolist())
    out = []
    for image_id in sorted(point2D_idx):
        if image_id not in registered:
            continue
        stands_for = point2D_idx[image_id]
        _, xy, ids, _ = own.image(image_id)
        untied = np.setdiff1d(np.nonzero(ids >= 0)[0], stands_for[stands_for >= 0])
        if len(untied):
            out.append((image_id, np.asarray(xy[untied], np.float64), ids[untied].astype(np.int64)))
    return out


def extra_ties(store: Store, untied, radius_px: float = ASSOCIATION_RADIUS_PX):
    """Each of the ``untied`` observations (``untied_observations``) with the view keypoint
    nearest to it within ``radius_px`` in its image (which stands for another observation, or
    none): (image_ids (E,), keypoint rows (E,), point3D_ids (E,)). Another detector puts several
    observations beside one SIFT keypoint; a keypoint stands for one of them, and what its votes
    say counts for the others too (``evidence``)."""
    from scipy.spatial import cKDTree
    images, rows, points = [], [], []
    for image_id, xy, point_ids in untied:
        keypoints = store.keypoints(image_id)[:, :2]
        if not len(keypoints):
            continue
        distance, nearest = cKDTree(keypoints).query(xy, distance_upper_bound=radius_px)
        near = np.isfinite(distance)
        images.append(np.full(int(near.sum()), image_id, np.int64))
        rows.append(nearest[near].astype(np.int64))
        points.append(point_ids[near])
    if not images:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(images), np.concatenate(rows), np.concatenate(points)


def view_key(store: Store) -> str | None:
    """A digest of the SIFT view as init recorded it (cd_meta ``sift_view``), None without one:
    it changes when the view does (its own points added to a view made before them)."""
    if not store.has_sift_view():
        return None
    return hashlib.sha1(store.meta()["sift_view"].encode()).hexdigest()[:8]


def stage_model_dir(ws, store: Store) -> Path:
    """The model folder whose points2D the map keypoints the stages read index: the view model
    (built under WS/cd_cache/sift_view/ when missing or stale) when the map has a SIFT view,
    else the workspace's model."""
    view = view_key(store)
    if view is None:
        return Path(ws.sparse)
    folder = Path(ws.root) / "cd_cache" / "sift_view" / f"{model_key(ws.sparse)}-{view}"
    return cached_folder(folder, lambda staging: view_model(pycolmap.Reconstruction(str(ws.sparse)), store)
                         .write_binary(str(staging)), "points3D.bin")


def model_observations(store: Store, marks) -> list[tuple[int, int]]:
    """Observations (image_id, point2D_idx) of map keypoints as the stages index them, as the
    workspace's model indexes them: the point2D each view keypoint stands for (unchanged without
    a SIFT view)."""
    point2D_idx = store.view_point2D_idx()
    if not point2D_idx:
        return [(int(i), int(k)) for i, k in marks]
    stands_for = [(int(i), int(point2D_idx[int(i)][int(k)])) for i, k in marks]  # marks are on map images
    return [(i, p) for i, p in stands_for if p >= 0]
