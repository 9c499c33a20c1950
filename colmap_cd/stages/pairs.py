"""QMGIPS: geometric query-map image pair selection.

The paper's gates: a (query, map image) pair is selected when the camera centres are at most
``max_distance_m`` apart and the optical axes differ by at most ``max_angle_rad``, from the
queries' VPS poses and the map model's poses. A k-d tree over map centres proposes candidates;
the final tests use exactly the arithmetic of ``brute_force_pairs``, so both give the same
pairs, thresholds included.

Co-visibility (``covisible_pairs``): the map images that see the 3D points inside the query's
frustum alike, judged per point; it pairs sparse captures and turned cameras the gates refuse.
``hybrid`` takes the gates' pairs and co-visibility's for the queries the gates leave alone.

hloc's pairs files: ``--from`` takes the pairs made elsewhere (retrieval, a covisibility list)
instead of selecting, ``--export`` writes the workspace's pairs for hloc's matchers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap

from colmap_cd.colmap.map_geometry import MapGeometry, keypoint_images, map_geometry
from colmap_cd.colmap.sift_view import stage_model_dir
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.formats import query_first, read_pairs, write_pairs
from colmap_cd.kernel.lens import camera_from_db
from colmap_cd.kernel.poses import centres_and_axes, map_centres_and_axes
from colmap_cd.options import StageOptions, option
from colmap_cd.stages.stage import run_stage

log = logging.getLogger(__name__)


SELECTIONS = ("covisibility", "gates", "hybrid")


@dataclass
class PairOptions(StageOptions):
    # hybrid: the gates' pairs on a street of crowd-sourced queries, co-visibility's on a sparse
    # capture they leave alone (benchmarks/README.md, "Issue 24").
    selection: str = option("hybrid", "gates: the paper's camera distance and axis angle; covisibility: map "
                            "images seeing the 3D points in the query's VPS frustum alike, judged per point; "
                            "hybrid: the gates' pairs, co-visibility's for queries the gates leave without one",
                            choices=SELECTIONS)
    max_distance_m: float = option(1.0, "gates: camera centres at most this far apart", unit="m")
    # The paper's 0.2 rad.
    max_angle_deg: float = option(float(np.degrees(0.2)), "gates: optical axes at most this far apart",
                                  unit="degrees")
    max_depth_m: float = option(50.0, "covisibility: map points at most this far from the query", unit="m")
    max_view_angle_deg: float = option(30.0, "covisibility: a point's two viewing rays at most this far apart",
                                       unit="degrees")
    max_scale: float = option(2.0, "covisibility: a point's two viewing distances within this factor")
    min_points: int = option(50, "covisibility: 3D points of the map image the query sees alike, at least")
    min_share: float = option(0.2, "covisibility: and at least this share of the map image's 3D points")
    # 3: castle-P30 F1 0.921 against 0.877 at 10, fountain-P11 the same (benchmarks/README.md).
    max_pairs: int = option(3, "covisibility: pairs per query, the largest shares first")
    batch: str | None = option(None, "only the queries of this batch; none: all")
    from_file: str | None = option(None, "take the pairs from an hloc pairs file instead of selecting them (a "
                                    "query's and a map image's name a line, either first)", flag="--from",
                                    metavar="FILE")
    export_to: str | None = option(None, "also write the workspace's pairs (of --batch) as an hloc pairs file, "
                                    "the query first", flag="--export", metavar="FILE", runtime=True)

    def check(self):
        self.require("max_distance_m", self.max_distance_m >= 0, "must be at least 0")
        self.require("max_angle_deg", 0 <= self.max_angle_deg <= 180, "must be in [0, 180]")
        self.require("max_depth_m", self.max_depth_m > 0, "must be positive")
        self.require("max_view_angle_deg", 0 <= self.max_view_angle_deg <= 180, "must be in [0, 180]")
        self.require("max_scale", self.max_scale >= 1, "must be at least 1")
        self.require("min_points", self.min_points >= 1, "must be at least 1")
        self.require("min_share", 0 <= self.min_share <= 1, "must be in [0, 1]")
        self.require("max_pairs", self.max_pairs >= 1, "must be at least 1")
        if self.from_file is not None and not Path(self.from_file).is_file():
            raise InputError("no such pairs file", path=self.from_file, flag="--from")
        if self.export_to is not None and not Path(self.export_to).parent.is_dir():
            raise InputError("no such folder for --export", path=Path(self.export_to).parent)

    @property
    def max_angle_rad(self) -> float:
        return float(np.radians(self.max_angle_deg))


def _distance_and_angle(map_centres, map_axes, query_centres, query_axes, qi, mi):
    """The one formula both selectors use, so that they agree to the last bit."""
    distance = np.linalg.norm(query_centres[qi] - map_centres[mi], axis=-1)
    cosine = np.einsum("ij,ij->i", query_axes[qi], map_axes[mi])
    angle = np.arccos(np.clip(cosine, -1.0, 1.0))
    return distance, angle


def select_pairs(map_centres, map_axes, query_centres, query_axes, max_distance_m, max_angle_rad):
    """Pairs within the thresholds, via a k-d tree over map centres.

    Args: map_centres (M, 3), map_axes (M, 3), query_centres (Q, 3), query_axes (Q, 3), world.
    Returns (query_index (P,), map_index (P,), distance_m (P,), angle_rad (P,)) sorted by
    (query_index, map_index).
    """
    from scipy.spatial import cKDTree
    map_centres, map_axes = np.asarray(map_centres, np.float64), np.asarray(map_axes, np.float64)
    query_centres, query_axes = np.asarray(query_centres, np.float64), np.asarray(query_axes, np.float64)
    if len(map_centres) == 0 or len(query_centres) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0), np.zeros(0)
    tree = cKDTree(map_centres)
    # A hair wider than the threshold: the exact test below decides at the boundary.
    radius = max_distance_m * (1 + 1e-9) + 1e-12
    candidates = tree.query_ball_point(query_centres, radius)
    counts = np.fromiter((len(c) for c in candidates), np.int64, len(candidates))
    qi = np.repeat(np.arange(len(query_centres)), counts)
    mi = np.fromiter((m for c in candidates for m in c), np.int64, int(counts.sum()))
    distance, angle = _distance_and_angle(map_centres, map_axes, query_centres, query_axes, qi, mi)
    keep = (distance <= max_distance_m) & (angle <= max_angle_rad)
    qi, mi, distance, angle = qi[keep], mi[keep], distance[keep], angle[keep]
    order = np.lexsort((mi, qi))
    return qi[order], mi[order], distance[order], angle[order]


def brute_force_pairs(map_centres, map_axes, query_centres, query_axes, max_distance_m, max_angle_rad,
                      chunk: int = 256):
    """Reference all-pairs selection (same arguments and result as select_pairs)."""
    map_centres, map_axes = np.asarray(map_centres, np.float64), np.asarray(map_axes, np.float64)
    query_centres, query_axes = np.asarray(query_centres, np.float64), np.asarray(query_axes, np.float64)
    out = []
    for start in range(0, len(query_centres), chunk):
        q = np.arange(start, min(start + chunk, len(query_centres)))
        qi, mi = np.repeat(q, len(map_centres)), np.tile(np.arange(len(map_centres)), len(q))
        distance, angle = _distance_and_angle(map_centres, map_axes, query_centres, query_axes, qi, mi)
        keep = (distance <= max_distance_m) & (angle <= max_angle_rad)
        out.append((qi[keep], mi[keep], distance[keep], angle[keep]))
    if not out:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0), np.zeros(0)
    return tuple(np.concatenate(parts) for parts in zip(*out))


@dataclass
class QueryView:
    """A query as the co-visibility selection sees it: its VPS pose and camera."""

    R: np.ndarray  # (3, 3) cam_from_world rotation
    t: np.ndarray  # (3,) cam_from_world translation
    camera: pycolmap.Camera


def observations(geometry: MapGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every observation of a 3D point in the map, sorted by point: (map image index into
    geometry.image_ids (K,), index of the point into geometry.point_ids (K,)), and the first
    observation of each point (P + 1,) as offsets into them."""
    ids = np.asarray(geometry.point3D_ids)
    image_of = keypoint_images(geometry)
    has = ids >= 0
    point_index = np.searchsorted(np.asarray(geometry.point_ids), ids[has])
    order = np.argsort(point_index, kind="stable")
    point_index, image_index = point_index[order], image_of[has][order]
    offsets = np.searchsorted(point_index, np.arange(len(geometry.point_ids) + 1))
    return image_index, point_index, offsets


