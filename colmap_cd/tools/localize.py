"""A visual positioning service for the demo and the evaluation (``colmap-cd localize``), and
the paper's localisation table (``colmap-cd evaluate localization``).

Per query image, as hloc's pipeline does with COLMAP's own parts:
  1. SIFT with the map's extraction options (COLMAP's extractor, cd_meta.feature_extraction);
  2. retrieval of the ``top_k`` map images by global descriptor (the ``describe`` backend the
     database holds: VLAD with the map's codebook and whitening, or the TorchScript network),
     or the map images of retrieval pairs made elsewhere (``--pairs``, an hloc pairs file);
  3. matching against the keypoints of each retrieved map image that observe a 3D point *of
     the given model* (a filtered model localises with its remaining points only): OpenCV's
     FLANN (randomised k-d trees, seeded, built once per map image) gives each query keypoint
     its two nearest map descriptors, Lowe's ratio test keeps the distinct ones, and a map
     keypoint keeps its closest query keypoint;
  4. ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, then refinement).
Poses are written in hloc's format (``name qw qx qy qz tx ty tz``, cam_from_world) and a log
(``<poses stem>.log.tsv``) lists every query with its status, 2D-3D matches, inliers and time; a
query that fails is listed as failed, with the reason, and has no pose line.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd.colmap.features import extract_sift, extraction_options_from_dict
from colmap_cd.colmap.workspace import read_model
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.formats import read_intrinsics, read_poses, rotation_to_qvec
from colmap_cd.options import Options, StageOptions, json_option, option
from colmap_cd.stages.describe import TorchScriptGlobal, VladModel, load_descriptors, retrieval_model
from colmap_cd.stages.executors import LocalExecutor, WorkerState

LOG_COLUMNS = ("name", "status", "reason", "num_retrieved", "num_matches_2d3d", "num_inliers", "seconds")
FLANN_TREES = 4
FLANN_CHECKS = 32  # leaves visited per search


@dataclass
class LocalizeOptions(StageOptions):
    top_k: int = option(10, "map images retrieved per query")
    max_features: int = option(4096, "query keypoints extracted, at most (COLMAP keeps the coarsest scales)")
    first_octave: int = option(0, "SIFT's first octave for the queries, when the map's is lower (-1 doubles the "
                               "image first: 4x the extraction time)")
    ratio: float = option(0.8, "Lowe's ratio test")
    max_error_px: float = option(12.0, "PnP RANSAC threshold", unit="px")
    min_inliers: int = option(12, "PnP inliers a query needs; fewer: it failed")
    global_backend: str | None = option(None, "torchscript:PATH when the map was described with one; none: the "
                                        "database's backend", flag="--global", metavar="BACKEND")
    pairs: str | None = option(None, "retrieval pairs made elsewhere instead of retrieving (an hloc pairs file: a "
                               "query's name and a map image's name a line); no global descriptors needed",
                               metavar="FILE")

    def check(self):
        self.require("top_k", self.top_k >= 1, "must be at least 1")
        self.require("max_features", self.max_features >= 16, "must be at least 16")
        self.require("ratio", 0 < self.ratio <= 1, "must be in (0, 1]")
        self.require("max_error_px", self.max_error_px > 0, "must be positive")
        self.require("min_inliers", self.min_inliers >= 4, "must be at least 4")
        if self.pairs is not None and not Path(self.pairs).is_file():
            raise InputError("no such pairs file", path=self.pairs, flag="--pairs")


def log_path(poses: Path) -> Path:
    poses = Path(poses)
    return poses.with_name(poses.stem + ".log.tsv")


@dataclass
class QueryUnit:
    """What one query needs: its camera, SIFT and global descriptor."""

    name: str
    camera: pycolmap.Camera
    keypoints: np.ndarray  # (N, 2) pixels
    descriptors: np.ndarray  # (N, 128) uint8
    global_descriptor: np.ndarray | None  # (d,) unit; None with given pairs
    retrieved: tuple[int, ...] | None = None  # the map images of its given pairs (--pairs)


class MapIndex(WorkerState):
    """The map a localiser matches against: the given model's registered images, their
    features from the database and their global descriptors."""

    CACHE_IMAGES = 128

    def __init__(self, model_dir: Path, database: Path, backend: str | None, options: LocalizeOptions):
        self.store = Store(database, readonly=True)
        self.model = read_model(model_dir)
        self.options = options
        self.features = {}
        self.view = self.store.view_point2D_idx()  # the map's SIFT view, when it has one
        if backend is None:  # the queries bring their retrieval (--pairs)
            self.image_ids, self.global_descriptors = np.array(sorted(self.model.reg_image_ids()), np.int64), None
            return
        _, descriptors = load_descriptors(self.store, backend)
        # Images of the model that describe did not see (the queries a remap merged in) are
        # described here from their SIFT when the backend is VLAD.
        missing = [i for i in self.model.reg_image_ids() if i not in descriptors]
        if missing and backend.startswith("vlad:"):
            vlad = VladModel.from_bytes(retrieval_model(self.store, backend))
            descriptors = {**descriptors, **{i: vlad.describe(self.store.descriptors(i)) for i in missing}}
        self.image_ids = np.array(sorted(i for i in self.model.reg_image_ids() if i in descriptors), np.int64)
        if len(self.image_ids) == 0:
            raise InputError(f"no global descriptors for the images of {model_dir}", path=database)
        self.global_descriptors = np.stack([descriptors[i] for i in self.image_ids])

    def map_features(self, image_id: int):
        """(FLANN index over the descriptors (M, 128) of the image's keypoints with a 3D point in
        this model, their world positions (M, 3)). A map image of a SIFT view: its view keypoints
        whose observation (cd_map_features.point2D_idx) has a 3D point in this model."""
        if image_id not in self.features:
            if len(self.features) >= self.CACHE_IMAGES:
                self.features.pop(next(iter(self.features)))
            image = self.model.images[image_id]
            if image_id in self.view:
                stands_for = self.view[image_id]
                idx = np.array([k for k, p in enumerate(stands_for.tolist())
                                if 0 <= p < image.num_points2D() and image.points2D[p].has_point3D()], np.int64)
                point_ids = [image.points2D[int(stands_for[k])].point3D_id for k in idx]
            else:
                idx = np.asarray(image.get_observation_point2D_idxs(), np.int64)
                point_ids = [image.points2D[i].point3D_id for i in idx]
            xyz = np.array([self.model.points3D[p].xyz for p in point_ids]).reshape(-1, 3)
            descriptors = np.ascontiguousarray(self.store.descriptors(image_id)[idx], np.float32)
            index = None
            if len(idx) >= 2:
                cv2.setRNGSeed(0)  # the trees are random: the same index, the same matches
                index = cv2.flann_Index(descriptors, {"algorithm": 1, "trees": FLANN_TREES})
            self.features[image_id] = (index, xyz)
        return self.features[image_id]


def ratio_matches(index, query_descriptors: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Query keypoints (K,) and map rows (K,) matched through a FLANN index: the nearest map
    descriptor of each query descriptor (N, 128) when the ratio test passes, each map row kept
    for its closest query keypoint only."""
    if index is None or len(query_descriptors) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    nearest, squared = index.knnSearch(np.ascontiguousarray(query_descriptors, np.float32), 2,
                                       params={"checks": FLANN_CHECKS})
    keep = squared[:, 0] < ratio * ratio * squared[:, 1]
    query_rows, map_rows, distance = np.nonzero(keep)[0], nearest[keep, 0].astype(np.int64), squared[keep, 0]
    order = np.lexsort((distance, map_rows))
    first = np.ones(len(order), bool)
    first[1:] = map_rows[order][1:] != map_rows[order][:-1]
    chosen = np.sort(order[first])
    return query_rows[chosen], map_rows[chosen]


