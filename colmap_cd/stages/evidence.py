"""Changed 3D points from every pair's evidence, over batches (the ``evidence`` stage).

Master masks form only where one map image collects many pairs, and the biggest changes break
alignment; the votes of every pair say more. Each judged vote of a map keypoint with a 3D point
(``cd_feature_votes``: changed or unchanged; ignored votes say nothing) is evidence about that
point: a log-likelihood ratio of changed against unchanged, by what kind of vote it is:

  ===============================  =========================  ===============================
  vote                             of an aligned pair         of a rejected pair
  ===============================  =========================  ===============================
  changed, inside the mask         ``llr_changed_in_mask``    ``llr_probe_changed_in_mask``
  changed, outside the mask        ``llr_changed``            ``llr_probe_changed``
  unchanged, inside the mask       ``llr_unchanged_in_mask``  ``llr_probe_unchanged_in_mask``
  unchanged, outside the mask      ``llr_unchanged``          ``llr_probe_unchanged``
  ===============================  =========================  ===============================

An aligned pair's mask is its map-side change mask; a rejected pair's is its probe's
(pose_probe.py: the map keypoints projected by the query's VPS pose and tested there, the
segments whose votes say changed). The mask is the pair's decision over the keypoint's segment
(the votes around it, the same-structure test), and it says more than the keypoint's own test:
with the defaults every vote inside a mask, an aligned pair's or a probe's, adds 1 whatever its
own verdict, an aligned pair's unchanged vote outside its mask takes 1 away, a probe's changed
vote outside its mask adds 0.25, and the other kinds say nothing. The master masks of the paper
are means of the pair masks; counted per point, they need nothing more. The defaults were chosen
on the point-level decision of seed 0 of the sample's default and hard presets
(benchmarks/README.md, "Issue 22").

One map image's votes of a point are not independent: its one keypoint, with one descriptor
and one segment, compared with query after query of one place (23 rejected pairs of one map
image put the same unchanged keypoints inside their probes' masks on the hard preset). Per
batch, the votes of each (point, map image) are summed and capped at ``image_cap``: one map
image's many queries can mark a point, but not outweigh the other map images that see it
unchanged; then the votes of one batch are summed per point and capped at ``batch_cap`` (the
queries of one afternoon). Batches are combined in the order they arrived as the forward pass
of a two-state Markov chain: between two batches that see the point, its state flips with
probability ``batch_switch`` (p), so the log-odds L carried from the older batches becomes
log(((1 - p) e^L + p) / (p e^L + 1 - p)) before the newer batch's sum is added. That is L
itself while L is small, and never more than log((1 - p) / p) either way (2.9 with p = 0.05):
batches that agree add up, as one batch's votes do, and a change undone, or an old false alarm,
follows the newer queries once they say so with that much evidence. With the prior (added
with the first batch), the point's log-odds L and its confidence P(changed) = 1 / (1 + exp(-L)): ``changed``
when P >= ``min_confidence``, ``unchanged`` when P <= 1 - ``min_confidence``, ``unknown``
between (too little evidence). With the defaults a point is changed when the masks covering
it outnumber the aligned pairs that see it unchanged by three, one map image counting three
at most. Every batch's capped sum is kept in ``cd_point_evidence``; ``--drop-batch NAME``
recomputes the states without the named batches' votes.

On a map whose features are not SIFT (its SIFT view, colmap/sift_view.py) some of a point's
observations have no view keypoint of their own: each takes the votes of the view keypoint
nearest to it (``with_extra_ties``) and a vote inside the mask of every aligned pair of its image
whose map-side mask covers it (``with_mask_votes``). The view's own points (its SIFT triangulated
where the model has no observation) are judged as the model's are and count as their
neighbours below; cd_point_changes holds the model's points only.

A point no query judged (hidden behind a parked car in every query, or its votes too weak
either way) takes the evidence around it: with at least ``min_neighbours`` judged points within
``neighbour_radius_m`` (the paper's 1 m search radius), its log-odds is the prior plus their mean
evidence (log-odds minus prior), and its source ``neighbours``. A change is a region of the
map; a point that has evidence of its own keeps it.

The stage reads the whole map's votes at once and is cheap (10 million votes in seconds,
benchmarks/bench_evidence.py), so it redoes everything when what it reads changed and is skipped
otherwise.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from colmap_cd.colmap.map_geometry import MapGeometry, keypoint_images, map_geometry
from colmap_cd.colmap.sift_view import extra_ties, stage_model_dir, untied_observations, view_point_ids_from
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.options import Options, StageOptions, option
from colmap_cd.stages.detect import map_masks_of
from colmap_cd.stages.stage import require_stage, rows_digest, run_stage

log = logging.getLogger(__name__)

SIGNIFICANT_FRACTION = 0.05  # the paper: an image changed in 5 % of its 3D-backed features
STATES = ("changed", "unchanged", "unknown")
#: A state's colour in point clouds (changes --format ply), as the report's top view draws it.
STATE_RGB = {"changed": (255, 0, 0), "unchanged": (44, 160, 44), "unknown": (148, 103, 189)}


@dataclass
class ChangesOptions(Options):
    format: str = option("text", "text (a table), csv (one row per image or point), json (both lists) or ply "
                         "(the points, coloured by state, into --out)", choices=("text", "csv", "json", "ply"))
    out: Path | None = option(None, "the file --format ply writes", metavar="FILE.ply")
    list: str = option("images", "what text and csv list", choices=("images", "points"))
    state: str = option("changed", "the 3D points listed, by state", choices=(*STATES, "all"))
    significant: float = option(SIGNIFICANT_FRACTION, "share of an image's 3D-backed features that makes it "
                                "significantly changed", metavar="FRACTION")

    def check(self) -> None:
        if self.format == "ply" and self.out is None:
            raise InputError("--format ply writes a file: name it with --out FILE.ply")
        if self.format != "ply" and self.out is not None:
            raise InputError(f"--out is for --format ply (--format {self.format} prints)")
        if self.out is not None and not Path(self.out).parent.is_dir():
            raise InputError("no such folder for --out", path=Path(self.out).parent)


class PointChange(NamedTuple):
    """A cd_point_changes row."""

    point3D_id: int
    changed: int  # 0 / 1
    source: str | None  # direct / indirect (a master mask marked an observation) / pairs
    votes_changed: int
    votes_total: int
    state: str  # changed / unchanged / unknown
    log_odds: float
    confidence: float  # P(changed)


@dataclass
class EvidenceOptions(StageOptions):
    # Chosen on seed 0 of the default and hard presets together (benchmarks/README.md, "Issue 22").
    llr_changed_in_mask: float = option(1.0, "aligned pair: a changed vote inside the pair's mask")
    llr_changed: float = option(0.0, "aligned pair: a changed vote outside the pair's mask")
    llr_unchanged_in_mask: float = option(1.0, "aligned pair: an unchanged vote inside the pair's mask")
    llr_unchanged: float = option(-1.0, "aligned pair: an unchanged vote outside the pair's mask")
    llr_probe_changed_in_mask: float = option(1.0, "rejected pair: a changed vote inside the probe's mask")
    llr_probe_changed: float = option(0.25, "rejected pair: a changed vote outside the probe's mask")
    llr_probe_unchanged_in_mask: float = option(1.0, "rejected pair: an unchanged vote inside the probe's mask")
    llr_probe_unchanged: float = option(0.0, "rejected pair: an unchanged vote outside the probe's mask")
    prior_log_odds: float = option(-0.5, "log-odds of changed before any vote")
    image_cap: float = option(3.0, "one map image's summed log-odds of a point in one batch is capped at this, both "
                              "ways (its keypoint compared with many queries)")
    batch_cap: float = option(8.0, "one batch's summed log-odds of a point is capped at this, both ways")
    batch_switch: float = option(0.05, "the chance that a point's state flips between two batches that see it: "
                                 "the older batches' log-odds count up to log((1 - p) / p) either way; 0: they "
                                 "add up without bound, 0.5: the newest batch alone")
    min_confidence: float = option(0.9, "changed when P(changed) is at least this, unchanged when at most 1 minus "
                                   "it, unknown between")
    drop_batches: tuple = option((), "batches whose votes are left out", flag="--drop-batch", metavar="NAME,NAME,...")
    neighbour_radius_m: float = option(1.0, "a point without a state of its own takes the mean evidence of the judged "
                                       "points within this; 0: off", unit="m")
    min_neighbours: int = option(5, "judged points it needs there")

    def check(self):
        self.drop_batches = tuple(self.drop_batches)
        self.require("image_cap", self.image_cap > 0, "must be positive")
        self.require("batch_cap", self.batch_cap > 0, "must be positive")
        self.require("batch_switch", 0 <= self.batch_switch <= 0.5, "must be in [0, 0.5]")
        self.require("min_confidence", 0.5 <= self.min_confidence < 1, "must be in [0.5, 1)")
        self.require("neighbour_radius_m", self.neighbour_radius_m >= 0, "must be at least 0")
        self.require("min_neighbours", self.min_neighbours >= 1, "must be at least 1")

    def vote_llrs(self) -> np.ndarray:
        """(8,) the log-likelihood ratio of each vote kind (vote_kinds' codes)."""
        return np.array([self.llr_changed_in_mask, self.llr_changed, self.llr_unchanged_in_mask,
                         self.llr_unchanged, self.llr_probe_changed_in_mask, self.llr_probe_changed,
                         self.llr_probe_unchanged_in_mask, self.llr_probe_unchanged])


def vote_kinds(changed: np.ndarray, in_mask: np.ndarray, probe: np.ndarray) -> np.ndarray:
    """(V,) int codes 0-7 of votes (EvidenceOptions.vote_llrs' order) from (V,) bools: the
    vote is changed, the pair's (or probe's) mask covers it, it is a rejected pair's."""
    return 4 * probe.astype(np.int64) + np.where(changed, np.where(in_mask, 0, 1), np.where(in_mask, 2, 3))


@dataclass
class FusedPoints:
    """Points with votes and their fused log-odds; rows of every (point, batch)."""

    point_ids: np.ndarray  # (P,) int64, sorted
    log_odds: np.ndarray  # (P,) float64, prior included
    votes_changed: np.ndarray  # (P,) int64
    votes_total: np.ndarray  # (P,) int64
    batch_point: np.ndarray  # (B,) int64 point of each (point, batch) row
    batch_index: np.ndarray  # (B,) int64 batch (arrival order) of each row
    batch_log_odds: np.ndarray  # (B,) float64 the batch's capped sum
    batch_changed: np.ndarray  # (B,) int64
    batch_unchanged: np.ndarray  # (B,) int64


def fuse(point_ids: np.ndarray, map_image_ids: np.ndarray, batch: np.ndarray, llr: np.ndarray, changed: np.ndarray,
         prior: float, image_cap: float, cap: float, switch: float) -> FusedPoints:
    """Fuse V votes: point_ids (V,), map_image_ids (V,) the map image whose keypoint voted,
    batch (V,) arrival index, llr (V,), changed (V,) bool.

    Per (point, map image, batch): the sum of llr, clipped to [-image_cap, image_cap]; per
    (point, batch): the sum of those, clipped to [-cap, cap]; per point: prior + its first
    batch's sum, then for each newer batch carried (``carried``, flip probability ``switch``)
    plus that batch's sum. Two sorts of the votes and bincounts, then one vector step per batch
    rank (a point's k-th batch).
    """
    num_batches = int(batch.max()) + 1 if len(batch) else 1
    images, image_rank = np.unique(map_image_ids, return_inverse=True)
    per_point = max(len(images), 1) * num_batches
    keys, inverse = np.unique((point_ids * len(images) + image_rank) * num_batches + batch, return_inverse=True)
    image_sums = np.clip(np.bincount(inverse, weights=llr, minlength=len(keys)), -image_cap, image_cap)
    image_changed = np.bincount(inverse, weights=changed, minlength=len(keys))
    image_total = np.bincount(inverse, minlength=len(keys))
    keys, inverse = np.unique(keys // per_point * num_batches + keys % num_batches, return_inverse=True)
    sums = np.clip(np.bincount(inverse, weights=image_sums, minlength=len(keys)), -cap, cap)
    n_changed = np.bincount(inverse, weights=image_changed, minlength=len(keys)).astype(np.int64)
    n_total = np.bincount(inverse, weights=image_total, minlength=len(keys)).astype(np.int64)
    row_point, row_batch = keys // num_batches, keys % num_batches
    # Rows are sorted by point, then batch: a row's rank is its place in its point's run.
    points, start, count = np.unique(row_point, return_index=True, return_counts=True)
    group = np.repeat(np.arange(len(points)), count)
    rank = np.arange(len(keys)) - np.repeat(start, count)
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(int(count.max(initial=0)) + 1))
    log_odds = np.full(len(points), float(prior))
    for k in range(len(bounds) - 1):
        rows = order[bounds[k]:bounds[k + 1]]
        at = group[rows]
        log_odds[at] = (log_odds[at] if k == 0 else carried(log_odds[at], switch)) + sums[rows]
    return FusedPoints(points, log_odds,
                       np.bincount(group, weights=n_changed, minlength=len(points)).astype(np.int64),
                       np.bincount(group, weights=n_total, minlength=len(points)).astype(np.int64),
                       row_point, row_batch, sums, n_changed, n_total - n_changed)


def carried(log_odds: np.ndarray, switch: float) -> np.ndarray:
    """Log-odds carried to the next batch when the state flips with probability ``switch``:
    log(((1 - p) e^L + p) / (p e^L + 1 - p))."""
    with np.errstate(divide="ignore"):
        stay, flip = np.log1p(-switch), np.log(switch)
    return np.logaddexp(stay + log_odds, flip) - np.logaddexp(flip + log_odds, stay)


def brute_force_fuse(point_ids, map_image_ids, batch, llr, changed, prior: float, image_cap: float, cap: float,
                     switch: float) -> dict[int, float]:
    """point -> log-odds, as fuse() computes them, by dictionaries and loops: the benchmark's
    and the tests' reference."""
    per_image: dict[int, dict[int, dict[int, float]]] = {}
    for p, m, b, v in zip(point_ids.tolist(), map_image_ids.tolist(), batch.tolist(), llr.tolist()):
        sums = per_image.setdefault(p, {}).setdefault(b, {})
        sums[m] = sums.get(m, 0.0) + v
    out = {}
    for p, batches in per_image.items():
        total = prior
        for k, b in enumerate(sorted(batches)):
            batch_sum = sum(min(image_cap, max(-image_cap, v)) for v in batches[b].values())
            if k:  # the Markov step, written for either sign of the log-odds without overflow
                e = math.exp(-abs(total))
                flip = math.log(((1 - switch) + switch * e) / (switch + (1 - switch) * e))
                total = flip if total >= 0 else -flip
            total += min(cap, max(-cap, batch_sum))
        out[p] = total
    return out


def states_of(log_odds: np.ndarray, min_confidence: float) -> np.ndarray:
    """(P,) indices into STATES."""
    threshold = np.log(min_confidence / (1 - min_confidence))
    return np.where(log_odds >= threshold, 0, np.where(log_odds <= -threshold, 1, 2))


def confidence_of(log_odds: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-log_odds))


