"""QMPOST on sample streets: master masks, changed 3D points, ablations, timings, and the
calibration of rho for VLAD.

    python benchmarks/propagate_sample.py [--seeds 0 1 2] [--work DIR] [--workers N] [--ablations]

For each seed, builds the small street (`colmap-cd synth --seed S`), ingests its queries and
runs pairs, align and detect with label-map semantics (kept in --work, so a second run starts
from there), then on fresh copies runs aggregate, describe and propagate with the defaults and
with one option changed at a time. Prints master-mask F1 (full image and common area, pooled),
changed-point precision / recall / F1 (direct, indirect, all) and the time of each command.
Seed 0 is the one the defaults were chosen on; the others are held out.
"""

import json
import shutil
import sys
import time
from pathlib import Path

import harness
import numpy as np
import pycolmap

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import aggregate, align, describe, detect, evidence, pairs, propagate
from colmap_cd.stages.aggregate import master_masks
from colmap_cd.stages.describe import global_descriptor_backends, global_descriptors
from colmap_cd.stages.stage import invalidate
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points

# (label, detect, aggregate, describe, propagate options changed from the defaults)
DEFAULTS = ("defaults (min-pairs 20, rho 0.25, radius 1 m, nearest verdict)", {}, {}, {}, {})
PAPER_MATCH = ("detect with the paper's nearest detected keypoint test (--match detected)",
               dict(match="detected"), {}, {}, {})
ABLATIONS = [
    DEFAULTS,
    PAPER_MATCH,
    ("without indirect change", {}, {}, {}, dict(indirect=False)),
    ("rho 0.15", {}, {}, {}, dict(min_similarity=0.15)),
    ("rho 0.35", {}, {}, {}, dict(min_similarity=0.35)),
    ("radius 0.5 m", {}, {}, {}, dict(radius_m=0.5)),
    ("radius 2.0 m", {}, {}, {}, dict(radius_m=2.0)),
    ("the paper's radius rule (any changed point within 1 m)", {}, {}, {}, dict(rule="radius")),
    ("min-pairs 10", {}, dict(min_pairs=10), {}, {}),
    ("min-pairs 5", {}, dict(min_pairs=5), {}, {}),
    ("VLAD without whitening", {}, {}, dict(whitening_power=0.0), {}),
]


def detected_workspace(seed: int, work: Path, num_workers: int) -> tuple[Path, Workspace, dict]:
    street = harness.sample_street(work / f"street_{seed}", seed=seed)
    ws = Workspace.at(work / f"detected_{seed}")
    times = {}
    # The cache is kept while detect's defaults are the ones it was made with.
    made_with = json.dumps(detect.DetectOptions().result_options(), sort_keys=True)
    done = ws.root / "done"
    if not done.is_file() or done.read_text() != made_with:
        if ws.root.exists():
            shutil.rmtree(ws.root)
        ws = harness.ingested_workspace(street, ws.root)
        pairs.main(ws, pairs.PairOptions(progress=False))
        align.main(ws, align.AlignOptions(num_workers=num_workers, progress=False))
        t0 = time.perf_counter()
        detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}",
                                             num_workers=num_workers, progress=False))
        times["detect"] = time.perf_counter() - t0
        done.write_text(made_with)
    return street, ws, times