def localize_query(index: MapIndex, q: QueryUnit) -> dict:
    """One work unit: a QueryUnit -> its log row, with ``cam_from_world`` (R, t) when it
    localised."""
    started = time.perf_counter()
    o = index.options
    if q.retrieved is not None:
        retrieved, k = q.retrieved, len(q.retrieved)
    else:
        k = min(o.top_k, len(index.image_ids))
        similarity = index.global_descriptors @ q.global_descriptor
        retrieved = index.image_ids[np.argsort(-similarity, kind="stable")[:k]]
    points2D, points3D = [], []
    for image_id in retrieved:
        flann, xyz = index.map_features(int(image_id))
        query_rows, map_rows = ratio_matches(flann, q.descriptors, o.ratio)
        points2D.append(q.keypoints[query_rows])
        points3D.append(xyz[map_rows])
    row = {"name": q.name, "status": "failed", "reason": None, "num_retrieved": int(k),
           "num_matches_2d3d": int(sum(len(p) for p in points2D)), "num_inliers": 0}
    if not k:
        row["reason"] = "no pair given"
    elif row["num_matches_2d3d"] < 4:
        row["reason"] = f"{row['num_matches_2d3d']} 2D-3D matches"
    else:
        estimation = pycolmap.AbsolutePoseEstimationOptions()
        estimation.ransac.max_error = o.max_error_px
        result = pycolmap.estimate_and_refine_absolute_pose(
            np.concatenate(points2D).astype(np.float64), np.concatenate(points3D), q.camera, estimation)
        inliers = int(result["num_inliers"]) if result else 0
        row["num_inliers"] = inliers
        if result is None:
            row["reason"] = "no pose found"
        elif inliers < o.min_inliers:
            row["reason"] = f"{inliers} inliers < {o.min_inliers}"
        else:
            pose = result["cam_from_world"]
            row.update(status="localized", R=pose.rotation.matrix(), t=np.asarray(pose.translation).reshape(3))
    row["seconds"] = time.perf_counter() - started
    return row


