"""Re-mapping changed areas: the alignment on constructed data, and SfM, alignment and merge
on the sample street, checked with pycolmap and COLMAP 3.8."""

import numpy as np
import pycolmap
import pytest
from conftest import colmap_model_analyzer

from colmap_cd.cli import main as cli
from colmap_cd.errors import DegenerateError, InputError
from colmap_cd.formats import read_poses
from colmap_cd.kernel.poses import quaternions_to_rotations
from colmap_cd.stages import remap
from colmap_cd.stages.remap import (
    RemapOptions,
    align_centres,
    align_rotation,
    apply_sim3,
    median_scale,
    sim3_from,
    split_sites,
)


def _rotation(rng):
    q = rng.normal(size=4)
    return quaternions_to_rotations(q / np.linalg.norm(q))[0]


def test_alignment_recovers_a_known_sim3_with_30_percent_outliers():
    rng = np.random.default_rng(4)
    sub = rng.uniform(-5, 5, (40, 3))
    truth = sim3_from(3.7, _rotation(rng), np.array([10.0, -4.0, 2.0]))
    target = apply_sim3(truth, sub) + rng.normal(0, 0.02, (40, 3))
    outliers = rng.choice(40, 12, replace=False)
    target[outliers] += rng.uniform(3, 10, (12, 3)) * rng.choice([-1, 1], (12, 3))
    found, inliers, scale = align_centres(sub, target, max_error_m=0.2)
    assert set(np.nonzero(~inliers)[0]) == set(outliers.tolist())
    assert abs(found.scale - 3.7) < 0.02 and 3.0 < scale < 4.5
    clean = np.setdiff1d(np.arange(40), outliers)
    assert np.abs(apply_sim3(found, sub[clean]) - apply_sim3(truth, sub[clean])).max() < 0.1


def _angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_rotation_from_orientations_holds_where_centres_on_a_line_do_not():
    """Cameras along one line (a stretch of facade): the centres leave the rotation about the line
    free, the VPS orientations (noise 0.003 rad, the sample's) fix it."""
    rng = np.random.default_rng(6)
    truth_R, n = _rotation(rng), 25
    truth = sim3_from(3.0, truth_R, np.array([5.0, -2.0, 1.0]))
    sub = np.column_stack([np.linspace(0, 4, n), rng.normal(0, 0.02, n), rng.normal(0, 0.02, n)])
    target = apply_sim3(truth, sub) + rng.normal(0, 0.03, (n, 3))
    cam_from_sub = np.array([_rotation(rng) for _ in range(n)])
    noise = [pycolmap.Rotation3d(np.array(rng.normal(0, 0.003, 3))).matrix() for _ in range(n)]
    cam_from_map = np.array([e @ R @ truth_R.T for e, R in zip(noise, cam_from_sub)])
    found = align_rotation(cam_from_sub, cam_from_map, sub, target)
    assert _angle_deg(found.rotation.matrix() @ truth_R.T) < 0.2
    assert abs(found.scale - 3.0) < 0.05
    by_centres, _, _ = align_centres(sub, target, max_error_m=0.5)
    assert _angle_deg(by_centres.rotation.matrix() @ truth_R.T) > 1.0


def test_median_scale_ignores_outlier_pairs():
    rng = np.random.default_rng(5)
    sub = rng.uniform(0, 1, (10, 3))
    target = 2.5 * sub
    target[0] += 100
    assert median_scale(sub, target) == pytest.approx(2.5, rel=0.05)
    with pytest.raises(DegenerateError, match="all sit at one point"):
        median_scale(np.zeros((4, 3)), target[:4])


def test_sites_split_by_distance_and_direction():
    centres = np.array([[0, 0, 0], [2, 0, 0], [4, 0, 0], [20, 0, 0], [2, 0.5, 0]], float)
    axes = np.array([[0, 1, 0], [0, 1, 0], [0, 1, 0], [0, 1, 0], [0, -1, 0]], float)
    sites = split_sites(centres, axes, radius_m=3.0, max_angle_rad=0.5)
    assert [sorted(s.tolist()) for s in sites] == [[0, 1, 2], [3], [4]]


