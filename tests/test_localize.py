"""The built-in localiser on the sample street, its log, and the localisation table."""

import numpy as np
import pycolmap
import pytest

from colmap_cd.cli import main as cli
from colmap_cd.errors import InputError
from colmap_cd.formats import write_poses
from colmap_cd.tools.localize import (
    LOG_COLUMNS,
    LocalizeOptions,
    evaluate_localization,
    localize,
    log_path,
    write_results,
)


@pytest.fixture(scope="module")
def localized_full(propagated_street, street, tmp_path_factory):
    out = tmp_path_factory.mktemp("loc") / "full.txt"
    loc = street / "localization"
    counts = localize(propagated_street.sparse, propagated_street.database, loc / "images", loc / "intrinsics.txt",
                      out, LocalizeOptions(num_workers=2, progress=False))
    return counts, out


def test_localiser_is_accurate_against_the_full_map(localized_full, street):
    counts, out = localized_full
    assert counts["queries"] == counts["localized"] == 12
    r = evaluate_localization(out, street / "localization" / "poses_true.txt")
    # Measured on seed 0: 0.004 m median, 1,182 inliers (2,310 before the bounded query features).
    assert r["median_error_m"] < 0.01 and r["within_1m"] == 1.0 and r["median_inliers"] > 900
    lines = log_path(out).read_text().splitlines()
    assert tuple(lines[0].split("\t")) == LOG_COLUMNS and len(lines) == 13


