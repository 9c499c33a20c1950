"""QMPOST, indirect change detection (the ``propagate`` stage).

Most map images that show a change have no master mask: few queries paired with them. For
every map image without one, among the master images whose global descriptor similarity is at
least ``min_similarity`` (rho) and whose optical axis is within ``max_angle_rad``, the most
similar is taken, and its verdicts carry over to this image's 3D points by 3D proximity:

- ``rule="nearest"`` (default): the master judged every 3D point it observes inside its
  support (changed where its master mask is, unchanged elsewhere); each point of this image
  takes the verdict of the nearest judged point, when that is within ``radius_m``;
- ``rule="radius"`` (the paper, literally): each point of this image within ``radius_m`` of a
  changed point of the master is changed.

The paper's rule marks a 1 m halo of unchanged structure around every change (on the sample
street, a shop sign's changed points turned most of the facade around it changed); the nearest
verdict stops at the change's boundary and gives the same answer inside it. Marked
observations get source ``indirect`` and the distance as evidence; a k-d tree per master
answers the queries.

These marks, and the master masks' direct ones, are the paper's observation-level path
(``export --include direct|all``); 3D point states come from every pair's votes (evidence.py),
which name a point's source ``direct`` or ``indirect`` when these marked one of its observations.
Without master masks (no map image has ``--min-pairs`` detected pairs yet) there is nothing to
propagate: the stage says so and marks nothing.

The stage reads the whole map at once and is cheap, so it redoes everything whenever what it
reads changed (master masks, direct marks, descriptors or options) and is skipped otherwise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.change_masks import at_keypoints
from colmap_cd.kernel.poses import map_centres_and_axes
from colmap_cd.options import StageOptions, option
from colmap_cd.stages.aggregate import (
    master_mask_pair_counts,
    master_masks,
    observation_changes,
    replace_indirect_marks,
)
from colmap_cd.stages.describe import load_descriptors
from colmap_cd.stages.detect import detected_pair_counts
from colmap_cd.stages.stage import rows_digest, run_stage

log = logging.getLogger(__name__)


RULES = ("nearest", "radius")


@dataclass
class PropagateOptions(StageOptions):
    min_similarity: float = option(0.25, "global descriptor similarity (rho) a master image needs")
    # The paper's 0.4 rad.
    max_angle_deg: float = option(float(np.degrees(0.4)), "optical axis angle to the master at most",
                                  unit="degrees")
    radius_m: float = option(1.0, "search radius around the master's judged points", unit="m")
    indirect: bool = option(True, "mark images without a master mask from the most similar master (off: only "
                            "the master masks' own marks)")
    rule: str = option("nearest", "nearest: a point takes the verdict of the master's nearest judged point; radius: "
                       "changed when any changed point of the master is within the radius (the paper)", choices=RULES)

    @property
    def max_angle_rad(self) -> float:
        return float(np.radians(self.max_angle_deg))

    def check(self):
        self.require("rule", self.rule in RULES, f"must be one of {', '.join(RULES)}")
        self.require("min_similarity", -1 <= self.min_similarity <= 1, "must be in [-1, 1]")
        self.require("max_angle_deg", 0 <= self.max_angle_deg <= 180, "must be in [0, 180]")
        self.require("radius_m", self.radius_m > 0, "must be positive")


@dataclass
class ImageObservations:
    """The 3D-backed keypoints of one map image."""

    point2D_idx: np.ndarray  # (K,) int64
    point3D_ids: np.ndarray  # (K,) int64
    xyz: np.ndarray  # (K, 3) float64 world positions of those points


def choose_masters(descriptors: np.ndarray, axes: np.ndarray, master_descriptors: np.ndarray,
                   master_axes: np.ndarray, min_similarity: float, max_angle_rad: float,
                   chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """For each of N images, the most similar of M master images among those with similarity
    >= min_similarity and optical axes within max_angle_rad.

    descriptors (N, d) and master_descriptors (M, d) are unit vectors; axes (N, 3) and
    master_axes (M, 3) unit viewing directions, world frame. Returns (N,) master index (-1:
    none qualifies) and (N,) its similarity (nan for none).
    """
    n = len(descriptors)
    best = np.full(n, -1, np.int64)
    similarity = np.full(n, np.nan)
    if n == 0 or len(master_descriptors) == 0:
        return best, similarity
    min_cos = np.cos(max_angle_rad)
    for s in range(0, n, chunk):
        sim = descriptors[s:s + chunk] @ master_descriptors.T  # (c, M)
        ok = (sim >= min_similarity) & (axes[s:s + chunk] @ master_axes.T >= min_cos)
        sim = np.where(ok, sim, -np.inf)
        idx = sim.argmax(axis=1)
        found = ok.any(axis=1)
        best[s:s + chunk] = np.where(found, idx, -1)
        similarity[s:s + chunk] = np.where(found, sim[np.arange(len(idx)), idx], np.nan)
    return best, similarity


@dataclass
class MasterVerdicts:
    """The 3D points one master image judged: world positions (J, 3) and (J,) bool changed."""

    xyz: np.ndarray
    changed: np.ndarray

    def evidence(self, rule: str) -> tuple[np.ndarray, np.ndarray]:
        """The points the rule looks up and their verdicts (radius: the changed ones only)."""
        if rule == "radius":
            return self.xyz[self.changed], self.changed[self.changed]
        return self.xyz, self.changed


def indirect_marks(observations: list[ImageObservations], chosen: np.ndarray, masters: list[MasterVerdicts],
                   radius_m: float, rule: str = "nearest") -> list[tuple[np.ndarray, np.ndarray]]:
    """For each image, (indices into its observations (K',), distance (K',)) of the
    observations the rule marks changed: the nearest of its chosen master's looked-up points
    is within radius_m and changed.

    chosen (N,): master index per image (-1: none). One k-d tree per master, built when first
    needed.
    """
    from scipy.spatial import cKDTree
    trees: dict[int, tuple[cKDTree, np.ndarray] | None] = {}
    out = []
    empty = (np.zeros(0, np.int64), np.zeros(0))
    for obs, m in zip(observations, chosen):
        if m >= 0 and m not in trees:
            xyz, changed = masters[m].evidence(rule)
            trees[m] = (cKDTree(xyz), changed) if len(xyz) else None
        if m < 0 or trees[m] is None or len(obs.xyz) == 0:
            out.append(empty)
            continue
        tree, changed = trees[m]
        distance, nearest = tree.query(obs.xyz, k=1, distance_upper_bound=radius_m)
        found = np.isfinite(distance)
        hit = np.nonzero(found)[0]
        hit = hit[changed[nearest[hit]]]
        out.append((hit, distance[hit]))
    return out


def brute_force_indirect(descriptors, axes, master_descriptors, master_axes, observations,
                         masters: list[MasterVerdicts],
                         options: PropagateOptions) -> list[tuple[np.ndarray, np.ndarray]]:
    """The same result as choose_masters + indirect_marks by plain loops and full distance
    matrices: the reference the benchmark compares with."""
    min_cos = np.cos(options.max_angle_rad)
    out = []
    for d, a, obs in zip(descriptors, axes, observations):
        best, best_sim = -1, -np.inf
        for m in range(len(master_descriptors)):
            sim = float(d @ master_descriptors[m])
            if sim >= options.min_similarity and float(a @ master_axes[m]) >= min_cos and sim > best_sim:
                best, best_sim = m, sim
        xyz, changed = masters[best].evidence(options.rule) if best >= 0 else (np.zeros((0, 3)), None)
        if len(xyz) == 0 or len(obs.xyz) == 0:
            out.append((np.zeros(0, np.int64), np.zeros(0)))
            continue
        dist = np.sqrt(((obs.xyz[:, None, :] - xyz[None]) ** 2).sum(-1))
        nearest = dist.argmin(axis=1)
        best_dist = dist[np.arange(len(dist)), nearest]
        hit = np.nonzero((best_dist <= options.radius_m) & changed[nearest])[0]
        out.append((hit, best_dist[hit]))
    return out


def _observations(model, image_id: int) -> ImageObservations:
    image = model.images[image_id]
    idx = np.asarray(image.get_observation_point2D_idxs(), np.int64)
    ids = np.array([image.points2D[i].point3D_id for i in idx], np.int64)
    xyz = np.array([model.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
    return ImageObservations(idx, ids, xyz)


def master_verdicts(model, master_row: dict) -> MasterVerdicts:
    """What a master image judged (store.master_masks row): its 3D-backed keypoints inside
    the support, changed where the binary master mask is."""
    obs = _observations(model, master_row["map_image_id"])
    keypoints = np.array([model.images[master_row["map_image_id"]].points2D[i].xy for i in obs.point2D_idx],
                         np.float64).reshape(-1, 2)
    judged = at_keypoints(master_row["support"], keypoints) > 0
    return MasterVerdicts(obs.xyz[judged], at_keypoints(master_row["binary"], keypoints[judged]) > 0)


def inputs_digest(store: Store) -> str:
    """What propagate reads besides the model: master masks, direct marks and descriptors."""
    return rows_digest(propagate_inputs_summary(store))


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    if not c["master_images"]:
        yield "no master masks: nothing propagated"
        return
    yield (f"{c['observations_indirect']} observations marked indirectly in {c.get('images_marked_indirect', 0)} map "
           f"images from {c['master_images']} master images ({c['observations_direct']} direct)")


def main(ws: Workspace, options: PropagateOptions) -> dict:
    """Mark indirect changes; skipped when nothing it reads changed."""
    def body(ctx):
        store, model = ctx.store, ctx.model
        masters = master_mask_pair_counts(store)
        ctx.counts.update(master_images=len(masters), observations_indirect=0)
        if not masters:
            detected = detected_pair_counts(store)
            needed = (store.results_options("aggregate") or {}).get("min_pairs")
            log.warning("aggregate formed no master mask: no map image has %s detected pairs (the most any has is %d), "
                        "so nothing is propagated; 3D point states come from every pair's votes ('colmap-cd "
                        "evidence'). For master masks, add batches or run 'colmap-cd aggregate WS --min-pairs N' with "
                        "a lower N", needed or "the --min-pairs", max(detected.values(), default=0))
            with store.transaction():
                replace_indirect_marks(store, [])
            return
        map_ids = sorted(model.reg_image_ids())
        marks = []  # (image_id, point2D_idx, point3D_id, distance, master_image_id)
        if options.indirect:
            spec, descriptors = load_descriptors(store, by="propagate")
            missing = [i for i in map_ids if i not in descriptors]
            if missing:
                raise InputError(f"{len(missing)} map images have no {spec} descriptor "
                                 f"(first: image {missing[0]}); run 'colmap-cd describe'", path=ws.database)
            _, axes = map_centres_and_axes(ctx.headers, map_ids)
            axis_of = dict(zip(map_ids, axes))
            master_ids = sorted(masters)
            others = [i for i in map_ids if i not in masters]
            verdicts = [master_verdicts(model, row) for row in master_masks(store)]
            chosen, _ = choose_masters(np.stack([descriptors[i] for i in others]).reshape(len(others), -1),
                                       np.stack([axis_of[i] for i in others]).reshape(-1, 3),
                                       np.stack([descriptors[m] for m in master_ids]),
                                       np.stack([axis_of[m] for m in master_ids]),
                                       options.min_similarity, options.max_angle_rad)
            observations = [_observations(model, i) for i in others]
            for image_id, obs, m, (hit, dist) in zip(others, observations, chosen,
                                                     indirect_marks(observations, chosen, verdicts,
                                                                    options.radius_m, options.rule)):
                marks.extend((image_id, int(obs.point2D_idx[j]), int(obs.point3D_ids[j]), float(d), master_ids[m])
                             for j, d in zip(hit, dist))
            ctx.counts.update(images_with_master=int((chosen >= 0).sum()), images_without_master=len(others),
                              descriptor_backend=spec)
        with store.transaction():
            replace_indirect_marks(store, marks)
        ctx.counts.update(observations_direct=len(observation_changes(store, "direct")),
                          observations_indirect=len(marks),
                          images_marked_indirect=len({m[0] for m in marks}))

    return run_stage(ws, "propagate", options, body, identity=lambda store: {"inputs": inputs_digest(store)},
                     skip_unchanged=True)


def propagate_inputs_summary(store: Store) -> list[tuple]:
    """Rows that change whenever propagate's inputs do: master masks with their pair
    counts, direct marks per image, descriptors per backend, and the count of
    invalidations (results cleared and made again with the same counts are new inputs)."""
    rows = store.conn.execute("SELECT 'master', map_image_id, num_pairs FROM cd_master_masks"
                              " ORDER BY map_image_id").fetchall()
    rows += store.conn.execute("SELECT 'direct', image_id, count(*), sum(point3D_id) FROM cd_observation_changes"
                               " WHERE source = 'direct' GROUP BY image_id ORDER BY image_id").fetchall()
    rows += store.conn.execute("SELECT 'descriptors', backend, count(*) FROM cd_global_descriptors"
                               " GROUP BY backend ORDER BY backend").fetchall()
    rows += store.conn.execute("SELECT key, value FROM cd_meta WHERE key = 'invalidations'").fetchall()
    return rows