def _query_describer(store: Store, spec: str, options: LocalizeOptions):
    """A function (SIFT descriptors, image path) -> global descriptor in the database's space."""
    if spec.startswith("vlad:"):
        blob = retrieval_model(store, spec)
        if blob is None:
            raise InputError(f"no VLAD model stored for {spec}; run 'colmap-cd describe'", path=store.path)
        model = VladModel.from_bytes(blob)
        return lambda sift, path: model.describe(sift)
    if not (options.global_backend or "").startswith("torchscript:"):
        raise InputError(f"map images are described by {spec}; pass --global torchscript:PATH "
                         "with that model", path=store.path)
    # The spec names the input size the map images were described at (describe.TorchScriptGlobal).
    input_size = int(spec.rpartition("input_size=")[2]) if "input_size=" in spec else 640
    network = TorchScriptGlobal(Path(options.global_backend.partition(":")[2]), input_size)
    if network.spec != spec:
        raise InputError(f"not the model the map was described with ({spec})", path=options.global_backend)

    def describe(sift, path):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("missing or unreadable image", path=path)
        return network.describe_batch([image])[0]
    return describe


def query_extraction(map_extraction: str, options: LocalizeOptions | None) -> pycolmap.FeatureExtractionOptions:
    """The queries' SIFT options: the map's (cd_meta.feature_extraction, JSON), bounded by
    ``max_features`` and ``first_octave``; None: the map's as they are."""
    extraction = extraction_options_from_dict(json.loads(map_extraction))
    if options is not None:
        extraction.sift.max_num_features = min(extraction.sift.max_num_features, options.max_features)
        extraction.sift.first_octave = max(extraction.sift.first_octave, options.first_octave)
    return extraction