def run_qmpost(ws: Workspace, num_workers: int, agg: dict, desc: dict, prop: dict) -> dict:
    times = {}
    t0 = time.perf_counter()
    aggregate.main(ws, aggregate.AggregateOptions(num_workers=num_workers, progress=False, **agg))
    times["aggregate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    describe.main(ws, describe.DescribeOptions(num_workers=num_workers, progress=False, **desc))
    times["describe"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    counts = propagate.main(ws, propagate.PropagateOptions(progress=False, **prop))
    times["propagate"] = time.perf_counter() - t0
    evidence.main(ws, evidence.EvidenceOptions(progress=False))  # the point states scored
    return {"times": times, "counts": counts}


def rho_calibration(ws: Workspace) -> list[tuple]:
    """Share of facing map-image pairs (optical axes within 0.4 rad) at or above each rho:
    co-visible ones (sharing > 10 % of their 3D points) and unrelated ones (sharing none)."""
    from colmap_cd.colmap.map_geometry import headers_of
    from colmap_cd.kernel.poses import map_centres_and_axes
    model = pycolmap.Reconstruction(ws.sparse)
    ids = sorted(model.reg_image_ids())
    with Store(ws.database) as s:
        (spec,) = global_descriptor_backends(s)
        d = global_descriptors(s, spec)
    X = np.stack([d[i] for i in ids])
    points = [{p.point3D_id for p in model.images[i].points2D if p.has_point3D()} for i in ids]
    shared = np.array([[len(a & b) / max(1, min(len(a), len(b))) for b in points] for a in points])
    _, axes = map_centres_and_axes(headers_of(model), ids)
    iu = np.triu_indices(len(ids), 1)
    facing = (axes @ axes.T)[iu] >= np.cos(0.4)
    sim = (X @ X.T)[iu]
    covisible, unrelated = sim[facing & (shared[iu] > 0.1)], sim[facing & (shared[iu] == 0)]
    return [(rho, float((covisible >= rho).mean()), float((unrelated >= rho).mean()))
            for rho in (0.05, 0.15, 0.25, 0.35, 0.5)]


def main() -> int:
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--ablations", action="store_true", help="every ablation on every seed (default: seed 0 only)")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> None:
    table = results.table("configurations", [
        ("seed", "seed", "{}"), ("configuration", "configuration", "{}"), ("masters", "master images", "{}"),
        ("master_F1_full", "master F1 full", "{:.3f}"), ("master_F1_common", "master F1 common", "{:.3f}"),
        ("points_P", "points P", "{:.3f}"), ("points_R", "points R", "{:.3f}"), ("points_F1", "points F1", "{:.3f}"),
        ("direct_PR", "direct P / R", "{:.3f} / {:.3f}"), ("indirect_PR", "indirect P / R", "{:.3f} / {:.3f}"),
        ("aggregate_s", "aggregate s", "{:.1f}"), ("describe_s", "describe s", "{:.1f}"),
        ("propagate_s", "propagate s", "{:.1f}")])
    calibrations = {}
    for seed in args.seeds:
        street, base, _ = detected_workspace(seed, work, args.workers)
        configs = ABLATIONS if (seed == args.seeds[0] or args.ablations) else [DEFAULTS, PAPER_MATCH]
        for name, det, agg, desc, prop in configs:
            ws = Workspace.at(work / f"qmpost_{seed}")
            if ws.root.exists():
                shutil.rmtree(ws.root)
            shutil.copytree(base.root, ws.root, ignore=shutil.ignore_patterns("done"))
            if det:
                with Store(ws.database) as s, s.transaction():
                    invalidate(s, "detect")
                detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}",
                                                     num_workers=args.workers, progress=False, **det))
            result = run_qmpost(ws, args.workers, agg, desc, prop)
            gt = street / "gt"
            full = evaluate_masks(ws, gt / "change_masks", masks="master", region="full").pooled
            common = evaluate_masks(ws, gt / "change_masks", masks="master", region="common").pooled
            pts = evaluate_points(ws, gt / "points3D_state.txt")
            t = result["times"]
            with Store(ws.database) as s:
                masters = len(master_masks(s))
            table.add(seed=seed, configuration=name, masters=masters, master_F1_full=full["F1"],
                      master_F1_common=common["F1"], points_P=pts["all"]["precision"], points_R=pts["all"]["recall"],
                      points_F1=pts["all"]["F1"], direct_PR=(pts["direct"]["precision"], pts["direct"]["recall"]),
                      indirect_PR=(pts["indirect"]["precision"], pts["indirect"]["recall"]),
                      aggregate_s=t["aggregate"], describe_s=t["describe"], propagate_s=t["propagate"])
            if not (det or agg or desc or prop):
                calibrations[seed] = rho_calibration(ws)
    rho = results.table("rho", [("seed", "seed", "{}"), ("rho", "rho", "{:.2f}"),
                                ("covisible", "co-visible pairs", "{:.2f}"),
                                ("unrelated", "unrelated pairs", "{:.3f}")],
                        title="rho calibration for vlad: share of facing map-image pairs (axes within 0.4 rad) with "
                              "similarity >= rho")
    for seed, rows in calibrations.items():
        for value, cov, unrel in rows:
            rho.add(seed=seed, rho=value, covisible=cov, unrelated=unrel)


if __name__ == "__main__":
    sys.exit(main())
