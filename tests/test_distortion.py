"""A map camera with distortion: the street of the sample rendered through a SIMPLE_RADIAL map
camera (k1 = -0.12, queries pinhole as phones deliver them) gives as many aligned pairs and as
good masks as the same street with its pinhole map camera."""


import numpy as np
import pycolmap
import pytest
from helpers import QUARTER

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.kernel.homography import transfer
from colmap_cd.kernel.lens import ImageTransfer, Lens
from colmap_cd.stages.align import alignments
from colmap_cd.stages.detect import pair_masks
from colmap_cd.tools.evaluate import evaluate_masks
from colmap_cd.tools.synth.build import SynthOptions, build_dataset
from colmap_cd.tools.synth.cameras import View
from colmap_cd.tools.synth.geometry import facade_correspondences, pair_transfer_errors
from colmap_cd.tools.synth.scene import build_scene
from colmap_cd.tools.synth.workspaces import sample_workspace, write_query_batch

K1 = -0.12


@pytest.fixture(scope="module")
def distorted_street(tmp_path_factory):
    out = tmp_path_factory.mktemp("distorted") / "small"
    build_dataset(out, SynthOptions(seed=0, size="small", map_k1=K1, progress=False))
    return out


@pytest.fixture(scope="module")
def distorted_detected(distorted_street, tmp_path_factory) -> Workspace:
    """The distorted street's map with every fourth query, paired, aligned and detected as
    quarter_detected."""
    root = tmp_path_factory.mktemp("distorted_ws")
    batch = write_query_batch(distorted_street, root / "quarter", QUARTER)
    return sample_workspace(root / "ws", distorted_street, ("pairs", "align", "detect"), batch="quarter",
                            queries=batch)


def test_the_distorted_street_is_rendered_through_its_camera(distorted_street, street):
    model = pycolmap.Reconstruction(distorted_street / "map" / "sparse" / "0")
    (camera,) = model.cameras.values()
    assert camera.model.name == "SIMPLE_RADIAL" and camera.params[3] == pytest.approx(K1)
    # Points triangulated with the distorted camera reproject as well as on the pinhole street:
    # the renderer's rays and COLMAP's camera model agree.
    pinhole = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    assert model.compute_mean_reprojection_error() < 1.2 * pinhole.compute_mean_reprojection_error() + 0.05
    assert model.num_points3D() > 0.9 * pinhole.num_points3D()
    # Ground-truth correspondences between a query and a map image follow the lens: the plain
    # homography on image pixels cannot fit them near the corners.
    scene = build_scene(0, "small")
    mimage = next(im for im in model.images.values() if im.name == "map_0004_L.jpg")
    pose = mimage.cam_from_world()
    vm = View(mimage.name, pose.rotation.matrix(), np.asarray(pose.translation).reshape(3),
              dict(model="SIMPLE_RADIAL", width=640, height=480, params=tuple(camera.params)), 0)
    vq = View("q", vm.R, vm.t, dict(model="SIMPLE_PINHOLE", width=640, height=480, params=(520.0, 320.0, 240.0)), 0)
    pq, pm = facade_correspondences(scene, vq, vm)
    assert len(pq) > 500
    # Same pose, same focal length: the pinhole pixels of the map are the query's pixels.
    np.testing.assert_allclose(ImageTransfer(np.eye(3), None, Lens(camera)).points(pq), pm, atol=0.05)
    assert np.abs(transfer(np.eye(3), pq) - pm).max() > 20


def test_a_distorted_map_aligns_and_detects_as_the_pinhole_map(distorted_detected, distorted_street, quarter_detected,
                                                               street):
    with Store(distorted_detected.database, readonly=True) as s:
        aligned = len(alignments(s))
        masks = pair_masks(s, "map")
    with Store(quarter_detected.database, readonly=True) as s:
        aligned_pinhole = len(alignments(s))
    assert aligned >= 0.95 * aligned_pinhole
    # H holds between pinhole pixels: the true transfer error of the aligned pairs stays sub-pixel.
    errors = pair_transfer_errors(distorted_street, distorted_detected)
    assert len(errors) == aligned and np.median(list(errors.values())) < 1.0
    # Masks are in the map image's own (distorted) pixels, and score as on the pinhole map.
    assert masks and all(mask.shape == (480, 640) for *_, mask in masks)
    for region in ("common", "full"):
        f1 = evaluate_masks(distorted_detected, distorted_street / "gt" / "change_masks", region=region).pooled["F1"]
        f1_pinhole = evaluate_masks(quarter_detected, street / "gt" / "change_masks", region=region).pooled["F1"]
        assert f1 >= f1_pinhole - 0.03, region