def query_units(images: Path, entries, features: dict, describer, retrieved: dict | None = None) -> list[QueryUnit]:
    """QueryUnits of intrinsics ``entries`` from extract_sift's ``features`` and a describer;
    with ``retrieved`` ({query name: map image ids}, given pairs) no global descriptors."""
    units = []
    for e in entries:
        (rows, cols, kp_blob), (_, d_rows, d_cols, d_blob) = features[e.name]
        keypoints = np.frombuffer(kp_blob, np.float32).reshape(rows, cols)[:, :2].astype(np.float64)
        sift = np.frombuffer(d_blob, np.uint8).reshape(d_rows, d_cols)
        if retrieved is None:
            units.append(QueryUnit(e.name, e.camera(), keypoints, sift, describer(sift, images / e.name)))
        else:
            units.append(QueryUnit(e.name, e.camera(), keypoints, sift, None, tuple(retrieved.get(e.name, ()))))
    return units


def given_pairs(path: Path, query_names, model) -> dict[str, list[int]]:
    """{query name: the model's image ids paired with it} from an hloc pairs file, in the file's
    order; each line names a query of ``query_names`` and a registered image of ``model``, in
    either order, or it is an InputError naming the line."""
    from colmap_cd.formats import query_first, read_pairs
    queries = set(query_names)
    images = {model.images[i].name: i for i in model.reg_image_ids()}
    out: dict[str, list[int]] = {}
    for line, a, b in read_pairs(path):
        oriented = query_first(a, b, queries.__contains__, images.__contains__)
        if oriented is None:
            raise InputError(f"{a!r} and {b!r} are not a query of the intrinsics file and a registered image of "
                             "the model", path=path, line=line)
        query, image = oriented
        if images[image] not in out.setdefault(query, []):
            out[query].append(images[image])
    return out


@dataclass
class LocalizeInputs(Options):
    model: Path = option(help="COLMAP model to localise against (e.g. a filtered one)", metavar="DIR")
    database: Path = option(help="the workspace's database.db (features, descriptors)", metavar="FILE")
    images: Path = option(help="folder the query names are relative to", metavar="DIR")
    intrinsics: Path = option(help="queries_with_intrinsics.txt", metavar="FILE")
    out: Path = option(help="poses file to write (hloc's format); the log goes beside it", metavar="FILE")


@dataclass
class EvaluateLocalizationOptions(Options):
    poses: Path = option(help="poses written by 'colmap-cd localize'", metavar="FILE")
    gt: Path = option(help="true poses, hloc's format (cam_from_world)", metavar="FILE")
    names: Path | None = option(None, "only these queries (one name per line)", metavar="FILE")
    json: bool = json_option()


def localize(model_dir: Path, database: Path, images: Path, intrinsics: Path, out: Path,
             options: LocalizeOptions) -> dict:
    """Localise every query of ``intrinsics`` (hloc's queries_with_intrinsics.txt, names
    relative to ``images``) against the model; write poses and log. Returns counts."""
    images, out = Path(images), Path(out)
    if not images.is_dir():
        raise InputError("no such image folder", path=images)
    entries = read_intrinsics(Path(intrinsics))
    with Store(database, readonly=True) as store:
        meta = store.meta() if store.schema_version() is not None else {}
        if "feature_extraction" not in meta:
            raise InputError("no cd_ tables; run 'colmap-cd init' and 'colmap-cd describe' first", path=database)
        spec = describer = None
        if options.pairs is None:
            spec = options.global_backend if (options.global_backend or "").startswith("vlad") else None
            spec, _ = load_descriptors(store, spec)
            describer = _query_describer(store, spec, options)
        extraction = query_extraction(meta["feature_extraction"], options)
    model = read_model(model_dir)  # a bad model folder fails here, before the features are extracted
    retrieved = None if options.pairs is None else given_pairs(Path(options.pairs), [e.name for e in entries], model)
    features = extract_sift(images, [e.name for e in entries], extraction, progress=options.progress,
                            sizes={e.name: (e.width, e.height) for e in entries})
    units = query_units(images, entries, features, describer, retrieved)
    log = {}
    index = partial(MapIndex, Path(model_dir), Path(database), spec, options)
    for row in LocalExecutor(options.num_workers).map(units, localize_query, index, options.progress, unit="query",
                                                      desc="localize"):
        log[row["name"]] = row
    rows = [log[e.name] for e in entries]
    write_results(out, rows)
    localized = [r for r in rows if r["status"] == "localized"]
    return {"queries": len(rows), "localized": len(localized), "failed": len(rows) - len(localized),
            "median_inliers": float(np.median([r["num_inliers"] for r in rows])) if rows else 0.0,
            "poses": str(out), "log": str(log_path(out))}


