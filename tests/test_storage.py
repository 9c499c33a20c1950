"""A full disk or a read-only workspace during a run: one line naming the database or file,
exit status 1, a database that still opens and passes PRAGMA integrity_check, and a next run
(with space again) that finishes the rest. The filesystems are real mounts (a small tmpfs, a
read-only bind mount), so these tests need root; they are skipped without it."""

import shutil
import subprocess
import uuid
from pathlib import Path

import pytest

from colmap_cd.cli import main
from colmap_cd.colmap.map_geometry import map_geometry
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.detect import mask_fractions


def _mount(*args) -> bool:
    return subprocess.run(["mount", *args], capture_output=True).returncode == 0


@pytest.fixture
def mounts(tmp_path):
    """mount(kind, target, ...) -> Path; everything mounted is unmounted afterwards."""
    mounted = []

    def mount(*args) -> Path:
        target = Path(args[-1])
        target.mkdir(parents=True, exist_ok=True)
        if not _mount(*args):
            pytest.skip("cannot mount filesystems here (needs root)")
        mounted.append(target)
        return target
    yield mount
    for target in reversed(mounted):
        subprocess.run(["umount", "-l", str(target)], check=True)


def _disk_nearly_full(mounts, tmp_path, source: Workspace, free_kib: int) -> Workspace:
    """A copy of source on a tmpfs with about free_kib KiB left."""
    size_kib = sum(p.stat().st_size for p in source.root.rglob("*") if p.is_file()) // 1024 + 65536
    disk = mounts("-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(tmp_path / f"disk_{uuid.uuid4().hex[:6]}"))
    shutil.copytree(source.root, disk / "ws")
    avail = shutil.disk_usage(disk).free // 1024
    subprocess.run(["fallocate", "-l", f"{max(avail - free_kib, 0)}k", str(disk / "filler")], check=True)
    return Workspace.at(disk / "ws")


def _integrity(db: Path) -> str:
    with Store(db, readonly=True) as s:
        return s.integrity_check()


def _pair_counts(db: Path) -> tuple[int, int]:
    """(pairs with status detected, pairs with masks)."""
    with Store(db, readonly=True) as s:
        return len(s.pairs("detected")), len({m.pair_id for m in mask_fractions(s)})


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("colmap-cd: error: "), err
    return err[0]


def test_a_full_disk_in_the_database_then_a_run_with_space_finishes(aligned_street, mounts, copy_workspace, tmp_path,
                                                                    capsys):
    source = copy_workspace(aligned_street)
    # The map's arrays are there already (as after any earlier detect): the disk fills in the database.
    map_geometry(source.root / "cd_cache", source.sparse)
    ws = _disk_nearly_full(mounts, tmp_path, source, free_kib=300)
    argv = ["detect", str(ws.root), "--semantics", "none", "--segments", "none", "--workers", "1", "--quiet"]
    assert main(argv) == 1
    line = _error_line(capsys)
    assert f"{ws.database}: database or disk is full" in line
    assert _integrity(ws.database) == "ok"
    detected, masks = _pair_counts(ws.database)
    assert detected == masks  # whole batches or nothing: no pair marked detected without its masks

    (ws.root.parent / "filler").unlink()
    assert main(argv) == 0
    assert _integrity(ws.database) == "ok"
    detected, masks = _pair_counts(ws.database)
    assert detected == masks > 50


def test_a_full_disk_in_the_segmentation_cache_leaves_no_partial_file(aligned_street, mounts, copy_workspace,
                                                                       tmp_path, capsys):
    source = copy_workspace(aligned_street)
    map_geometry(source.root / "cd_cache", source.sparse)
    ws = _disk_nearly_full(mounts, tmp_path, source, free_kib=64)
    assert main(["detect", str(ws.root), "--semantics", "none", "--workers", "1", "--quiet"]) == 1
    assert "No space left on device" in _error_line(capsys)
    assert _integrity(ws.database) == "ok"
    assert not [p for p in (ws.root / "cd_cache").rglob("*.tmp")]


def test_a_full_disk_while_the_map_arrays_are_written_is_one_line_and_leaves_nothing(aligned_street, mounts,
                                                                                      copy_workspace, tmp_path, capsys):
    source = copy_workspace(aligned_street)
    # pairs' co-visibility read the map's arrays already: detect is to write them here.
    shutil.rmtree(source.root / "cd_cache" / "map_geometry")
    ws = _disk_nearly_full(mounts, tmp_path, source, free_kib=300)  # the arrays take about 3 MB
    assert main(["detect", str(ws.root), "--semantics", "none", "--workers", "1", "--quiet"]) == 1
    line = _error_line(capsys)
    assert f"{ws.root / 'cd_cache' / 'map_geometry'}/" in line and "No space left on device" in line
    assert _integrity(ws.database) == "ok"
    assert not list((ws.root / "cd_cache" / "map_geometry").iterdir())


def test_a_read_only_workspace_is_refused_for_writes_and_still_read(aligned_street, mounts, copy_workspace, tmp_path,
                                                                    capsys):
    source = copy_workspace(aligned_street)
    for leftover in ("database.db-wal", "database.db-shm"):  # as a WAL database is after a clean close
        (source.root / leftover).unlink(missing_ok=True)
    view = mounts("-o", "bind,ro", str(source.root), str(tmp_path / "read_only"))
    assert main(["detect", str(view), "--quiet"]) == 1
    assert f"{view / 'database.db'}: Read-only file system" in _error_line(capsys)
    assert main(["status", str(view)]) == 0
    assert _integrity(source.database) == "ok"  # the same file, through its writable path
