"""QMPOST on sample streets: master masks, changed 3D points, ablations, timings, and the
calibration of rho for VLAD.

    python benchmarks/propagate_sample.py [--seeds 0 1 2] [--work DIR] [--num-workers N]

For each seed, builds the small street (`colmap-cd synth --seed S`), ingests its queries and
runs pairs, align and detect with label-map semantics (kept in --work, so a second run starts
from there), then on fresh copies runs aggregate, describe and propagate with the defaults and
with one option changed at a time. Prints master-mask F1 (full image and common area, pooled),
changed-point precision / recall / F1 (direct, indirect, all) and the time of each command.
Seed 0 is the one the defaults were chosen on; the others are held out.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
from sample_workspace import ingested_workspace

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import aggregate, align, describe, detect, evidence, pairs, propagate
from colmap_cd.stages.aggregate import master_masks
from colmap_cd.stages.describe import global_descriptor_backends, global_descriptors
from colmap_cd.stages.stage import invalidate
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points
from colmap_cd.tools.synth.build import SynthOptions, build_dataset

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
    street = work / f"street_{seed}"
    ws = Workspace.at(work / f"detected_{seed}")
    times = {}
    if not (street / "summary.json").is_file():
        build_dataset(street, SynthOptions(seed=seed, size="small", progress=False, overwrite=True))
    # The cache is kept while detect's defaults are the ones it was made with.
    made_with = json.dumps(detect.DetectOptions().result_options(), sort_keys=True)
    done = ws.root / "done"
    if not done.is_file() or done.read_text() != made_with:
        if ws.root.exists():
            shutil.rmtree(ws.root)
        ws = ingested_workspace(street, ws.root)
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, help="keep the built streets and detected workspaces here")
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--ablations", action="store_true", help="run every ablation (default: seed 0 only)")
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    work = args.work or Path(tempfile.mkdtemp(prefix="colmap_cd_qmpost_"))
    work.mkdir(parents=True, exist_ok=True)
    header = ("| seed | configuration | master images | master F1 full | master F1 common | points P | points R | "
              "points F1 | direct P / R | indirect P / R | aggregate s | describe s | propagate s |")
    print(header + "\n|" + "---|" * (header.count("|") - 1))
    calibrations = {}
    for seed in args.seeds:
        street, base, _ = detected_workspace(seed, work, args.num_workers)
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
                                                     num_workers=args.num_workers, progress=False, **det))
            result = run_qmpost(ws, args.num_workers, agg, desc, prop)
            gt = street / "gt"
            full = evaluate_masks(ws, gt / "change_masks", masks="master", region="full").pooled
            common = evaluate_masks(ws, gt / "change_masks", masks="master", region="common").pooled
            pts = evaluate_points(ws, gt / "points3D_state.txt")
            t = result["times"]
            with Store(ws.database) as s:
                masters = len(master_masks(s))
            print(f"| {seed} | {name} | {masters} | {full['F1']:.3f} | {common['F1']:.3f} | "
                  f"{pts['all']['precision']:.3f} | {pts['all']['recall']:.3f} | {pts['all']['F1']:.3f} | "
                  f"{pts['direct']['precision']:.3f} / {pts['direct']['recall']:.3f} | "
                  f"{pts['indirect']['precision']:.3f} / {pts['indirect']['recall']:.3f} | "
                  f"{t['aggregate']:.1f} | {t['describe']:.1f} | {t['propagate']:.1f} |", flush=True)
            if not (det or agg or desc or prop):
                calibrations[seed] = rho_calibration(ws)
    print("\nrho calibration for vlad: share of facing map-image pairs (axes within 0.4 rad) with similarity >= rho")
    print("| seed | rho | co-visible pairs | unrelated pairs |\n|---|---|---|---|")
    for seed, rows in calibrations.items():
        for rho, cov, unrel in rows:
            print(f"| {seed} | {rho:.2f} | {cov:.2f} | {unrel:.3f} |")
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