def test_merged_map_places_the_new_cameras_at_the_true_query_positions(remapped_street, street):
    merged = pycolmap.Reconstruction(remapped_street.root / "merged")
    original = pycolmap.Reconstruction(remapped_street.sparse)

    def centres(poses):
        return {e.name: -quaternions_to_rotations(e.qvec)[0].T @ e.tvec for e in read_poses(poses)}
    true, vps = centres(street / "gt" / "queries_poses_true.txt"), centres(street / "queries" / "poses.txt")
    new = [im for im in merged.images.values() if im.name in true]
    errors = [np.linalg.norm(im.projection_center() - true[im.name]) for im in new]
    vps_errors = [np.linalg.norm(vps[im.name] - true[im.name]) for im in new]
    # Measured on the quarter street: 24 query cameras merged; their VPS centres are 4.5 cm off
    # (median), the re-mapped ones 0.3 cm in one build and 1.2 cm in two others, where one site of
    # 7 queries landed 8-10 cm off (COLMAP's threaded mapper and bundle adjustment vary from run
    # to run, and a site of few queries with them). The whole batch (map_update_sample.py):
    # 3-6 mm, max 3.5 cm.
    assert len(new) >= 22 and np.median(errors) < 0.5 * np.median(vps_errors) and max(errors) < 0.15
    for image_id, image in original.images.items():  # the map's images keep their poses
        assert merged.images[image_id].cam_from_world().matrix() == pytest.approx(image.cam_from_world().matrix())
    counts = colmap_model_analyzer(remapped_street.root / "merged")
    assert counts["Registered images"] == merged.num_reg_images() == 48 + len(new)
    assert counts["Points"] == merged.num_points3D() and counts["Observations"] == merged.compute_num_observations()


def test_remap_refuses_to_overwrite_before_any_work(remapped_street, capsys):
    """(remapped_street itself is made by ``run --export --remap``, in the demo.)"""
    before = sorted(p.name for p in (remapped_street.root / "merged").iterdir())
    assert cli(["remap", str(remapped_street.root), "--out", str(remapped_street.root / "merged"), "--quiet"]) == 2
    assert "exists already (pass --overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in (remapped_street.root / "merged").iterdir()) == before


def test_remap_writes_a_text_model_with_text(remapped_street, copy_workspace, tmp_path, capsys):
    """remap --text writes COLMAP's text model: the map with the re-mapped queries (SfM's
    threads may register a camera more or fewer than the binary run's)."""
    ws = copy_workspace(remapped_street)
    out = tmp_path / "merged_text"
    assert cli(["remap", str(ws.root), "--out", str(out), "--text", "--quiet"]) == 0, capsys.readouterr().err
    assert {p.name for p in out.iterdir()} == {"cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt"}
    text, binary = pycolmap.Reconstruction(out), pycolmap.Reconstruction(ws.root / "merged")
    assert abs(text.num_reg_images() - binary.num_reg_images()) <= 3 and text.num_reg_images() > 48 + 20
    assert text.num_points3D() > 0.9 * binary.num_points3D()


def test_nothing_to_remap_is_no_error_and_writes_nothing(propagated_street, copy_workspace, tmp_path):
    ws = copy_workspace(propagated_street)
    out = tmp_path / "merged"
    counts = remap.main(ws, RemapOptions(output=str(out), significant_fraction=1.0, progress=False))
    assert counts["remapped"] is False
    assert counts["nothing_to_remap"] == ("the changed area has 0 query images (0 significantly changed map images), "
                                          "fewer than 3")
    assert not out.exists() and not list(tmp_path.glob(".merged*"))
    with pytest.raises(InputError, match="--min-images must be at least 3"):
        RemapOptions(output=str(out), min_images=2)
