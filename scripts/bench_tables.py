"""Write the benchmark tables of benchmarks/README.md and the Results table of README.md from the
JSON files the benchmarks write (benchmarks/results/*.json).

    python scripts/bench_tables.py            # rewrite the tables in place
    python scripts/bench_tables.py --check    # exit 1 when a table differs from its file

A generated table sits between two markers; what is between them is replaced:

    <!-- results: hard_sample_hard.json detectors [seed=0] -->
    ...
    <!-- /results -->

names the file, the table in it and, optionally, the rows to keep (``key=value``, compared as
text). Under each table a line says when, at which commit and on what machine it was measured.
``<!-- results: headline -->`` is the README's Results table: each of its rows (HEADLINE below)
takes its figures from those files.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCUMENTS = (ROOT / "README.md", ROOT / "benchmarks" / "README.md")
MARKER = re.compile(r"^<!-- results: (?P<spec>[^>]*?) -->\n(?P<body>.*?)^<!-- /results -->$", re.M | re.S)

sys.path.insert(0, str(ROOT / "benchmarks"))
from harness import format_cell, render_header, render_row  # noqa: E402


class Results:
    """The JSON files, read once."""

    def __init__(self, folder: Path = RESULTS):
        self.folder, self.files = folder, {}

    def file(self, name: str) -> dict:
        if name not in self.files:
            path = self.folder / name
            if not path.is_file():
                raise SystemExit(f"{path}: no such results file (run the benchmark: {self.command_for(name)})")
            self.files[name] = json.loads(path.read_text())
        return self.files[name]

    @staticmethod
    def command_for(name: str) -> str:
        """The benchmark that writes ``name``: its script, or for a file named after an option
        (real_photos_folder.json: ``--map-variant folder``) the script it starts with."""
        stem = name.split(".")[0]
        while not (ROOT / "benchmarks" / f"{stem}.py").is_file() and "_" in stem:
            stem = stem.rsplit("_", 1)[0]
        suffix = "" if name.split(".")[0] == stem else " with the option its name says"
        return f"python benchmarks/{stem}.py{suffix}"

    def rows(self, name: str, table: str, where: dict[str, str] | None = None) -> tuple[list, list[dict]]:
        data = self.file(name)
        if table not in data["tables"]:
            raise SystemExit(f"{name}: no table {table!r} (tables: {', '.join(data['tables'])})")
        t = data["tables"][table]
        rows = [r for r in t["rows"] if all(str(r.get(k)) == v for k, v in (where or {}).items())]
        if not rows:
            raise SystemExit(f"{name} {table}: no row with {where}")
        return t["columns"], rows

    def cell(self, name: str, table: str, key: str, **where) -> str:
        columns, rows = self.rows(name, table, {k: str(v) for k, v in where.items()})
        fmt = next(f for k, _, f in columns if k == key)
        return format_cell(fmt, rows[0][key])

    def provenance(self, names) -> str:
        parts = []
        for name in sorted(set(names)):
            m = self.file(name)["machine"]
            commit = (m.get("commit") or "no commit") + (" with changes" if m.get("dirty") else "")
            parts.append(f"`{name}`: {m['date']}, {commit}, {m['cores']} cores ({m['cpu']}), "
                         f"pycolmap {m['packages'].get('pycolmap', '?')}")
        return "_Measured: " + "; ".join(parts) + "._"


def render_table(results: Results, spec: str) -> str:
    name, table, *filters = spec.split()
    columns, rows = results.rows(name, table, dict(f.split("=", 1) for f in filters))
    lines = [render_header(columns)] + [render_row(columns, r) for r in rows]
    return "\n".join(lines) + "\n\n" + results.provenance([name]) + "\n"


# The README's Results table: (measure, seed 0, seeds 1 / 2), each a function of the results.
def headline(r: Results) -> list[tuple[str, str, str]]:
    ev = "evidence_sample.json"

    def street(key, preset="default", seeds=(0, 1, 2)):
        return [r.cell(ev, "streets", key, preset=preset, rebuilt="facade", seed=s) for s in seeds]

    pair, master, fused = street("pair_F1"), street("master_F1"), street("fused_PR")
    hard = street("fused_PR", "hard")
    real = {row["set"]: row for row in r.rows("real_photos.json", "sets")[1]}
    mu = "map_update_sample.json"
    maps = ("All 3D", "Unchanged 3D (filtered)", "re-mapped (merged)")

    def localisation(seed, queries):
        return {row["map"]: row for row in r.rows(mu, "localisation", {"seed": str(seed), "queries": queries})[1]}

    def inliers(seed):
        loc = localisation(seed, "all")
        return " / ".join(f"{loc[m]['median_inliers']:.0f}" for m in maps)

    def gain(seed):
        changed = localisation(seed, "looking at changes")
        return f"{changed[maps[2]]['median_inliers'] / changed[maps[1]]['median_inliers']:.1f}×"
    update = {row["seed"]: row for row in r.rows(mu, "update")[1]}
    tsunami = {row["method"]: row for row in r.rows("compare_tsunami.json", "methods")[1]}
    default = next(v for k, v in tsunami.items() if k.startswith("compare (default"))
    differencing = next(v for k, v in tsunami.items() if k.startswith("image differencing"))
    speed = r.rows("detect_speed.json", "runs", {"run": "detect, from scratch"})[1][0]
    orb = [r.cell("map_variants.json", "maps", "PR", map="orb", seed=s) for s in (0, 1, 2)]
    stream = {row["workload"]: row for row in r.rows("throughput.json", "runs", {"executor": "local"})[1]}
    return [
        ("pair masks F1, map side, over the common area", pair[0], f"{pair[1]} / {pair[2]}"),
        ("master masks F1, full image", master[0], f"{master[1]} / {master[2]}"),
        ("changed 3D points precision / recall, every pair's evidence", fused[0], f"{fused[1]}, {fused[2]}"),
        ("the same on the hard preset (shadows, phones)", hard[0], f"{hard[1]}, {hard[2]}"),
        ("the same on a map whose 3D points hang on ORB keypoints (init's SIFT view of it)", orb[0],
         f"{orb[1]}, {orb[2]}"),
        ("real photos (Strecha's fountain-P11 / castle-P30, a COLMAP 3.8 map, a planted poster; castle's moving "
         "tractor left out): changed points F1",
         " / ".join(f"{real[s]['PRF'][2]:.3f}" for s in ("fountain-P11", "castle-P30")), ""),
        ("3D points removed by `export` (the changed ones)", f"{update[0]['removed'][2]:.1f} %",
         " / ".join(f"{update[s]['removed'][2]:.1f} %" for s in (1, 2))),
        ("localisation of the 12 held-out images, median inliers: original / filtered / re-mapped map",
         inliers(0), f"{inliers(1)}, {inliers(2)}"),
        ("re-mapped queries' camera centres from their true positions (median)",
         f"{1000 * update[0]['centre_error_m'][0]:.1f} mm",
         " / ".join(f"{1000 * update[s]['centre_error_m'][0]:.1f}" for s in (1, 2)) + " mm"),
        ("inliers of localisation images looking at changes, re-mapped against filtered map",
         gain(0), f"{gain(1)} / {gain(2)}"),
        ("a real query end to end, `colmap-cd run` (fountain-P11 / castle-P30: 1024 × 683 photos, about 3 pairs "
         "each, 2 cores)", " / ".join(f"{stream[s]['per_query']:.2f} s" for s in ("fountain-P11", "castle-P30")), ""),
        ("`detect` per 640 × 480 pair from scratch (hard preset, 2 cores)",
         f"{speed['s_per_pair']:.3f} s ({speed['x_sift']:.1f} × one OpenCV SIFT extraction)", ""),
        (f"TSUNAMI's real pairs, `compare` F1 on the 25 it was not tuned on (on them image differencing at its "
         f"best threshold {differencing['F1_held']:.3f}, all changed {tsunami['every pixel changed']['F1_held']:.3f};"
         f" all 50 pairs: {default['F1']:.3f})", f"{default['F1_held']:.3f}", ""),
    ]


HEADLINE_FILES = ("evidence_sample.json", "real_photos.json", "map_update_sample.json", "compare_tsunami.json",
                  "detect_speed.json", "map_variants.json", "throughput.json")


def render_headline(results: Results) -> str:
    lines = ["| measure | seed 0 | seeds 1 / 2 |", "|---|---|---|"]
    lines += [f"| {measure} | {first} | {rest} |" for measure, first, rest in headline(results)]
    return "\n".join(lines) + "\n\n" + results.provenance(HEADLINE_FILES) + "\n"


def rewrite(text: str, results: Results) -> str:
    def replace(m):
        spec = m.group("spec").strip()
        body = render_headline(results) if spec == "headline" else render_table(results, spec)
        return f"<!-- results: {spec} -->\n{body}<!-- /results -->"
    return MARKER.sub(replace, text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when a document's tables differ from the files")
    args = parser.parse_args(argv)
    results, stale = Results(), []
    for doc in DOCUMENTS:
        text = doc.read_text()
        new = rewrite(text, results)
        if new != text:
            stale.append(doc)
            if not args.check:
                doc.write_text(new)
    for doc in stale:
        print(f"{doc.relative_to(ROOT)}: {'differs from' if args.check else 'rewritten from'} benchmarks/results/")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
