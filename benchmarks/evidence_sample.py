"""Changed 3D points from every pair's evidence (issue 22) on the sample streets, against the
paper's path through master masks.

    python benchmarks/evidence_sample.py [--seeds 0 1 2] [--presets default hard]
        [--rebuilt facade modern] [--semantics labels geometry none] [--work DIR] [--workers N]

For each preset, rebuilt facade (``synth --rebuilt``) and seed, builds the small street (kept
in --work with its workspace, so a second run only scores), runs ``colmap-cd run`` on its query
batch with the defaults and, for each ``--semantics`` (``labels``: the street's label maps, as
the demo does; ``geometry``; ``none``: what users without label maps have), prints one row: pairs
aligned and rejected, pair-mask F1 (map side) and master-mask F1 (full image), the changed 3D
points' precision / recall of the fused states (``evidence``) and of the paper's path (a point
changed when half its track is marked by a master mask or by propagation), and the recall of
the rebuilt facade's changed points by each. Seed 0 of the default preset, rebuilt ``facade``,
is the one the defaults were chosen on; every other row is held out.

Exits 1 when the stored log-odds of a row differ from a brute-force fusion of the same votes
(loops, and distances to every judged point for the points that take their neighbours').
``--reuse`` takes the workspaces a previous run left in --work and runs only the evidence stage
again (for its options; the run column is then that stage's time).
"""

import json
import shutil
import sys
import time
from pathlib import Path

import harness
import numpy as np

from colmap_cd.colmap.map_geometry import MapGeometry, map_geometry
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import evidence
from colmap_cd.stages.aggregate import master_mask_pair_counts, observation_changes
from colmap_cd.stages.evidence import (
    EvidenceOptions,
    brute_force_fuse,
    judged_votes,
    point_changes,
    vote_kinds,
    vote_points,
)
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points, read_point_states
from colmap_cd.tools.run import BatchOptions, run_batch


def street_and_workspace(work: Path, preset: str, rebuilt: str, seed: int, semantics: str, workers: int,
                         reuse: bool = False) -> tuple[Path, Workspace, float]:
    street = harness.sample_street(work / f"{preset}_{rebuilt}_{seed}", seed=seed, preset=preset, rebuilt=rebuilt,
                                   num_workers=workers)
    ws = Workspace.at(work / (f"{preset}_{rebuilt}_{seed}_ws" if semantics == "labels"
                              else f"{preset}_{rebuilt}_{seed}_{semantics}_ws"))
    if reuse and _ran(ws):  # only the evidence stage again, with this checkout's defaults
        started = time.perf_counter()
        evidence.main(ws, evidence.EvidenceOptions(progress=False))
        return street, ws, time.perf_counter() - started
    if ws.root.exists():
        shutil.rmtree(ws.root)
    shutil.copytree(street / "map", ws.root)
    q, gt = street / "queries", street / "gt"
    started = time.perf_counter()
    backend = f"labels:{gt / 'semantics'}" if semantics == "labels" else semantics
    run_batch(ws, BatchOptions(images=q / "images", poses=q / "poses.txt", intrinsics=q / "intrinsics.txt",
                               batch="sample", semantics=backend, num_workers=workers, progress=False))
    return street, ws, time.perf_counter() - started


def _ran(ws: Workspace) -> bool:
    """The workspace's batch ran through every stage of ``run``."""
    if not (ws.root / "database.db").is_file():
        return False
    with Store(ws.database, readonly=True) as s:
        return s.results_options("evidence") is not None


def paper_path(ws: Workspace, geometry: MapGeometry) -> set[int]:
    """Points with at least half their track marked by master masks or propagation (the rule
    propagate used before issue 22)."""
    ids = np.asarray(geometry.point3D_ids)
    track = np.bincount(ids[ids >= 0])
    with Store(ws.database, readonly=True) as s:
        marked = np.array([o.point3D_id for source in ("direct", "indirect") for o in observation_changes(s, source)],
                          np.int64)
    counts = np.bincount(marked, minlength=len(track)) if len(marked) else np.zeros(len(track))
    return {int(p) for p in np.nonzero((counts > 0) & (counts >= 0.5 * track[:len(counts)]))[0]}


def rebuilt_points(street: Path, geometry: MapGeometry, truth: dict) -> set[int]:
    """The truly changed points on the rebuilt facade (its stretch of street, on its side)."""
    changes = json.loads((street / "gt" / "changes.json").read_text())["changes"]
    out = set()
    for c in changes:
        if c["kind"] == "rebuilt":
            xyz = np.asarray(geometry.point_xyz)
            on = ((xyz[:, 0] >= c["x_from_m"]) & (xyz[:, 0] <= c["x_to_m"])
                  & (np.abs(xyz[:, 1] - 8.0 * c["side"]) < 0.5))
            out |= {int(p) for p in np.asarray(geometry.point_ids)[on] if truth.get(int(p)) == "changed"}
    return out


