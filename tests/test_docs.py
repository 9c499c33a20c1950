"""The docs hold: the schema reference matches sql/schema.sql, the command reference the parser,
and the examples run."""

import os
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmap_cd.kernel.segmentation.semantic import semantic_backend
from colmap_cd.stages.aggregate import master_mask_pair_counts
from colmap_cd.stages.align import alignments
from colmap_cd.stages.describe import TorchScriptGlobal
from colmap_cd.stages.detect import pair_masks

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"


def _schema() -> dict[str, list[tuple]]:
    """{table: [(column, type, place in the primary key)]} of sql/schema.sql, as SQLite reads it."""
    conn = sqlite3.connect(":memory:")
    conn.executescript((ROOT / "sql" / "schema.sql").read_text())
    tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' AND name LIKE 'cd_%'")]
    return {t: [(r[1], r[2], r[5]) for r in conn.execute(f"PRAGMA table_info({t})")] for t in tables}


def _documented() -> dict[str, list[tuple]]:
    """The same, from the column tables of docs/tables.md."""
    out, table = {}, None
    for line in (ROOT / "docs" / "tables.md").read_text().splitlines():
        heading = re.match(r"^### (cd_\w+)\s*$", line)
        if heading:
            table = heading.group(1)
            out[table] = []
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if table and line.startswith("|") and len(cells) == 4 and cells[0] not in ("column", "---"):
            out[table].append((cells[0], cells[1], int(cells[2]) if cells[2] else 0))
    return out


def test_schema_reference_matches_schema_sql():
    schema, documented = _schema(), _documented()
    assert sorted(documented) == sorted(schema)
    for table, columns in schema.items():
        assert documented[table] == columns, table