def from_neighbours(xyz: np.ndarray, log_odds: np.ndarray, judged: np.ndarray, prior: float, radius_m: float,
                    min_neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """For the points not judged: (indices into xyz (K,), log-odds (K,)) of those with at least
    min_neighbours judged points within radius_m: the prior plus those points' mean (log-odds -
    prior). xyz (N, 3) world positions, log_odds (N,) (read where judged), judged (N,) bool."""
    from scipy.spatial import cKDTree
    inside, outside = np.nonzero(judged)[0], np.nonzero(~judged)[0]
    if radius_m <= 0 or len(inside) == 0 or len(outside) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    pairs = cKDTree(xyz[outside]).sparse_distance_matrix(cKDTree(xyz[inside]), radius_m, output_type="ndarray")
    count = np.bincount(pairs["i"], minlength=len(outside))
    total = np.bincount(pairs["i"], weights=log_odds[inside][pairs["j"]] - prior, minlength=len(outside))
    enough = count >= min_neighbours
    return outside[enough], prior + total[enough] / count[enough]


def vote_points(geometry: MapGeometry, map_image_ids: np.ndarray, point2D_idx: np.ndarray) -> np.ndarray:
    """(V,) 3D point ids of map keypoints (map_image_ids (V,), point2D_idx (V,)); -1 for none."""
    k = np.searchsorted(geometry.image_ids, map_image_ids)
    known = (k < len(geometry.image_ids)) & (geometry.image_ids[np.minimum(k, len(geometry.image_ids) - 1)]
                                              == map_image_ids)
    rows = np.asarray(geometry.keypoint_offsets)[np.minimum(k, len(geometry.image_ids) - 1)] + point2D_idx
    out = np.full(len(map_image_ids), -1, np.int64)
    out[known] = np.asarray(geometry.point3D_ids)[rows[known]]
    return out


def image_shares(geometry: MapGeometry, changed_points: np.ndarray,
                 view_points_from: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image_ids (N,), 3D-backed features (N,), of those on changed points (N,)) per registered
    image; the features on the SIFT view's own points (ids from ``view_points_from``) left out."""
    ids = np.asarray(geometry.point3D_ids)
    image_of = keypoint_images(geometry)
    backed = (ids >= 0) & (ids < view_points_from if view_points_from is not None else True)
    changed = backed & np.isin(ids, changed_points)
    n = len(geometry.image_ids)
    return (np.asarray(geometry.image_ids), np.bincount(image_of[backed], minlength=n),
            np.bincount(image_of[changed], minlength=n))


def significant_images(ws: Workspace, model_dir: Path, changed_points, fraction: float = SIGNIFICANT_FRACTION,
                       view_points_from: int | None = None) -> dict[int, tuple]:
    """Registered image id -> (3D-backed features, of those on changed_points, share, share >=
    fraction), from the cached arrays of the model in model_dir (sift_view.stage_model_dir); the
    features on the SIFT view's own points (ids from ``view_points_from``, view_point_ids_from)
    are not counted."""
    image_ids, backed, on_changed = image_shares(map_geometry(ws.root / "cd_cache", model_dir),
                                                 np.fromiter(changed_points, np.int64), view_points_from)
    share = np.divide(on_changed, backed, out=np.zeros(len(backed)), where=backed > 0)
    return {int(i): (int(b), int(c), float(f), bool(f >= fraction))
            for i, b, c, f in zip(image_ids, backed, on_changed, share)}


def inputs_digest(store: Store) -> str:
    """What evidence reads besides the model: the votes, the masks, the batches and the observation marks."""
    return rows_digest(evidence_inputs_summary(store))


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    dropped = f", batches {', '.join(c['dropped_batches'])} left out" if c["dropped_batches"] else ""
    yield (f"{c['points_changed']} changed, {c['points_unchanged']} unchanged and {c['points_unknown']} unknown 3D "
           f"points from {c['votes']} votes ({c['votes_of_probes']} of rejected pairs) of {c['batches']} batches"
           f"{dropped}; {c['significant_images']} map images significantly changed")


def main(ws: Workspace, options: EvidenceOptions) -> dict:
    """Fuse every judged vote into 3D point states; skipped when nothing it reads changed."""
    def body(ctx):
        store = ctx.store
        batches = store.batches()
        unknown = [b for b in options.drop_batches if b not in batches]
        if unknown:
            raise InputError(f"--drop-batch: no batch {unknown[0]!r} in {ws.database} (batches: "
                             f"{', '.join(batches) or 'none'})")
        model_dir = stage_model_dir(ws, store)
        geometry = MapGeometry(map_geometry(ws.root / "cd_cache", model_dir).folder)
        votes = judged_votes(store)
        points = vote_points(geometry, votes["map_image_id"], votes["point2D_idx"])
        untied = untied_observations(ws, store)
        if untied is not None:  # a SIFT view: votes for the observations no keypoint stands for
            votes, points = with_extra_ties(votes, points, *extra_ties(store, untied))
            votes, points = with_mask_votes(votes, points, store, untied)
        llr = options.vote_llrs()[vote_kinds(votes["changed"], votes["in_mask"], votes["probe"])]
        has = points >= 0
        fused_all = fuse(points[has], votes["map_image_id"][has], votes["batch"][has], llr[has], votes["changed"][has],
                         options.prior_log_odds, options.image_cap, options.batch_cap, options.batch_switch)
        dropped = np.isin(votes["batch"], [batches.index(b) for b in options.drop_batches])
        kept = has & ~dropped
        # The states leave the dropped batches out; every batch's contribution is kept all the same.
        fused = fused_all if not dropped.any() else fuse(
            points[kept], votes["map_image_id"][kept], votes["batch"][kept], llr[kept], votes["changed"][kept],
            options.prior_log_odds, options.image_cap, options.batch_cap, options.batch_switch)
        # Every point of the map: those with votes, and those that may take their neighbours'.
        ids, xyz = np.asarray(geometry.point_ids), np.asarray(geometry.point_xyz)
        at = np.searchsorted(ids, fused.point_ids)
        log_odds = np.full(len(ids), options.prior_log_odds)
        log_odds[at] = fused.log_odds
        votes_changed, votes_total = np.zeros(len(ids), np.int64), np.zeros(len(ids), np.int64)
        votes_changed[at], votes_total[at] = fused.votes_changed, fused.votes_total
        judged = states_of(log_odds, options.min_confidence) != 2
        source = np.full(len(ids), "", dtype=object)
        source[at] = "pairs"
        near, near_log_odds = from_neighbours(xyz, log_odds, judged, options.prior_log_odds,
                                              options.neighbour_radius_m, options.min_neighbours)
        log_odds[near] = near_log_odds
        source[near] = "neighbours"
        # The SIFT view's own points judged the model's as neighbours; only the model's are reported.
        first_view_id = view_point_ids_from(store)
        rows_at = np.nonzero((source != "") & (ids < first_view_id if first_view_id is not None else True))[0]
        state = states_of(log_odds[rows_at], options.min_confidence)
        confidence = confidence_of(log_odds[rows_at])
        from colmap_cd.stages.aggregate import marked_points  # here: changes and export need not load detect
        marked = marked_points(store)
        rows = [(int(ids[k]), int(s == 0), marked.get(int(ids[k]), source[k]), int(votes_changed[k]),
                 int(votes_total[k]), STATES[s], float(log_odds[k]), float(cf))
                for k, s, cf in zip(rows_at, state, confidence)]
        evidence = [(int(p), batches[b], float(lo), int(c), int(u)) for p, b, lo, c, u in
                    zip(fused_all.batch_point, fused_all.batch_index, fused_all.batch_log_odds,
                        fused_all.batch_changed, fused_all.batch_unchanged)
                    if first_view_id is None or p < first_view_id]
        with store.transaction():
            write_point_states(store, rows, evidence)
        significant = sum(s[3] for s in significant_images(ws, model_dir, ids[rows_at][state == 0],
                                                           view_points_from=first_view_id).values())
        ctx.counts.update(votes=int(has.sum()), votes_of_probes=int((has & votes["probe"]).sum()),
                          votes_dropped=int((has & dropped).sum()), batches=len(batches),
                          dropped_batches=list(options.drop_batches),
                          points_with_votes=int(np.isin(fused.point_ids, ids[rows_at]).sum()),
                          points_from_neighbours=int(np.isin(near, rows_at).sum()),
                          points_changed=int((state == 0).sum()), points_unchanged=int((state == 1).sum()),
                          points_unknown=int((state == 2).sum()), significant_images=significant,
                          points_changed_direct=sum(r[1] and r[2] == "direct" for r in rows),
                          points_changed_indirect=sum(r[1] and r[2] == "indirect" for r in rows))

    return run_stage(ws, "evidence", options, body, identity=lambda store: {"inputs": inputs_digest(store)},
                     skip_unchanged=True)


def summarise_changes(ws: Workspace, significant_fraction: float = SIGNIFICANT_FRACTION, model=None,
                      states: tuple[str, ...] = ("changed",)) -> dict:
    """What evidence found: the 3D points in ``states`` with their confidence, and per map image
    the share of its 3D-backed features on changed points (``significant`` at or above the
    fraction). ``model``: the workspace's pycolmap model when the caller holds it already."""
    from colmap_cd.colmap.workspace import open_workspace
    store, read = open_workspace(ws, readonly=True, full_model=model is None)
    model = read if model is None else model
    try:
        require_stage(store, "changes", "evidence")
        stale = store.last_finished_run_options("evidence", {}).get("inputs") != inputs_digest(store)
        rows = point_changes(store)
        model_dir, view_points_from = stage_model_dir(ws, store), view_point_ids_from(store)
    finally:
        store.close()
    changed = (r.point3D_id for r in rows if r.state == "changed")
    shares = significant_images(ws, model_dir, changed, significant_fraction, view_points_from)
    images = [{"image_id": image_id, "name": model.images[image_id].name, "features_3d": backed, "changed": on_changed,
               "fraction": fraction, "significant": significant}
              for image_id, (backed, on_changed, fraction, significant) in sorted(shares.items())]
    points = []
    for r in rows:
        if r.state in states:
            x, y, z = model.points3D[r.point3D_id].xyz
            points.append({"point3D_id": r.point3D_id, "x": float(x), "y": float(y), "z": float(z), "state": r.state,
                           "confidence": r.confidence, "log_odds": r.log_odds, "source": r.source,
                           "votes_changed": r.votes_changed, "votes_total": r.votes_total})
    by_state = {s: sum(r.state == s for r in rows) for s in STATES}
    return {"stale": stale, "significant_fraction": significant_fraction, "images": images, "points": points,
            "summary": {"map_images": len(images), "significant_images": sum(i["significant"] for i in images),
                        "points3D": model.num_points3D(), "points_with_votes": len(rows),
                        "points_changed": by_state["changed"], "points_unchanged": by_state["unchanged"],
                        "points_unknown": by_state["unknown"],
                        "points_changed_direct": sum(r.state == "changed" and r.source == "direct" for r in rows),
                        "points_changed_indirect": sum(r.state == "changed" and r.source == "indirect" for r in rows)}}


def write_states_ply(path: Path, points: list[dict]) -> None:
    """The points of ``summarise_changes`` as a binary PLY: xyz, their state's colour
    (STATE_RGB), ``confidence`` (P(changed)), ``state`` (its index in STATES) and ``point3D_id``."""
    from colmap_cd.formats import write_ply_points
    write_ply_points(path, [(p["x"], p["y"], p["z"]) for p in points], [STATE_RGB[p["state"]] for p in points],
                     {"confidence": np.array([p["confidence"] for p in points], np.float32),
                      "state": np.array([STATES.index(p["state"]) for p in points], np.int32),
                      "point3D_id": np.array([p["point3D_id"] for p in points], np.int64)})


def with_extra_ties(votes: dict[str, np.ndarray], points: np.ndarray, image_ids: np.ndarray, rows: np.ndarray,
                    point_ids: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``votes`` (judged_votes) and their ``points`` (V,) with a copy of every vote on a map
    keypoint for each extra 3D point that keypoint is tied to (sift_view.extra_ties: (E,) image
    ids, keypoint rows, point ids); the copies after the originals."""
    if not len(image_ids):
        return votes, points
    stride = int(max(rows.max(), votes["point2D_idx"].max(initial=0))) + 1
    extra_key = image_ids * stride + rows
    order = np.argsort(extra_key, kind="stable")
    extra_key, extra_points = extra_key[order], point_ids[order]
    key = votes["map_image_id"] * stride + votes["point2D_idx"]
    lo, hi = np.searchsorted(extra_key, key, "left"), np.searchsorted(extra_key, key, "right")
    copies = np.repeat(np.arange(len(key)), hi - lo)
    offsets = np.arange(len(copies)) - np.repeat(np.cumsum(hi - lo) - (hi - lo), hi - lo)
    added = extra_points[np.repeat(lo, hi - lo) + offsets]
    return ({name: np.concatenate([column, column[copies]]) for name, column in votes.items()},
            np.concatenate([points, added]))


def with_mask_votes(votes: dict[str, np.ndarray], points: np.ndarray, store: Store,
                    untied) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``votes`` and their ``points`` (V,) with a vote of each aligned or probed pair for each of
    its map image's ``untied`` observations (sift_view.untied_observations) its map-side mask
    covers: changed, inside the mask, no keypoint (point2D_idx -1), a probe's vote when the pair
    was probed; after the others. The mask is the pair's decision over the observation's segment,
    which is what a vote inside it counts for; outside it, with no test of its own, the
    observation gets no vote."""
    batch_index = {b: i for i, b in enumerate(store.batches())}
    pair_ids, image_ids, batches, probed, added = [], [], [], [], []
    for image_id, xy, point_ids in untied:
        for pair_id, batch, is_probe, mask in map_masks_of(store, image_id):
            h, w = mask.shape
            cols = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, w - 1)
            rows = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, h - 1)
            covered = point_ids[mask[rows, cols] > 0]
            pair_ids.append(np.full(len(covered), pair_id, np.int64))
            image_ids.append(np.full(len(covered), image_id, np.int64))
            batches.append(np.full(len(covered), batch_index[batch], np.int64))
            probed.append(np.full(len(covered), is_probe))
            added.append(covered)
    if not added:
        return votes, points
    n = sum(map(len, added))
    extra = {"pair_id": np.concatenate(pair_ids), "map_image_id": np.concatenate(image_ids),
             "point2D_idx": np.full(n, -1, np.int64), "changed": np.ones(n, bool), "in_mask": np.ones(n, bool),
             "probe": np.concatenate(probed), "batch": np.concatenate(batches)}
    return ({name: np.concatenate([column, extra[name]]) for name, column in votes.items()},
            np.concatenate([points, *added]))


