"""How fast the HTML report is written and how fast its pages open in a real browser, for 300 pairs.

    python benchmarks/report_sample.py [--work DIR] [--workers N]

Builds the small sample street (seed 0) in --work (reused when there) and ingests its 186
queries twice (the second batch as renamed copies of the same images with the same poses), so
pairing, alignment and detection give a workspace with about 300 detected pairs. Writes the
report with 25 pairs a page (the default) and, as the baseline, with every pair on one page, and
prints the time to write each and the time each page takes to open in headless Chromium: the
page's own load event (``performance.now()``, recorded in ``data-load-ms``) and the whole
browser run.
"""

import re
import shutil
import subprocess
import time
from pathlib import Path

import harness

from colmap_cd.stages import aggregate, align, detect, pairs, queries
from colmap_cd.tools.report import ReportOptions, write_report


def second_batch(street: Path, folder: Path) -> tuple[Path, Path, Path, Path]:
    """The street's queries again, renamed ``<stem>_again.jpg``: (images, poses, intrinsics, a
    ground-truth folder as the street's, its label maps and change masks for both batches)."""
    images = folder / "images"
    images.mkdir(parents=True)
    gt = folder / "gt"
    shutil.copytree(street / "gt", gt)
    out = {}
    for kind in ("poses.txt", "intrinsics.txt"):
        lines = []
        for line in (street / "queries" / kind).read_text().splitlines():
            name, rest = line.split(None, 1)
            renamed = f"{Path(name).stem}_again{Path(name).suffix}"
            lines.append(f"{renamed} {rest}")
            if kind == "poses.txt":
                shutil.copy(street / "queries" / "images" / name, images / renamed)
                for kind_dir in (gt / "semantics", gt / "change_masks"):
                    shutil.copy(kind_dir / Path(name).with_suffix(".png"), kind_dir / Path(renamed).with_suffix(".png"))
        out[kind] = folder / kind
        out[kind].write_text("\n".join(lines) + "\n")
    return images, out["poses.txt"], out["intrinsics.txt"], gt


def open_in_chromium(page: Path) -> tuple[float, float, int, int]:
    """(load event ms, browser wall-clock s, images loaded, images total) of one page."""
    started = time.perf_counter()
    proc = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", page.as_uri()],
                          capture_output=True, text=True, timeout=300, check=True)
    wall = time.perf_counter() - started
    body = re.search(r"<body[^>]*>", proc.stdout).group(0)
    value = {k: int(re.search(rf'data-{k}="(\d+)"', body).group(1)) for k in ("load-ms", "images-loaded",
                                                                            "images-total")}
    return value["load-ms"], wall, value["images-loaded"], value["images-total"]


def main() -> None:
    args = harness.parse(harness.parser(__doc__))
    results, num_workers = harness.Results(__file__, args), args.workers
    with harness.work_folder(args.work, "colmap_cd_report_") as tmp:
        street = harness.sample_street(tmp / "street")
        for old in ("ws", "again", "report_25", "report_10000"):
            shutil.rmtree(tmp / old, ignore_errors=True)
        ws = harness.ingested_workspace(street, tmp / "ws")
        images, poses, intrinsics, gt = second_batch(street, tmp / "again")
        queries.add_queries(ws, queries.QueryBatchOptions(images, poses, intrinsics, batch="again", progress=False))
        pairs.main(ws, pairs.PairOptions())
        align.main(ws, align.AlignOptions(num_workers=num_workers, progress=False))
        detect.main(ws, detect.DetectOptions(semantics=f"labels:{gt / 'semantics'}",
                                             num_workers=num_workers, progress=False))
        aggregate.main(ws, aggregate.AggregateOptions(num_workers=num_workers, progress=False))
        table = results.table("pages", [
            ("report", "report", "{}"), ("pairs", "pairs", "{}"), ("pages", "pages", "{}"),
            ("write_s", "write s", "{:.1f}"), ("s_per_pair", "s/pair", "{:.3f}"), ("page", "page", "{}"),
            ("images", "images", "{}/{}"), ("load_event_ms", "load event ms", "{}"),
            ("browser_s", "browser s", "{:.2f}")])
        for label, per_page in (("25 pairs a page (default)", 25), ("every pair on one page (baseline)", 10000)):
            out = tmp / f"report_{per_page}"
            started = time.perf_counter()
            result = write_report(ws, ReportOptions(out=out, gt=gt, per_page=per_page,
                                                    num_workers=num_workers, progress=False))
            seconds = time.perf_counter() - started
            for page in ("index.html", "pairs-001.html", "masters-001.html"):
                load_ms, wall, loaded, total = open_in_chromium(out / page)
                table.add(report=label, pairs=result["pairs"], pages=result["pages"], write_s=seconds,
                          s_per_pair=seconds / result["pairs"], page=page, images=(loaded, total),
                          load_event_ms=load_ms, browser_s=wall)
    results.write()


if __name__ == "__main__":
    main()