def write_results(out: Path, rows: list[dict]) -> None:
    """The poses of the localised queries (hloc format) and the log of all of them."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w") as f:
        for r in rows:
            if r["status"] == "localized":
                values = (*rotation_to_qvec(r["R"]), *r["t"])
                f.write(f"{r['name']} " + " ".join(f"{v:.12g}" for v in values) + "\n")
    tmp.replace(out)
    tmp = log_path(out).with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f, delimiter="\t", lineterminator="\n")
        writer.writerow(LOG_COLUMNS)
        for r in rows:
            writer.writerow([r["name"], r["status"], r["reason"] or "", r["num_retrieved"], r["num_matches_2d3d"],
                             r["num_inliers"], f"{r['seconds']:.4f}"])
    tmp.replace(log_path(out))


# --- evaluation ---------------------------------------------------------------------------------

def read_log(path: Path) -> dict[str, dict]:
    path = Path(path)
    if not path.is_file():
        raise InputError("no such localisation log (written beside the poses by 'colmap-cd localize')", path=path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        if tuple(reader.fieldnames or ()) != LOG_COLUMNS:
            raise InputError(f"not a colmap-cd localisation log (columns {reader.fieldnames})", path=path)
        return {r["name"]: r for r in reader}


def pose_errors(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """(camera centre distance in m, rotation angle in degrees) between two cam_from_world poses."""
    c_est, c_gt = -R_est.T @ t_est, -R_gt.T @ t_gt
    cos = (np.trace(R_est @ R_gt.T) - 1) / 2
    return float(np.linalg.norm(c_est - c_gt)), float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def evaluate_localization(poses: Path, gt: Path, names: set[str] | None = None) -> dict:
    """The paper's table: median PnP inliers, median location error, % of queries within
    0-1 m, 1-3 m and > 3 m (failures count as > 3 m), median rotation error (degrees) and
    time per query, over the ground truth's queries (or ``names`` of them)."""
    truth = {e.name: e for e in read_poses(Path(gt))}
    if names is not None:
        unknown = sorted(set(names) - set(truth))
        if unknown:
            raise InputError(f"no true pose for {unknown[0]!r}", path=gt)
        truth = {n: truth[n] for n in sorted(names)}
    estimated = {e.name: e for e in read_poses(Path(poses))} if Path(poses).stat().st_size else {}
    log = read_log(log_path(poses))
    from colmap_cd.kernel.poses import quaternions_to_rotations
    dist, rot, inliers, seconds = [], [], [], []
    for name, e in truth.items():
        if name not in log:
            raise InputError(f"query {name!r} of the ground truth is not in the log", path=log_path(poses))
        inliers.append(int(log[name]["num_inliers"]))
        seconds.append(float(log[name]["seconds"]))
        if name in estimated:
            est = estimated[name]
            d, r = pose_errors(quaternions_to_rotations(est.qvec)[0], est.tvec,
                               quaternions_to_rotations(e.qvec)[0], e.tvec)
        else:
            d, r = np.inf, np.inf
        dist.append(d)
        rot.append(r)
    dist = np.array(dist)
    n = len(dist)
    return {"queries": n, "localized": int(np.isfinite(dist).sum()),
            "median_inliers": float(np.median(inliers)) if n else 0.0,
            "median_error_m": float(np.median(dist)) if n else float("nan"),
            "median_rotation_deg": float(np.median(rot)) if n else float("nan"),
            "within_1m": float(np.mean(dist <= 1.0)) if n else 0.0,
            "within_1_3m": float(np.mean((dist > 1.0) & (dist <= 3.0))) if n else 0.0,
            "beyond_3m": float(np.mean(dist > 3.0)) if n else 0.0,
            "seconds_per_query": float(np.mean(seconds)) if n else 0.0}