def covisible_pairs(geometry: MapGeometry, queries: list[QueryView], max_depth_m: float, max_angle_rad: float,
                    max_scale: float, min_points: int, min_share: float, max_pairs: int):
    """Map images that observe the 3D points inside each query's VPS frustum, judged per point.

    A map point is seen by the query when it is in front of it, within ``max_depth_m``, and
    projects inside its frame (the camera's own model). An observation of such a point by a
    map image counts when the two viewing rays to the point are within ``max_angle_rad`` and
    their lengths within a factor ``max_scale``: the point looks alike from both. A map image
    pairs with the query when at least ``min_points`` of its 3D points count and they are at
    least ``min_share`` of its 3D points; the ``max_pairs`` with the largest share are kept.

    Returns (query_index (P,), map_index (P,) into geometry.image_ids, shared points (P,))
    sorted by (query_index, map_index).
    """
    from scipy.spatial import cKDTree
    xyz = np.asarray(geometry.point_xyz)
    poses = np.asarray(geometry.cam_from_world)
    map_centres, _ = centres_and_axes(poses[:, :, :3], poses[:, :, 3])
    image_index, point_index, offsets = observations(geometry)
    backed = np.bincount(image_index, minlength=len(map_centres))
    tree = cKDTree(xyz) if len(xyz) else None
    out_q, out_m, out_n = [], [], []
    for qi, q in enumerate(queries):
        centre = -q.R.T @ q.t
        near = np.asarray(tree.query_ball_point(centre, max_depth_m), np.int64) if tree is not None else []
        if len(near) == 0:
            continue
        in_cam = xyz[near] @ q.R.T + q.t
        front = in_cam[:, 2] > 1e-3
        near, in_cam = near[front], in_cam[front]
        uv = q.camera.img_from_cam(in_cam)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < q.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < q.camera.height)
        near = near[inside]
        # The observations of the points in the frustum.
        starts, counts = offsets[near], offsets[near + 1] - offsets[near]
        rows = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
        images, points = image_index[rows], point_index[rows]
        ray_q, ray_m = xyz[points] - centre, xyz[points] - map_centres[images]
        len_q, len_m = np.linalg.norm(ray_q, axis=1), np.linalg.norm(ray_m, axis=1)
        cosine = np.einsum("ij,ij->i", ray_q, ray_m) / np.maximum(len_q * len_m, 1e-12)
        ratio = len_q / np.maximum(len_m, 1e-12)
        alike = (cosine >= np.cos(max_angle_rad)) & (ratio <= max_scale) & (ratio >= 1 / max_scale)
        shared = np.bincount(images[alike], minlength=len(map_centres))
        share = np.divide(shared, backed, out=np.zeros(len(backed)), where=backed > 0)
        chosen = np.nonzero((shared >= min_points) & (share >= min_share))[0]
        chosen = np.sort(chosen[np.argsort(-share[chosen], kind="stable")[:max_pairs]])
        out_q.append(np.full(len(chosen), qi, np.int64))
        out_m.append(chosen)
        out_n.append(shared[chosen])
    if not out_q:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    return np.concatenate(out_q), np.concatenate(out_m), np.concatenate(out_n)


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    gates = f"within {o.max_distance_m:g} m and {o.max_angle_deg:.4g} degrees"
    how = {"gates": gates, "covisibility": "by co-visibility",
           "hybrid": f"({c.get('queries_with_gated_pairs', 0)} queries {gates}, the others by co-visibility)"}
    how = f"from {o.from_file}" if o.from_file is not None else how[o.selection]
    yield (f"{c['pairs_found']} pairs {how} for {c['queries_with_pairs']} of {c['queries']} queries, "
           f"{c['pairs_added']} new")
    if "pairs_exported" in c:
        yield f"{c['pairs_exported']} pairs written to {o.export_to}"


