"""What replacing results beside the old ones costs: align and detect with other options on the
sample street, staged (the old results stay until the new run commits) against the same run on
cleared results (what happened before: the old results deleted first).

    python benchmarks/staging.py [STREET_DIR] [--num-workers N]

Per stage, one table row each way: seconds, of which the staging file's creation and the copy of
its rows into the database; the staging file's size; and whether both ways end with the same rows
(they must: exit 1 if not).
"""

import shutil
import sqlite3
import tempfile
import time
from pathlib import Path

from sample_workspace import ingested_workspace, run_from_command_line, sample_street

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import align, detect, pairs
from colmap_cd.stages.stage import invalidate, staging_path

COMPARED = {"align": ("SELECT * FROM cd_pairs", "SELECT * FROM cd_alignments"),
            "detect": ("SELECT * FROM cd_pairs", "SELECT * FROM cd_pair_masks", "SELECT * FROM cd_feature_votes")}


def _rows(db: Path, queries) -> list:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return [sorted(conn.execute(q).fetchall()) for q in queries]
    finally:
        conn.close()


def _timed_store_calls(names):
    """Wrap Store methods to add up their time: {name: seconds}."""
    spent = {n: 0.0 for n in names}
    originals = {n: getattr(Store, n) for n in names}

    def wrap(name):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return originals[name](*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - start
        return timed

    for n in names:
        setattr(Store, n, wrap(n))
    return spent, lambda: [setattr(Store, n, f) for n, f in originals.items()]


def run(street: Path | None, num_workers: int) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        street = sample_street(street, tmp)
        base = ingested_workspace(street, tmp / "base")
        labels = f"labels:{street / 'gt' / 'semantics'}"
        run_options = dict(num_workers=num_workers, progress=False)
        pairs.main(base, pairs.PairOptions(progress=False))
        align.main(base, align.AlignOptions(**run_options))
        detect.main(base, detect.DetectOptions(semantics=labels, **run_options))
        stages = {"align": lambda ws: align.main(ws, align.AlignOptions(min_inliers=81, **run_options)),
                  "detect": lambda ws: detect.main(ws, detect.DetectOptions(semantics=labels, min_segment_votes=9,
                                                                            **run_options))}
        print(f"sample street, {num_workers or 'every'} workers; the workspace aligned and detected with the "
              "defaults, then each stage run again with other options")
        print("| stage | way | seconds | staging created (s) | rows copied in (s) | staging file (MB) | same rows |")
        print("|---|---|---|---|---|---|---|")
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
                spent, restore = _timed_store_calls(["create_staging", "adopt_staging"])
                staging = staging_path(ws, stage)
                size = {"MB": 0.0}
                real_adopt = Store.adopt_staging

                def adopt_and_measure(store, *args, _real=real_adopt, _size=size, _path=staging):
                    _size["MB"] = _path.stat().st_size / 1e6  # the staging file, whole, before the copy
                    return _real(store, *args)

                Store.adopt_staging = adopt_and_measure
                try:
                    start = time.perf_counter()
                    run_stage(ws)
                    seconds = time.perf_counter() - start
                finally:
                    restore()
                rows[way] = _rows(ws.database, COMPARED[stage])
                same = rows[way] == next(iter(rows.values()))
                differ |= not same
                print(f"| {stage} | {way} | {seconds:.1f} | {spent['create_staging']:.2f} | "
                      f"{spent['adopt_staging']:.2f} | {size['MB']:.1f} | {'yes' if same else 'NO'} |", flush=True)
    return 1 if differ else 0


if __name__ == "__main__":
    run_from_command_line(run, __doc__)
