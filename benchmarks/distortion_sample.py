"""A map camera with distortion: alignment and change masks on the sample street rendered through
a SIMPLE_RADIAL map camera, against the same street with a pinhole map camera and against the
same distorted map with its distortion ignored, in one run.

    python benchmarks/distortion_sample.py [--seeds 0 1 2] [--k1 -0.12] [--work DIR] [--workers N]

For each seed, builds (or reuses, under --work) the small street twice, once with the pinhole
map camera and once with ``synth --map-k1 K1`` (queries are pinhole in both), ingests the
queries, runs pairs, align and detect (label-map semantics) and prints per configuration: the
aligned pairs, the median over pairs of the true transfer error of facade points (pixels), the
map-side pair-mask F1 over the common area and over the full image, the query-side F1 and the
seconds per pair of align + detect. "distortion ignored" is the distorted map whose database
camera is declared SIMPLE_PINHOLE (f, cx, cy), as a tool that ignores distortion sees it.
"""

import shutil
import sqlite3
import sys
import time
from pathlib import Path

import harness
import numpy as np
import pycolmap

from colmap_cd.db.store import Store
from colmap_cd.tools.evaluate import evaluate_masks
from colmap_cd.tools.synth.geometry import pair_transfer_errors


def declare_pinhole(database: Path) -> None:
    """Rewrite the map cameras of a database as SIMPLE_PINHOLE with their f, cx, cy."""
    conn = sqlite3.connect(database)
    with conn:
        for camera_id, params in conn.execute("SELECT camera_id, params FROM cameras").fetchall():
            f, cx, cy = np.frombuffer(params, np.float64)[:3]
            conn.execute("UPDATE cameras SET model = ?, params = ? WHERE camera_id = ?",
                         (int(pycolmap.CameraModelId.SIMPLE_PINHOLE.value), np.array([f, cx, cy]).tobytes(), camera_id))
    conn.close()


def measure(street_dir: Path, root: Path, num_workers: int, ignore_distortion: bool = False) -> dict:
    if root.exists():
        shutil.rmtree(root)
    if ignore_distortion:
        copy = root.parent / f"{root.name}_map"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(street_dir, copy, ignore=shutil.ignore_patterns("report"))
        declare_pinhole(copy / "map" / "database.db")
        street_dir = copy
    ws = harness.sample_workspace(root, street_dir, ("pairs",))
    t0 = time.perf_counter()
    harness.sample_workspace(root, street_dir, ("align", "detect"), base=ws, num_workers=num_workers)
    with Store(ws.database, readonly=True) as s:
        aligned = len(s.pairs("detected"))
    seconds = (time.perf_counter() - t0) / max(aligned, 1)
    errors = list(pair_transfer_errors(street_dir, ws).values())
    gt = street_dir / "gt" / "change_masks"
    return {"aligned": aligned, "error": float(np.median(errors)) if errors else float("nan"),
            "map_common": evaluate_masks(ws, gt, region="common").pooled["F1"],
            "map_full": evaluate_masks(ws, gt, region="full").pooled["F1"],
            "query_full": evaluate_masks(ws, gt, side="query", region="full").pooled["F1"],
            "seconds": seconds}


def main():
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--k1", type=float, default=-0.12, help="the map camera's k1 (default: -0.12)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    print(f"small street, map camera SIMPLE_RADIAL k1 = {args.k1:g} against SIMPLE_PINHOLE (f = 520), "
          f"queries pinhole; label-map semantics; {args.workers or 'all'} workers")
    table = results.table("cameras", [
        ("seed", "seed", "{}"), ("camera", "map camera", "{}"), ("aligned", "aligned pairs", "{}"),
        ("error_px", "median true transfer error (px)", "{:.2f}"), ("map_F1_common", "map F1 common", "{:.3f}"),
        ("map_F1_full", "map F1 full", "{:.3f}"), ("query_F1_full", "query F1 full", "{:.3f}"),
        ("s_per_pair", "align + detect s/pair", "{:.2f}")])
    with harness.work_folder(args.work, "colmap_cd_distortion_") as work:
        for seed in args.seeds:
            pinhole = harness.sample_street(work / f"street_s{seed}_k0", seed=seed, map_k1=0.0)
            distorted = harness.sample_street(work / f"street_s{seed}_k{args.k1:g}", seed=seed, map_k1=args.k1)
            for label, street_dir, ignore in (("pinhole", pinhole, False),
                                              ("SIMPLE_RADIAL, distortion ignored", distorted, True),
                                              ("SIMPLE_RADIAL (colmap_cd)", distorted, False)):
                r = measure(street_dir, work / f"ws_s{seed}_{len(label)}", args.workers, ignore)
                table.add(seed=seed, camera=label, aligned=r["aligned"], error_px=r["error"],
                          map_F1_common=r["map_common"], map_F1_full=r["map_full"], query_F1_full=r["query_full"],
                          s_per_pair=r["seconds"])
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