def main(ws: Workspace, options: PairOptions) -> dict:
    """Select pairs for the workspace's queries and add the new ones to cd_pairs. Pairs are
    only ever added: other thresholds add the pairs they find, and keep those already there."""
    def body(ctx):
        store = ctx.store
        map_ids = ctx.headers.image_ids
        map_c, map_a = map_centres_and_axes(ctx.headers, map_ids)
        batches = store.batches()
        if options.batch is not None and options.batch not in batches:
            raise InputError(f"--batch {options.batch}: no such batch in {ws.database} "
                             f"(batches: {', '.join(batches) or 'none; run colmap-cd queries add'})")
        query_ids, query_R, query_t = store.query_poses(options.batch)
        if not len(query_ids):
            log.warning("no query images in the workspace yet: run 'colmap-cd queries add' first")
        query_c, query_a = centres_and_axes(query_R, query_t)
        qi = mi = np.zeros(0, np.int64)
        if options.from_file is not None:
            qi, mi = _pairs_from_file(store, options, query_ids, map_ids)
        elif options.selection in ("gates", "hybrid"):
            qi, mi, _, _ = select_pairs(map_c, map_a, query_c, query_a, options.max_distance_m, options.max_angle_rad)
        gated = len(np.unique(qi))
        if options.from_file is None and options.selection in ("covisibility", "hybrid"):
            alone = np.setdiff1d(np.arange(len(query_ids)), qi)
            cq, cm = _covisible(ws, store, map_ids, query_ids[alone], query_R[alone], query_t[alone], options)
            qi, mi = np.concatenate([qi, alone[cq]]), np.concatenate([mi, cm])
            order = np.lexsort((mi, qi))
            qi, mi = qi[order], mi[order]
        if len(query_ids) and not len(qi) and options.from_file is None:
            _hint_no_pairs(map_c, map_a, query_R, query_t, options)
        distance, angle = _distance_and_angle(map_c, map_a, query_c, query_a, qi, mi)
        with store.transaction():
            added = add_pairs(store, query_ids[qi], map_ids[mi], distance, angle)
        ctx.counts.update(queries=len(query_ids), map_images=len(map_ids), pairs_found=int(len(qi)),
                          pairs_added=added, queries_with_pairs=int(len(np.unique(qi))),
                          queries_with_gated_pairs=gated)
        if options.export_to is not None:
            ctx.counts["pairs_exported"] = export_pairs(store, options.export_to, set(map(int, query_ids)))

    return run_stage(ws, "pairs", options, body)


