"""QMGIPS: geometric query-map image pair selection.

A (query, map image) pair is selected when the camera centres are at most ``max_distance_m``
apart and the optical axes differ by at most ``max_angle_rad``, from the queries' VPS poses and
the map model's poses. A k-d tree over map centres proposes candidates; the final tests use
exactly the arithmetic of ``brute_force_pairs``, so both give the same pairs, thresholds
included.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .poses import centres_and_axes, map_centres_and_axes
from .options import option
from .stage import StageOptions, run_stage
from .workspace import Workspace

log = logging.getLogger(__name__)


@dataclass
class PairOptions(StageOptions):
    max_distance_m: float = option(1.0, "camera centres at most this far apart", unit="m")
    # The paper's 0.2 rad.
    max_angle_deg: float = option(float(np.degrees(0.2)), "optical axes at most this far apart", unit="degrees")
    batch: str | None = option(None, "only the queries of this batch (default: all)")

    def check(self):
        self.require("max_distance_m", self.max_distance_m >= 0, "must be at least 0")
        self.require("max_angle_deg", 0 <= self.max_angle_deg <= 180, "must be in [0, 180]")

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
        qi, mi, distance, angle = select_pairs(map_c, map_a, query_c, query_a,
                                               options.max_distance_m, options.max_angle_rad)
        if len(query_ids) and not len(qi):
            _hint_no_pairs(map_c, map_a, query_R, query_t, options)
        with store.transaction():
            added = store.add_pairs(query_ids[qi], map_ids[mi], distance, angle)
        ctx.counts.update(queries=len(query_ids), map_images=len(map_ids), pairs_found=int(len(qi)),
                          pairs_added=added, queries_with_pairs=int(len(np.unique(qi))))

    return run_stage(ws, "pairs", options, body)


def _hint_no_pairs(map_c, map_a, query_R, query_t, options: PairOptions) -> None:
    """Say why no query found a pair: poses given as world_from_cam, or gates too tight."""
    R_inv = np.transpose(query_R, (0, 2, 1))
    inverted_c, inverted_a = centres_and_axes(R_inv, -np.einsum("nij,nj->ni", R_inv, query_t))
    if len(select_pairs(map_c, map_a, inverted_c, inverted_a, options.max_distance_m, options.max_angle_rad)[0]):
        log.warning("no query has a map image within %g m and %g degrees, but the inverted poses would: "
                    "the poses look like world_from_cam; hloc's format and COLMAP's images.txt hold "
                    "cam_from_world", options.max_distance_m, options.max_angle_deg)
        return
    nearest = cKDTree(map_c).query(centres_and_axes(query_R, query_t)[0])[0]
    log.warning("no query has a map image within %g m and %g degrees (nearest map camera centres: median %.2f m); "
                "a sparse capture may need wider gates (--max-distance-m, --max-angle-deg)",
                options.max_distance_m, options.max_angle_deg, float(np.median(nearest)))