def judged_votes(store: Store) -> dict[str, np.ndarray]:
    """Every changed or unchanged vote, as arrays of one length V: pair_id, map_image_id,
    point2D_idx, changed (bool), in_mask (bool), probe (bool: of a rejected pair) and batch
    (the query's batch's index in ``batches()``), ordered by map image."""
    batch_index = {b: i for i, b in enumerate(store.batches())}
    rows = store.conn.execute(
        "SELECT v.pair_id, p.map_image_id, v.point2D_idx, v.state = 'changed', coalesce(v.in_mask, 0),"
        " p.status = 'rejected', q.batch"
        " FROM cd_feature_votes v JOIN cd_pairs p USING (pair_id)"
        " JOIN cd_queries q ON q.image_id = p.query_image_id"
        " WHERE v.state != 'ignored' ORDER BY p.map_image_id, v.pair_id, v.point2D_idx").fetchall()
    columns = list(zip(*rows)) if rows else [()] * 7
    return {"pair_id": np.asarray(columns[0], np.int64), "map_image_id": np.asarray(columns[1], np.int64),
            "point2D_idx": np.asarray(columns[2], np.int64), "changed": np.asarray(columns[3], bool),
            "in_mask": np.asarray(columns[4], bool), "probe": np.asarray(columns[5], bool),
            "batch": np.asarray([batch_index[b] for b in columns[6]], np.int64)}


