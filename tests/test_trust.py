"""What a new user found breaking trust (issue 23), each as the command they ran: earlier results
survive a failed or interrupted run, no tracebacks, and a hint where a command did nothing."""

import logging
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from helpers import cd_rows, interrupted_after, keep_first_pairs, table_rows

from colmap_cd.cli import main as cli
from colmap_cd.db.store import Store
from colmap_cd.kernel.poses import quaternions_to_rotations
from colmap_cd.kernel.segmentation.semantic import excluded_ids
from colmap_cd.stages import align, detect
from colmap_cd.stages.align import AlignOptions

RESULTS = ("cd_pairs", "cd_alignments", "cd_pair_masks", "cd_feature_votes", "cd_master_masks",
           "cd_observation_changes", "cd_point_changes", "cd_global_descriptors")


def _labels_with_one_wrong_size(street, tmp_path):
    labels = tmp_path / "semantics"
    shutil.copytree(street / "gt" / "semantics", labels)
    victim = sorted(labels.glob("query_*.png"))[3]
    cv2.imwrite(str(victim), np.zeros((48, 64), np.uint8))
    return labels, victim


def test_a_failed_detect_with_other_inputs_keeps_every_earlier_result(propagated_street, copy_workspace, street,
                                                                      tmp_path, capsys):
    ws = copy_workspace(propagated_street)
    before = table_rows(ws.database, RESULTS)
    assert before["cd_feature_votes"]
    labels, victim = _labels_with_one_wrong_size(street, tmp_path)
    assert cli(["detect", str(ws.root), "--semantics", f"labels:{labels}", "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"colmap-cd: error: {victim}: label map is 64x48") and err.count("\n") == 1
    assert table_rows(ws.database, RESULTS) == before
    with Store(ws.database) as s:
        run = s.runs()[-1]
    assert (run["stage"], run["status"]) == ("detect", "failed") and "label map is 64x48" in run["counts"]["error"]
    assert not ws.database.with_name("database.db.detect-staging").exists()


def test_an_interrupted_align_with_other_options_keeps_detect_and_resumes(quarter_propagated, copy_workspace,
                                                                          monkeypatch):
    ws = copy_workspace(quarter_propagated)
    before = table_rows(ws.database, RESULTS)
    real = align.align_features
    monkeypatch.setattr(align, "align_features", interrupted_after(real, 20))
    with pytest.raises(KeyboardInterrupt):
        align.main(ws, AlignOptions(min_inliers=81, num_workers=1, write_batch=8, progress=False))
    assert table_rows(ws.database, RESULTS) == before  # detect's votes and everything after are whole
    staging = ws.database.with_name("database.db.align-staging")
    assert staging.is_file()
    with Store(ws.database) as s:
        assert s.runs()[-1]["status"] == "failed"
    monkeypatch.setattr(align, "align_features", real)
    counts = align.main(ws, AlignOptions(min_inliers=81, num_workers=1, progress=False))
    assert counts["pairs"] == len(before["cd_pairs"]) - 16  # resumed: 2 batches of 8 were staged
    assert not staging.exists()
    # The same alignments as one uninterrupted run with these options.
    reference = copy_workspace(quarter_propagated)
    align.main(reference, AlignOptions(min_inliers=81, num_workers=1, progress=False))
    compared = ("cd_pairs", "cd_alignments", "cd_feature_votes", "cd_master_masks", "cd_point_changes")
    assert table_rows(ws.database, compared) == table_rows(reference.database, compared)
    with Store(ws.database) as s:
        assert not s.count_rows("cd_feature_votes")  # replaced: cleared
        assert s.results_options("detect") is None and s.results_options("align")["min_inliers"] == 81


def test_a_label_folder_spelt_another_way_redoes_nothing(detected_street, copy_workspace, street, monkeypatch):
    ws = copy_workspace(detected_street)
    before = cd_rows(ws.database)
    monkeypatch.chdir(street)
    counts = detect.main(ws, detect.DetectOptions(semantics="labels:gt/semantics", progress=False))
    assert counts["pairs"] == 0
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k not in ("cd_runs", "cd_meta")} == \
        {k: v for k, v in before.items() if k not in ("cd_runs", "cd_meta")}


def test_label_maps_are_compared_by_content_not_by_folder(aligned_street, copy_workspace, street, tmp_path):
    ws = copy_workspace(aligned_street)
    keep_first_pairs(ws, 16, redo="detect")
    labels = tmp_path / "semantics"
    labels.mkdir()
    with Store(ws.database) as s:
        images = s.images()
        detected = [images[i].name for p in s.pairs("aligned") for i in (p.query_image_id, p.map_image_id)]
    for name in set(detected):
        shutil.copy(street / "gt" / "semantics" / name.replace(".jpg", ".png"), labels)
    options = detect.DetectOptions(semantics=f"labels:{labels}", num_workers=1, progress=False)
    first = detect.main(ws, options)
    assert first["pairs"] == first["detected"] >= 10
    before = cd_rows(ws.database)
    # A new batch's label maps added beside them redo nothing.
    for path in sorted((street / "gt" / "semantics").glob("query_*.png"))[-5:]:
        shutil.copy(path, labels)
    assert detect.main(ws, options)["pairs"] == 0
    # One detected image's label map edited in place: its folder is the same, its content is not.
    edited = labels / detected[0].replace(".jpg", ".png")
    label_map = cv2.imread(str(edited), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(edited), np.full_like(label_map, excluded_ids(("sky",))[0]))  # all of it sky now
    again = detect.main(ws, options)
    assert again["pairs"] == first["pairs"]
    after = cd_rows(ws.database)
    assert after["cd_pair_masks"] != before["cd_pair_masks"]
    assert detect.main(ws, options)["pairs"] == 0


def test_a_database_with_keypoints_and_no_descriptors_is_one_line(map_copy, capsys):
    conn = sqlite3.connect(map_copy.database)
    conn.execute("DELETE FROM descriptors")  # what hloc's import_features leaves
    conn.commit()
    conn.close()
    # init builds the map's SIFT view of such a map (test_sift_view); told not to, it says why.
    assert cli(["init", str(map_copy.root), "--sift-view", "never"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "keypoints but no descriptors" in err and "--sift-view auto" in err


@pytest.mark.parametrize("command", [["status"], ["runs"], ["changes", "--format", "csv", "--list", "points"]])
def test_a_closed_pipe_is_quiet(propagated_street, command):
    # 'true' exits without reading: the first line written meets a closed pipe (as '| head' does
    # once it has its lines).
    cmd = f"{sys.executable} -m colmap_cd.cli {command[0]} {propagated_street.root} {' '.join(command[1:])} | true"
    done = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert done.stderr == ""
    assert done.returncode == 141


def _as_from_a_terminal():
    """In the child before exec: SIGINT handled and unblocked, as a shell starts a command; a
    long test session may have left it ignored or blocked in this process, and exec keeps both."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def test_ctrl_c_is_exit_130_without_worker_tracebacks(aligned_street, copy_workspace, street):
    ws = copy_workspace(aligned_street)
    proc = subprocess.Popen([sys.executable, "-m", "colmap_cd.cli", "detect", str(ws.root), "--semantics",
                             f"labels:{street / 'gt' / 'semantics'}", "--workers", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_as_from_a_terminal)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:  # until the workers have detected a first batch of pairs
        with Store(ws.database, readonly=True) as s:
            if s.count_rows("cd_pair_masks"):
                break
        time.sleep(0.1)
    assert proc.poll() is None  # about 120 pairs are left to do
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert "Traceback" not in err and "Process-" not in err, err
    assert err.strip().startswith("colmap-cd: interrupted")


def test_usage_errors_name_the_command_and_refuse_abbreviations(capsys):
    with pytest.raises(SystemExit) as e:
        cli(["align", "WS", "--min-inlers", "80"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: colmap-cd align ")
    assert "colmap-cd align: error: unrecognized arguments: --min-inlers" in err
    with pytest.raises(SystemExit):
        cli(["align", "WS", "--min-inl", "80"])
    assert "unrecognized arguments: --min-inl" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli(["pairs", "WS", "--max-angle", "3"])
    assert "--max-angle is now --max-angle-deg (degrees; it was radians)" in capsys.readouterr().err


def test_every_option_of_every_command_has_help_with_its_default():
    from colmap_cd.cli import build_parser
    parser = build_parser()
    commands = [a for a in parser._actions if a.dest == "command"][0].choices
    missing = []
    for name, sub in commands.items():
        for action in sub._actions:
            if not action.option_strings or action.dest in ("help",):
                continue
            if not action.help or (action.dest.startswith("option:") and not action.required
                                   and "default" not in action.help):
                missing.append(f"{name} {action.option_strings[0]}")
    assert not missing, missing


def test_angles_are_degrees_and_units_are_in_the_names(workspace, query_subset, capsys):
    images, poses, intrinsics = query_subset(6)
    assert cli(["queries", "add", str(workspace.root), "--images", str(images), "--poses", str(poses),
                "--intrinsics", str(intrinsics), "--batch", "b1", "--quiet"]) == 0
    assert cli(["pairs", str(workspace.root), "--max-angle-deg", "11.46", "--max-distance-m", "1", "--quiet"]) == 0
    assert "degrees" in capsys.readouterr().out
    with Store(workspace.database) as s:
        assert s.pairs() and all(p.angle_rad <= np.radians(11.46) for p in s.pairs())


def test_silent_no_ops_say_why(workspace, query_subset, tmp_path, capsys, caplog):
    root = str(workspace.root)
    assert cli(["detect", root, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "detect needs the results of align, and there are none; run 'colmap-cd align' first" in err
    images, poses, intrinsics = query_subset(6)
    assert cli(["queries", "add", root, "--images", str(images), "--poses", str(poses), "--intrinsics",
                str(intrinsics), "--batch", "b1", "--quiet"]) == 0
    assert cli(["pairs", root, "--batch", "nosuchbatch", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--batch nosuchbatch: no such batch" in err and "(batches: b1)" in err
    # Poses given as world_from_cam (the inverse: conjugate quaternion, -R^T t): nothing pairs,
    # and the hint says why.
    lines = []
    for line in poses.read_text().splitlines():
        name, *v = line.split()
        q, t = np.array(v[:4], float), np.array(v[4:], float)
        R = quaternions_to_rotations(q)[0]
        lines.append(f"inv_{name} " + " ".join(f"{x:.12g}" for x in (q[0], -q[1], -q[2], -q[3], *(-R.T @ t))))
        shutil.copy(images / name, images / f"inv_{name}")
    inverted = tmp_path / "inverted.txt"
    inverted.write_text("\n".join(lines) + "\n")
    intr = [f"inv_{ln}" for ln in intrinsics.read_text().splitlines()]
    (tmp_path / "inv_intr.txt").write_text("\n".join(intr) + "\n")
    assert cli(["queries", "add", root, "--images", str(images), "--poses", str(inverted), "--intrinsics",
                str(tmp_path / "inv_intr.txt"), "--batch", "inverted", "--quiet"]) == 0
    caplog.clear()
    assert cli(["pairs", root, "--batch", "inverted"]) == 0
    assert "the poses look like world_from_cam" in caplog.text
    capsys.readouterr()
    assert cli(["export", root, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "export needs the results of evidence" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_without_master_masks_propagate_says_what_to_lower_and_points_still_get_states(detected_street,
                                                                                      copy_workspace, capsys, caplog):
    ws = copy_workspace(detected_street)
    root = str(ws.root)
    assert cli(["aggregate", root, "--min-pairs", "500", "--quiet"]) == 0
    assert cli(["describe", root, "--quiet"]) == 0
    capsys.readouterr()
    assert cli(["propagate", root, "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == "no master masks: nothing propagated"
    assert "aggregate formed no master mask: no map image has 500 detected pairs" in caplog.text
    assert "--min-pairs N" in caplog.text and "colmap-cd evidence" in caplog.text
    assert cli(["evidence", root, "--quiet"]) == 0
    changed = int(capsys.readouterr().out.split()[0])
    assert changed > 1000  # from the pairs' votes alone


@pytest.mark.check
def test_run_initialises_a_workspace_without_cd_tables(map_copy, query_subset, caplog, capsys):
    images, poses, intrinsics = query_subset(4)
    caplog.set_level(logging.INFO)
    assert cli(["run", str(map_copy.root), "--images", str(images), "--poses", str(poses), "--intrinsics",
                str(intrinsics), "--batch", "first", "--workers", "1", "--quiet"]) == 0
    assert "no cd_ tables yet: initialised the workspace" in caplog.text
    assert "| init | map_images 48 |" in capsys.readouterr().out
    with Store(map_copy.database) as s:
        assert s.schema_version() is not None and s.batches() == ["first"]


def test_run_refuses_to_overwrite_an_export_folder_without_overwrite(propagated_street, copy_workspace, street,
                                                                    tmp_path, capsys):
    ws = copy_workspace(propagated_street)
    out = tmp_path / "filtered"
    out.mkdir()
    (out / "cameras.bin").write_bytes(b"x")
    q = street / "queries"
    argv = ["run", str(ws.root), "--images", str(q / "images"), "--poses", str(q / "poses.txt"), "--intrinsics",
            str(q / "intrinsics.txt"), "--batch", "all", "--export", str(out), "--quiet"]
    assert cli(argv) == 2
    assert "exists already (pass --overwrite to replace it)" in capsys.readouterr().err
    assert (out / "cameras.bin").read_bytes() == b"x"


def test_a_wheel_carries_the_schema_and_runs_init_and_a_stage(map_copy, tmp_path):
    """pip install of a built wheel, not editable: the schema comes with it (colmap_cd.sql)."""
    from pathlib import Path
    repo = Path(__file__).resolve().parent.parent
    source = tmp_path / "source"
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=repo,
                           capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        if (repo / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(repo / name, source / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "wheel"), str(source)],
                   check=True, capture_output=True, timeout=600)
    wheel = next((tmp_path / "wheel").glob("colmap_cd-*.whl"))
    site = tmp_path / "site"
    subprocess.run(pip + ["install", "--no-deps", "--target", str(site), str(wheel)], check=True, capture_output=True,
                   timeout=600)
    # -S: no .pth files, so the editable install of this checkout is not on the path; the
    # dependencies come from this environment's site-packages.
    import sysconfig
    env = {"PYTHONPATH": f"{site}:{sysconfig.get_paths()['purelib']}:{sysconfig.get_paths()['platlib']}",
           "PATH": "/usr/bin:/bin"}
    code = "import colmap_cd.db.schema as s; print(s.__file__, s.SQL_DIR)"
    where = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True, text=True, check=True,
                           cwd=tmp_path).stdout
    assert where.startswith(str(site)) and f"{site}/colmap_cd/sql" in where
    for argv in (["init", str(map_copy.root)], ["pairs", str(map_copy.root)]):
        done = subprocess.run([sys.executable, "-S", "-m", "colmap_cd.cli", *argv, "--quiet"], env=env,
                              capture_output=True, text=True, timeout=600, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    with Store(map_copy.database) as s:
        assert s.schema_version() is not None and [r["stage"] for r in s.runs()] == ["pairs"]


def test_a_folder_replaced_atomically_keeps_the_old_one_when_writing_fails(tmp_path):
    from colmap_cd.colmap.outputs import folder_written_atomically
    out = tmp_path / "model"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with folder_written_atomically(out, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("half")
            raise RuntimeError("killed half way")
    assert [p.name for p in tmp_path.iterdir()] == ["model"] and (out / "old.txt").read_text() == "old"
    with folder_written_atomically(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert [p.name for p in tmp_path.iterdir()] == ["model"] and [p.name for p in out.iterdir()] == ["new.txt"]