def _run_example(*argv, timeout=900):
    proc = subprocess.run([sys.executable, *map(str, argv)], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_torchscript_export_examples_give_models_colmap_cd_runs(street, tmp_path):
    segmentation, netvlad = tmp_path / "segmentation.pt", tmp_path / "netvlad.pt"
    _run_example(EXAMPLES / "export_segmentation.py", "--out", segmentation)
    _run_example(EXAMPLES / "export_netvlad.py", "--out", netvlad, "--clusters", 8)
    image = cv2.imread(str(sorted((street / "map" / "images").iterdir())[0]))
    labels = semantic_backend(f"torchscript:{segmentation}").predict("x.jpg", image)
    assert labels.shape == image.shape[:2] and labels.dtype == np.uint8 and labels.max() < 150
    descriptors = TorchScriptGlobal(netvlad, 160).describe_batch([image, image[:, ::-1].copy()])
    assert [d.shape for d in descriptors] == [(8 * 64,)] * 2
    assert np.allclose([np.linalg.norm(d) for d in descriptors], 1.0)


def test_process_batch_example_runs_a_batch_and_remaps(quarter_street, tmp_path):
    """The Python API example on a private copy of the street's map, with a quarter of its
    queries (master masks of 5 pairs)."""
    ws = tmp_path / "ws"
    shutil.copytree(quarter_street / "map", ws)
    q = quarter_street / "queries"
    images, poses, intrinsics = q / "images", q / "poses.txt", q / "intrinsics.txt"
    names = {p.name for p in images.iterdir()}
    out = _run_example(EXAMPLES / "process_batch.py", ws, "--images", images, "--poses", poses,
                       "--intrinsics", intrinsics, "--min-pairs", 5,
                       "--semantics", f"labels:{quarter_street / 'gt' / 'semantics'}")
    assert f"{len(names)} queries added" in out
    masters = int(re.search(r"(\d+) master masks", out).group(1))
    changed = int(re.search(r"(\d+) changed 3D points", out).group(1))
    assert masters > 0 and changed > 0, out
    assert re.search(r"re-mapped \d+ sites: [1-9]\d* query cameras merged", out), out
    filtered = pycolmap.Reconstruction(ws / "filtered")
    assert filtered.num_points3D() < pycolmap.Reconstruction(ws / "sparse" / "0").num_points3D()
    # Half of the queries re-map the changed sites on this street (the full batch re-maps 3).
    assert re.search(r"^re-mapped [1-9]\d* sites: [1-9]\d* query cameras merged$", out, re.M), out


def test_the_api_is_documented_and_its_example_is_the_tested_one():
    """Every name of colmap_cd.api.__all__ is there and in docs/api.md, each function has a
    docstring and a command, and api.md's example is the code of examples/process_batch.py that
    test_process_batch_example_runs_a_batch_and_remaps runs."""
    import colmap_cd
    from colmap_cd import api
    doc = (ROOT / "docs" / "api.md").read_text()
    assert "api" in colmap_cd.__all__
    for name in api.__all__:
        value = getattr(api, name)
        if callable(value) and not isinstance(value, type):
            assert value.__doc__ and f"`api.{name}(" in doc, name
    commands = {c.name for c in __import__("colmap_cd.cli", fromlist=["COMMANDS"]).COMMANDS}
    documented = set(re.findall(r"^\| `api\.\w+\([^`]*\)` \| `([^`]+)` \|", doc, re.M))
    assert documented == commands, commands ^ documented
    example = re.search(r"```python\n(def process_batch.*?)```", doc, re.S).group(1)
    assert example in (EXAMPLES / "process_batch.py").read_text()


def test_the_command_reference_is_current():
    """docs/cli-reference.md is what scripts/cli_reference.py writes from today's parser."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import cli_reference
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert (ROOT / "docs" / "cli-reference.md").read_text() == cli_reference.reference(), \
        "run: .venv/bin/python scripts/cli_reference.py"


def test_the_readmes_figures_are_the_benchmarks_results():
    """README.md's Results table and benchmarks/README.md's current tables are what
    scripts/bench_tables.py makes of benchmarks/results/*.json, and every marked table has its file."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import bench_tables
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    results = bench_tables.Results()
    for doc in bench_tables.DOCUMENTS:
        text = doc.read_text()
        assert bench_tables.MARKER.search(text), doc
        assert bench_tables.rewrite(text, results) == text, f"{doc}: run make bench-tables"


def _walkthrough() -> str:
    """The command block of docs/your-own-map.md, as written."""
    text = (ROOT / "docs" / "your-own-map.md").read_text()
    section = text[text.index("## The commands"):]
    return re.search(r"```sh\n(.*?)```", section, re.S).group(1)


def test_your_own_map_walkthrough_runs_as_written(street, tmp_path):
    from helpers import query_batch_near

    map_names = [f"map_{i:04d}_L.jpg" for i in range(8)]
    (tmp_path / "WS" / "images").mkdir(parents=True)
    for name in map_names:
        shutil.copy(street / "map" / "images" / name, tmp_path / "WS" / "images" / name)
    truth = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    (tmp_path / "positions.txt").write_text("".join(
        f"{im.name} {' '.join(f'{c:.4f}' for c in im.projection_center())}\n"
        for im in truth.images.values() if im.name in map_names))
    query_batch_near(street, map_names, tmp_path / "QUERIES")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.run(["bash", "-e", "-c", _walkthrough()], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    output = proc.stdout + proc.stderr
    assert "Alignment succeeded" in output and "trivial frames" in output
    assert "re-extracted as queries will be" in output
    # The map is metric: its cameras sit where positions.txt says.
    model = pycolmap.Reconstruction(tmp_path / "WS" / "sparse" / "0")
    assert model.num_reg_images() == 8
    for im in model.images.values():
        assert np.linalg.norm(im.projection_center() - truth.find_image_with_name(im.name).projection_center()) < 0.2
    # The batch went through: pairs aligned, masks detected, a filtered map COLMAP reads.
    from colmap_cd.db.store import Store
    with Store(tmp_path / "WS" / "database.db", readonly=True) as s:
        assert len(alignments(s)) > 0 and len(pair_masks(s, "map")) == len(alignments(s))
        assert len(master_mask_pair_counts(s)) >= 1
    assert pycolmap.Reconstruction(tmp_path / "WS" / "filtered").num_reg_images() == 8