def _pairs_from_file(store: Store, options: PairOptions, query_ids, map_ids) -> tuple[np.ndarray, np.ndarray]:
    """The pairs of ``options.from_file``: (index into query_ids (P,), index into map_ids (P,)),
    by query then map image. Each line names one query (of --batch, when given) and one
    registered map image, in either order; anything else is an InputError naming its line."""
    path = options.from_file
    ids_by_name = store.image_ids_by_name()
    query_index = {int(q): n for n, q in enumerate(query_ids)}
    map_index = {int(m): n for n, m in enumerate(map_ids)}
    other_queries = store.query_image_ids() - set(query_index)
    qi, mi = [], []
    for line, a, b in read_pairs(path):
        for name in (a, b):
            if name not in ids_by_name:
                raise InputError(f"unknown image {name!r}: neither a query nor a map image of {store.path}",
                                 path=path, line=line)
        ia, ib = ids_by_name[a], ids_by_name[b]
        oriented = query_first(ia, ib, query_index.__contains__, map_index.__contains__)
        if oriented is None:
            batch = f" of batch {options.batch}" if options.batch is not None and {ia, ib} & other_queries else ""
            raise InputError(f"{a!r} and {b!r} are not a query{batch} and a registered map image", path=path,
                             line=line)
        q, m = oriented
        qi.append(query_index[q])
        mi.append(map_index[m])
    qi, mi = np.array(qi, np.int64), np.array(mi, np.int64)
    order = np.lexsort((mi, qi))
    return qi[order], mi[order]