def test_evaluate_localization_through_the_command_line(localized_full, street, tmp_path, capsys):
    _, out = localized_full
    names = tmp_path / "names.txt"
    names.write_text("\n".join(line.split()[0] for line in out.read_text().splitlines()[:5]) + "\n")
    assert cli(["evaluate", "localization", "--poses", str(out), "--gt",
                str(street / "localization" / "poses_true.txt"), "--names", str(names), "--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "5 of 5 queries localized" and lines[3].startswith("| 5 | ")
    assert float(lines[3].split("|")[3]) < 0.01  # median error, metres


def test_retrieval_pairs_made_elsewhere_need_no_global_descriptors(workspace, street, tmp_path, capsys):
    """localize --pairs: an hloc pairs file (here each held-out image and its 3 nearest map
    cameras by the true poses) replaces retrieval, on a workspace never described; a query the
    file leaves out fails with the reason, a line naming neither a query nor a map image is one
    line naming it."""
    from colmap_cd.formats import read_poses
    from colmap_cd.kernel.poses import quaternions_to_rotations
    loc = street / "localization"
    model = pycolmap.Reconstruction(workspace.sparse)
    names = [im.name for im in model.images.values()]
    centres = np.array([model.images[i].projection_center() for i in model.images])
    truth = read_poses(loc / "poses_true.txt")
    lines = []
    for e in truth[1:]:  # the first held-out image gets no pair
        centre = -quaternions_to_rotations(e.qvec)[0].T @ e.tvec
        lines += [f"{e.name} {names[k]}" for k in np.argsort(np.linalg.norm(centres - centre, axis=1))[:3]]
    pairs = tmp_path / "pairs-loc.txt"
    pairs.write_text("\n".join(lines) + "\n")
    out = tmp_path / "poses.txt"
    argv = ["localize", "--model", str(workspace.sparse), "--database", str(workspace.database), "--images",
            str(loc / "images"), "--intrinsics", str(loc / "intrinsics.txt"), "--out", str(out), "--quiet"]
    assert cli([*argv, "--pairs", str(pairs)]) == 0
    assert "localized 11 of 12 queries (1 failed)" in capsys.readouterr().out
    log = {line.split("\t")[0]: line.split("\t") for line in log_path(out).read_text().splitlines()[1:]}
    assert log[truth[0].name][1:4] == ["failed", "no pair given", "0"]
    assert all(log[e.name][3] == "3" for e in truth[1:])
    r = evaluate_localization(out, loc / "poses_true.txt", {e.name for e in truth[1:]})
    # Measured on seed 0: 4 mm median, as with retrieval against the full map.
    assert r["localized"] == 11 and r["median_error_m"] < 0.01
    # Without --pairs this workspace has no global descriptors to retrieve by.
    assert cli(argv) == 2 and "describe" in capsys.readouterr().err
    pairs.write_text(lines[0] + "\nmap_0001_L.jpg map_0002_L.jpg\n")
    assert cli([*argv, "--pairs", str(pairs)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"colmap-cd: error: {pairs}:2: 'map_0001_L.jpg' and 'map_0002_L.jpg' are not a query")
    assert err.count("\n") == 1


def test_a_map_without_points_fails_every_query_and_lists_it(propagated_street, street, tmp_path, capsys):
    empty = pycolmap.Reconstruction(propagated_street.sparse)
    for point_id in list(empty.point3D_ids()):
        empty.delete_point3D(point_id)
    empty.write(tmp_path)
    loc = street / "localization"
    out = tmp_path / "poses.txt"
    assert cli(["localize", "--model", str(tmp_path), "--database", str(propagated_street.database),
                "--images", str(loc / "images"), "--intrinsics", str(loc / "intrinsics.txt"), "--out", str(out),
                "--quiet"]) == 0
    assert "localized 0 of 12 queries (12 failed)" in capsys.readouterr().out
    assert out.read_text() == ""
    log = log_path(out).read_text().splitlines()[1:]
    assert len(log) == 12 and all(line.split("\t")[1:3] == ["failed", "0 2D-3D matches"] for line in log)
    r = evaluate_localization(out, loc / "poses_true.txt")
    assert r["localized"] == 0 and r["beyond_3m"] == 1.0


def test_localization_table_on_constructed_poses(tmp_path):
    R = np.eye(3)
    truth = [(f"q{i}.jpg", R, np.array([float(i), 0, 0])) for i in range(4)]
    write_poses(tmp_path / "gt.txt", truth)
    # q0 exact, q1 0.5 m off, q2 2 m off, q3 failed.
    rows = []
    for (name, _, t), offset, ok in zip(truth, (0.0, 0.5, 2.0, 0.0), (True, True, True, False)):
        row = {"name": name, "status": "localized" if ok else "failed", "reason": None if ok else "no pose found",
               "num_retrieved": 10, "num_matches_2d3d": 100, "num_inliers": 50 + 10 * len(rows), "seconds": 0.5}
        if ok:
            row.update(R=R, t=t + [offset, 0, 0])
        rows.append(row)
    write_results(tmp_path / "est.txt", rows)
    r = evaluate_localization(tmp_path / "est.txt", tmp_path / "gt.txt")
    assert r["queries"] == 4 and r["localized"] == 3
    assert r["within_1m"] == 0.5 and r["within_1_3m"] == 0.25 and r["beyond_3m"] == 0.25
    assert r["median_error_m"] == pytest.approx(1.25) and r["median_inliers"] == 65
    sub = evaluate_localization(tmp_path / "est.txt", tmp_path / "gt.txt", {"q0.jpg", "q2.jpg"})
    assert sub["queries"] == 2 and sub["median_error_m"] == pytest.approx(1.0)
    with pytest.raises(InputError, match="no true pose for 'q9.jpg'"):
        evaluate_localization(tmp_path / "est.txt", tmp_path / "gt.txt", {"q9.jpg"})


def test_bad_input(propagated_street, street, tmp_path):
    loc = street / "localization"
    with pytest.raises(InputError, match="no such image folder"):
        localize(propagated_street.sparse, propagated_street.database, tmp_path / "none", loc / "intrinsics.txt",
                 tmp_path / "p.txt", LocalizeOptions(progress=False))
    with pytest.raises(InputError, match="no such file"):
        localize(propagated_street.sparse, propagated_street.database, loc / "images", tmp_path / "none.txt",
                 tmp_path / "p.txt", LocalizeOptions(progress=False))
    with pytest.raises(InputError, match="--top-k must be at least 1"):
        LocalizeOptions(top_k=0)
    assert not (tmp_path / "p.txt").exists()


def test_merged_map_gives_more_inliers_than_the_filtered_map(remapped_street, street, tmp_path):
    """The re-mapped queries' images are retrieved too (described from their SIFT), and their
    new points add inliers where the map changed."""
    import cv2
    loc = street / "localization"
    results = {}
    for name in ("filtered", "merged"):
        out = tmp_path / f"{name}.txt"
        localize(remapped_street.root / name, remapped_street.database, loc / "images", loc / "intrinsics.txt", out,
                 LocalizeOptions(num_workers=2, progress=False))
        results[name] = out
    changed = {line.split()[0] for line in (loc / "intrinsics.txt").read_text().splitlines()
               if (cv2.imread(str(street / "gt" / "change_masks" / line.split()[0].replace(".jpg", ".png")), 0)
                   > 127).mean()
               >= 0.05}
    assert changed
    filtered = evaluate_localization(results["filtered"], loc / "poses_true.txt", changed)
    merged = evaluate_localization(results["merged"], loc / "poses_true.txt", changed)
    # Measured on the quarter street: 2,632 against 1,339 median inliers (1.97x; 2.7x with the
    # whole batch re-mapped).
    assert merged["median_inliers"] >= 1.85 * filtered["median_inliers"] and merged["median_error_m"] < 0.01
