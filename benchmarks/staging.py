"""What replacing results beside the old ones costs: align and detect with other options on the
sample street, staged (the old results stay until the new run commits) against the same run on
cleared results (what happened before: the old results deleted first).

    python benchmarks/staging.py [--work DIR] [--workers N]

Per stage, one table row each way: seconds, of which the staging file's creation and the copy of
its rows into the database; the staging file's size; and whether both ways end with the same rows
(they must: exit 1 if not).
"""

import shutil
import sqlite3
import sys
import time
from pathlib import Path

import harness

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import align, detect
from colmap_cd.stages import stage as stage_module
from colmap_cd.stages.stage import invalidate, staging_path

COMPARED = {"align": ("SELECT * FROM cd_pairs", "SELECT * FROM cd_alignments"),
            "detect": ("SELECT * FROM cd_pairs", "SELECT * FROM cd_pair_masks", "SELECT * FROM cd_feature_votes")}


def _rows(db: Path, queries) -> list:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [sorted(conn.execute(q).fetchall()) for q in queries]
    finally:
        conn.close()


def _timed_staging_calls(names):
    """Wrap the staging functions the stage skeleton calls to add up their time: {name: seconds}."""
    spent = {n: 0.0 for n in names}
    originals = {n: getattr(stage_module, n) for n in names}

    def wrap(name):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return originals[name](*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - start
        return timed

    for n in names:
        setattr(stage_module, n, wrap(n))
    return spent, lambda: [setattr(stage_module, n, f) for n, f in originals.items()]


def main() -> int:
    args = harness.parse(harness.parser(__doc__))
    results, num_workers = harness.Results(__file__, args), args.workers
    with harness.work_folder(args.work, "colmap_cd_staging_") as tmp:
        street = harness.sample_street(tmp / "street")
        for old in tmp.glob("*_[01]"):
            shutil.rmtree(old)
        shutil.rmtree(tmp / "base", ignore_errors=True)
        base = harness.sample_workspace(tmp / "base", street, ("pairs", "align", "detect"), num_workers=num_workers)
        labels = f"labels:{street / 'gt' / 'semantics'}"
        run_options = dict(num_workers=num_workers, progress=False)
        stages = {"align": lambda ws: align.main(ws, align.AlignOptions(min_inliers=81, **run_options)),
                  "detect": lambda ws: detect.main(ws, detect.DetectOptions(semantics=labels, min_segment_votes=9,
                                                                            **run_options))}
        print(f"sample street, {num_workers or 'every'} workers; the workspace aligned and detected with the "
              "defaults, then each stage run again with other options")
        table = results.table("ways", [
            ("stage", "stage", "{}"), ("way", "way", "{}"), ("seconds", "seconds", "{:.1f}"),
            ("staging_created_s", "staging created (s)", "{:.2f}"), ("rows_copied_s", "rows copied in (s)", "{:.2f}"),
            ("staging_MB", "staging file (MB)", "{:.1f}"), ("same_rows", "same rows", "{}")])
        differ = False
        for stage, run_stage in stages.items():
            rows = {}
            for way in ("cleared first (before)", "staged (now)"):
                root = tmp / f"{stage}_{len(rows)}"
                shutil.copytree(base.root, root)
                ws = Workspace.at(root)
                if way.startswith("cleared"):
                    with Store(ws.database) as s, s.transaction():
                        invalidate(s, stage)
                staging = staging_path(ws, stage)
                size = {"MB": 0.0}
                real_adopt = stage_module.adopt_staging

                def adopt_and_measure(store, *args, _real=real_adopt, _size=size, _path=staging):
                    _size["MB"] = _path.stat().st_size / 1e6  # the staging file, whole, before the copy
                    return _real(store, *args)

                stage_module.adopt_staging = adopt_and_measure
                spent, restore = _timed_staging_calls(["create_staging", "adopt_staging"])
                try:
                    start = time.perf_counter()
                    run_stage(ws)
                    seconds = time.perf_counter() - start
                finally:
                    restore()
                    stage_module.adopt_staging = real_adopt
                rows[way] = _rows(ws.database, COMPARED[stage])
                same = rows[way] == next(iter(rows.values()))
                differ |= not same
                table.add(stage=stage, way=way, seconds=seconds, staging_created_s=spent["create_staging"],
                          rows_copied_s=spent["adopt_staging"], staging_MB=size["MB"],
                          same_rows="yes" if same else "NO")
    results.write()
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