def evidence_inputs_summary(store: Store) -> list[tuple]:
    """Rows that change whenever evidence's inputs do: the judged votes per pair, the map-side
    masks, the batches, the observation marks per image and source, and the count of
    invalidations."""
    rows = store.conn.execute(
        "SELECT 'votes', pair_id, count(*), sum(state = 'changed'), sum(coalesce(in_mask, -1)), sum(point2D_idx)"
        " FROM cd_feature_votes WHERE state != 'ignored' GROUP BY pair_id ORDER BY pair_id").fetchall()
    # A map without SIFT of its own also reads the map-side masks, the probes' too (with_mask_votes).
    rows += store.conn.execute("SELECT 'masks', pair_id, changed_fraction, length(mask) FROM cd_pair_masks"
                               " WHERE side = 'map' ORDER BY pair_id").fetchall()
    rows += store.conn.execute("SELECT 'probe masks', pair_id, length(mask) FROM cd_probes"
                               " WHERE mask IS NOT NULL ORDER BY pair_id").fetchall()
    rows += store.conn.execute("SELECT 'batch', batch, count(*), min(image_id) FROM cd_queries GROUP BY batch"
                               " ORDER BY batch").fetchall()
    rows += store.conn.execute("SELECT 'marks', image_id, source, count(*) FROM cd_observation_changes"
                               " GROUP BY image_id, source ORDER BY image_id, source").fetchall()
    rows += store.conn.execute("SELECT key, value FROM cd_meta WHERE key IN ('invalidations', 'sift_view')"
                               " ORDER BY key").fetchall()
    return rows