def fused_matches_brute_force(ws: Workspace, geometry: MapGeometry) -> bool:
    """The stored log-odds against loops: brute_force_fuse for the points with votes, then for
    each point without a state of its own the mean over the judged points within the radius,
    found by distances to all of them."""
    o = EvidenceOptions(progress=False)
    with Store(ws.database, readonly=True) as s:
        votes = judged_votes(s)
        stored = {r.point3D_id: r.log_odds for r in point_changes(s)}
    points = vote_points(geometry, votes["map_image_id"], votes["point2D_idx"])
    llr = o.vote_llrs()[vote_kinds(votes["changed"], votes["in_mask"], votes["probe"])]
    has = points >= 0
    fused = brute_force_fuse(points[has], votes["map_image_id"][has], votes["batch"][has], llr[has],
                             votes["changed"][has], o.prior_log_odds, o.image_cap, o.batch_cap, o.batch_switch)
    threshold = np.log(o.min_confidence / (1 - o.min_confidence))
    judged = {p: v for p, v in fused.items() if abs(v) >= threshold}
    expected = dict(fused)
    xyz = dict(zip(np.asarray(geometry.point_ids).tolist(), np.asarray(geometry.point_xyz)))
    judged_ids = list(judged)
    judged_xyz = np.array([xyz[p] for p in judged_ids]).reshape(-1, 3)
    judged_evidence = np.array([judged[p] - o.prior_log_odds for p in judged_ids])
    for p, x in xyz.items():
        if p in judged:
            continue
        near = np.linalg.norm(judged_xyz - x, axis=1) <= o.neighbour_radius_m
        if near.sum() >= o.min_neighbours:
            expected[p] = o.prior_log_odds + judged_evidence[near].mean()
    return stored.keys() == expected.keys() and all(abs(stored[p] - expected[p]) < 1e-6 for p in stored)


def scores(predicted: set, changed: set) -> tuple[float, float]:
    tp = len(predicted & changed)
    return (tp / len(predicted) if predicted else 1.0), tp / len(changed)


def main() -> int:
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--presets", nargs="+", default=["default", "hard"], help="(default: default hard)")
    parser.add_argument("--rebuilt", nargs="+", default=["facade", "modern"], help="(default: facade modern)")
    parser.add_argument("--semantics", nargs="+", default=["labels"], choices=["labels", "geometry", "none"],
                        help="label maps, geometry or none (default: labels)")
    parser.add_argument("--reuse", action="store_true", help="score the workspaces in --work as they are")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> int:
    table = results.table("streets", [
        ("preset", "preset", "{}"), ("rebuilt", "rebuilt", "{}"), ("semantics", "semantics", "{}"),
        ("seed", "seed", "{}"),
        ("aligned", "aligned / rejected", "{} / {}"), ("pair_F1", "pair F1", "{:.3f}"),
        ("master_F1", "master F1", "{:.3f}"), ("fused_PR", "fused P / R", "{:.3f} / {:.3f}"),
        ("paper_PR", "paper path P / R", "{:.3f} / {:.3f}"),
        ("rebuilt_R", "rebuilt facade R fused / paper", "{:.3f} / {:.3f} ({})"), ("run_s", "run s", "{:.0f}"),
        ("fusion", "fusion = brute force", "{}")])
    ok = True
    for preset in args.presets:
        for rebuilt in args.rebuilt:
            for semantics, seed in ((m, seed) for m in args.semantics for seed in args.seeds):
                street, ws, seconds = street_and_workspace(work, preset, rebuilt, seed, semantics, args.workers,
                                                           args.reuse)
                gt = street / "gt"
                truth = read_point_states(gt / "points3D_state.txt")
                scored = {p for p, s in truth.items() if s != "nuisance"}
                changed = {p for p, s in truth.items() if s == "changed"}
                geometry = MapGeometry(map_geometry(ws.root / "cd_cache", ws.sparse).folder)
                points = evaluate_points(ws, gt / "points3D_state.txt")["all"]
                paper = paper_path(ws, geometry) & scored
                paper_p, paper_r = scores(paper, changed)
                rebuilt_changed = rebuilt_points(street, geometry, truth)
                with Store(ws.database, readonly=True) as s:
                    status = [p.status for p in s.pairs()]
                    fused = {r.point3D_id for r in point_changes(s, changed_only=True)}
                    masters = bool(master_mask_pair_counts(s))
                pair_f1 = evaluate_masks(ws, gt / "change_masks").pooled["F1"]
                master_f1 = (evaluate_masks(ws, gt / "change_masks", masks="master", region="full").pooled["F1"]
                             if masters else float("nan"))
                same = fused_matches_brute_force(ws, geometry)
                ok &= same
                table.add(preset=preset, rebuilt=rebuilt, semantics=semantics, seed=seed,
                          aligned=(status.count("detected"), status.count("rejected")), pair_F1=pair_f1,
                          master_F1=master_f1, fused_PR=(points["precision"], points["recall"]),
                          paper_PR=(paper_p, paper_r),
                          rebuilt_R=(scores(fused, rebuilt_changed)[1], scores(paper, rebuilt_changed)[1],
                                     len(rebuilt_changed)),
                          run_s=seconds, fusion="yes" if same else "NO")
    return 0 if ok else 1  # a fusion that differs from the brute force fails the benchmark


if __name__ == "__main__":
    sys.exit(main())