def export_pairs(store: Store, path: Path, query_ids: set[int]) -> int:
    """Write the workspace's pairs of these queries as an hloc pairs file (query name, map image
    name a line, by pair id); returns how many."""
    images = store.images()
    rows = [(images[p.query_image_id].name, images[p.map_image_id].name)
            for p in sorted(store.pairs(), key=lambda p: p.pair_id) if p.query_image_id in query_ids]
    write_pairs(path, rows)
    return len(rows)


def _covisible(ws: Workspace, store, map_ids, query_ids, query_R, query_t, options: PairOptions):
    """covisible_pairs for these queries: (index into query_ids (P,), index into map_ids (P,))."""
    if not len(query_ids):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    images, cameras = store.images(), store.cameras()
    views = [QueryView(R, t, camera_from_db(cameras[images[int(i)].camera_id]))
             for i, R, t in zip(query_ids, query_R, query_t)]
    geometry = map_geometry(ws.root / "cd_cache", stage_model_dir(ws, store))
    qi, k, _ = covisible_pairs(geometry, views, options.max_depth_m, float(np.radians(options.max_view_angle_deg)),
                               options.max_scale, options.min_points, options.min_share, options.max_pairs)
    # cd_pairs rows are by map image id; the geometry's images are the model's registered ones.
    index_of = {int(m): n for n, m in enumerate(map_ids)}
    return qi, np.array([index_of[int(m)] for m in np.asarray(geometry.image_ids)[k]], np.int64)


def _hint_no_pairs(map_c, map_a, query_R, query_t, options: PairOptions) -> None:
    """Say why no query found a pair: poses given as world_from_cam, or the selection too tight."""
    from scipy.spatial import cKDTree
    R_inv = np.transpose(query_R, (0, 2, 1))
    inverted_c, inverted_a = centres_and_axes(R_inv, -np.einsum("nij,nj->ni", R_inv, query_t))
    if len(select_pairs(map_c, map_a, inverted_c, inverted_a, options.max_distance_m, options.max_angle_rad)[0]):
        log.warning("no query has a pair, but the inverted poses would have map images within %g m and %g degrees: "
                    "the poses look like world_from_cam; hloc's format and COLMAP's images.txt hold "
                    "cam_from_world", options.max_distance_m, options.max_angle_deg)
        return
    if options.selection == "gates":
        nearest = cKDTree(map_c).query(centres_and_axes(query_R, query_t)[0])[0]
        log.warning("no query has a map image within %g m and %g degrees (nearest map camera centres: median "
                    "%.2f m); a sparse capture may need wider gates (--max-distance-m, --max-angle-deg) or "
                    "--selection hybrid", options.max_distance_m, options.max_angle_deg, float(np.median(nearest)))
        return
    log.warning("no query sees %d or more of a map image's 3D points alike (within %g degrees and a factor %g of "
                "distance): are the VPS poses in the map's frame? (--min-points, --max-view-angle-deg)",
                options.min_points, options.max_view_angle_deg, options.max_scale)


def add_pairs(store: Store, query_ids, map_ids, distances, angles) -> int:
    """Insert selected pairs; pairs already present are left as they are. Returns how
    many were added."""
    before = store.conn.total_changes
    store.conn.executemany(
        "INSERT OR IGNORE INTO cd_pairs (query_image_id, map_image_id, distance_m, angle_rad, status)"
        " VALUES (?, ?, ?, ?, 'selected')",
        zip(map(int, query_ids), map(int, map_ids), map(float, distances), map(float, angles)))
    return store.conn.total_changes - before


def set_statuses(store: Store, rows) -> None:
    """Move pairs on: ``rows`` of (status, reason, pair_id), the status aligned or rejected
    (align) or detected (detect), the reason None unless rejected."""
    store.conn.executemany("UPDATE cd_pairs SET status = ?, reason = ? WHERE pair_id = ?",
                           ((status, reason, int(pair_id)) for status, reason, pair_id in rows))