def write_point_states(store: Store, states, evidence) -> None:
    """Replace the point states with ``states`` (PointChange rows) and the per-batch
    contributions with ``evidence`` (point3D_id, batch, log_odds, votes_changed, votes_unchanged)."""
    store.clear_result_sets(("point_changes", "point_evidence"))
    store.conn.executemany(
        "INSERT INTO cd_point_changes (point3D_id, changed, source, votes_changed, votes_total, state, log_odds,"
        " confidence) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", states)
    store.conn.executemany("INSERT INTO cd_point_evidence (point3D_id, batch, log_odds, votes_changed, "
                           "votes_unchanged) VALUES (?, ?, ?, ?, ?)", evidence)


def point_changes(store: Store, changed_only: bool = False) -> list[PointChange]:
    """Every point with evidence (or only those changed), by point id."""
    where = " WHERE changed = 1" if changed_only else ""
    return [PointChange(*r) for r in store.conn.execute(
        "SELECT point3D_id, changed, source, votes_changed, votes_total, coalesce(state, CASE changed WHEN 1 THEN"
        " 'changed' ELSE 'unknown' END), log_odds, confidence FROM cd_point_changes" + where +
        " ORDER BY point3D_id")]


def point_evidence(store: Store) -> list[tuple]:
    """(point3D_id, batch, log_odds, votes_changed, votes_unchanged) of every point and batch."""
    return store.conn.execute("SELECT point3D_id, batch, log_odds, votes_changed, votes_unchanged"
                              " FROM cd_point_evidence ORDER BY point3D_id, batch").fetchall()
