"""Change detection on the sample street: the paper's metrics and an ablation, plus timing.

    python benchmarks/detect_sample.py [--work DIR] [--workers N]

Builds the small sample street (seed 0) in --work (reused when there), ingests its queries,
pairs and aligns them, then runs `detect` with the default options and ablations (no semantics,
no visual segmentation — keypoint disks only —, no depth filter, one-way votes), each on a fresh
copy, and prints map- and query-side fwIOU / mIOU / F1 (pooled over pairs) and the time per
pair with segmentations computed (uncached) and read from the cache.
"""

import shutil
import time

import harness

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import detect
from colmap_cd.stages.stage import invalidate
from colmap_cd.tools.evaluate import evaluate_masks


def main() -> None:
    args = harness.parse(harness.parser(__doc__))
    results, num_workers = harness.Results(__file__, args), args.workers
    with harness.work_folder(args.work, "colmap_cd_detect_") as tmp:
        street = harness.sample_street(tmp / "street")
        shutil.rmtree(tmp / "base", ignore_errors=True)
        base = harness.sample_workspace(tmp / "base", street, ("pairs", "align"), num_workers=num_workers)
        labels = f"labels:{street / 'gt' / 'semantics'}"
        configs = [
            ("default (label-map semantics, Felzenszwalb segments, depth filter, guided test)", dict(semantics=labels)),
            ("the paper's nearest detected keypoint test (--match detected)", dict(semantics=labels, match="detected")),
            ("either test (--match both)", dict(semantics=labels, match="both")),
            ("without semantics", dict(semantics="none")),
            ("without visual segmentation (keypoint disks)", dict(semantics=labels, segments="none")),
            ("without the depth filter", dict(semantics=labels, min_depth_m=0.0)),
            ("one-way: own keypoints only, masks not combined", dict(semantics=labels, cross_votes=False,
                                                                     combine_sides=False)),
        ]
        table = results.table("configurations", [
            ("configuration", "configuration", "{}"), ("map_fwIOU", "map fwIOU", "{:.3f}"),
            ("map_mIOU", "map mIOU", "{:.3f}"), ("map_F1", "map F1", "{:.3f}"),
            ("query_fwIOU", "query fwIOU", "{:.3f}"), ("query_mIOU", "query mIOU", "{:.3f}"),
            ("query_F1", "query F1", "{:.3f}"), ("s_per_pair_uncached", "s/pair uncached", "{:.2f}"),
            ("s_per_pair_cached", "s/pair cached", "{:.2f}")])
        for name, kw in configs:
            ws = Workspace.at(tmp / f"ws_{len(name)}")
            if ws.root.exists():
                shutil.rmtree(ws.root)
            shutil.copytree(base.root, ws.root)
            options = detect.DetectOptions(num_workers=num_workers, progress=False, **kw)
            t0 = time.perf_counter()
            counts = detect.main(ws, options)
            uncached = (time.perf_counter() - t0) / max(counts["pairs"], 1)
            with Store(ws.database) as s:
                with s.transaction():
                    invalidate(s, "detect")
            t0 = time.perf_counter()
            detect.main(ws, options)
            cached = (time.perf_counter() - t0) / max(counts["pairs"], 1)
            m = evaluate_masks(ws, street / "gt" / "change_masks", "map").pooled
            q = evaluate_masks(ws, street / "gt" / "change_masks", "query").pooled
            table.add(configuration=name, map_fwIOU=m["fwIOU"], map_mIOU=m["mIOU"], map_F1=m["F1"],
                      query_fwIOU=q["fwIOU"], query_mIOU=q["mIOU"], query_F1=q["F1"], s_per_pair_uncached=uncached,
                      s_per_pair_cached=cached)
            shutil.rmtree(ws.root)
        print(f"({counts['pairs']} aligned pairs, 640x480, {num_workers or 'all'} worker processes; "
              "times are wall-clock per pair for the whole stage)")
    results.write()


if __name__ == "__main__":
    main()
