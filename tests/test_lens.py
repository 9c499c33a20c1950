"""lens.py: image pixels <-> pinhole pixels, and transfers between images through H and lenses."""

import numpy as np
import pycolmap
import pytest

from colmap_cd.kernel.homography import footprint, transfer, warp_image
from colmap_cd.kernel.lens import ImageTransfer, Lens


def camera(model, params, width=640, height=480):
    cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, width, height)
    cam.params = params
    return cam


RADIAL = camera("SIMPLE_RADIAL", [520.0, 320.0, 240.0, -0.12])
PINHOLE = camera("SIMPLE_PINHOLE", [500.0, 320.0, 240.0])
CORNERS = np.array([[0.5, 0.5], [639.5, 0.5], [639.5, 479.5], [0.5, 479.5], [320.0, 240.0], [100.0, 400.0]])


def test_distortion_is_measured_not_read_from_the_model_name():
    assert Lens(RADIAL).distorted
    assert not Lens(PINHOLE).distorted
    assert not Lens(camera("OPENCV", [500.0, 510.0, 320.0, 240.0, 0, 0, 0, 0])).distorted
    assert Lens(camera("OPENCV", [500.0, 510.0, 320.0, 240.0, 0.01, 0, 0.001, 0])).distorted


def test_round_trip_and_the_size_of_the_distortion():
    lens = Lens(RADIAL)
    pinhole = lens.to_pinhole(CORNERS)
    np.testing.assert_allclose(lens.to_image(pinhole), CORNERS, atol=1e-6)
    moved = np.linalg.norm(pinhole - CORNERS, axis=1)
    # k1 = -0.12 at f = 520 moves the corners of a 640 x 480 image by 37 px (29 px along
    # each axis), and not the principal point.
    assert 35 < moved[:4].min() <= moved[:4].max() < 39 and moved[4] == 0
    # Barrel distortion: the pinhole image of a corner lies farther from the principal point.
    assert np.all(np.abs(pinhole[:4] - [320, 240]) > np.abs(CORNERS[:4] - [320, 240]))


def test_points_where_the_polynomial_folds_over_have_no_image():
    lens = Lens(RADIAL)
    # r = 2 (normalised): r (1 + k1 r^2) has turned back towards the image (its maximum is at
    # r = 1.67), so a naive projection would land inside; and inf stays inf.
    far = np.array([[320 + 520 * 2.0, 240.0], [np.inf, 0.0], [np.nan, 1.0]])
    assert np.all(np.isinf(lens.to_image(far)))
    assert np.all(np.isinf(lens.to_pinhole(np.array([[np.nan, 3.0]]))))


def test_a_pinhole_transfer_is_the_plain_homography():
    H = np.array([[1.05, 0.01, 12.0], [-0.02, 0.98, -5.0], [1e-5, 2e-5, 1.0]])
    t = ImageTransfer(H, Lens(PINHOLE), None)
    assert t.plain
    np.testing.assert_array_equal(t.points(CORNERS), transfer(H, CORNERS))
    np.testing.assert_array_equal(t.footprint((640, 480), (640, 480)), footprint(H, (640, 480), (640, 480)))
    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    np.testing.assert_array_equal(t.warp(image, (640, 480)), warp_image(image, H, (640, 480)))


def plane_views():
    """A plane seen by a distorted camera A and a pinhole camera B: the homography between
    their pinhole pixels, and (N, 2) image pixels of the same plane points in A and in B."""
    rng = np.random.default_rng(1)
    world = np.column_stack([rng.uniform(-6, 6, 4000), rng.uniform(-4, 4, 4000), np.full(4000, 10.0)])
    R_b = pycolmap.Rotation3d(np.array([0.0, 0.12, 0.02])).matrix()
    t_b = np.array([-0.8, 0.1, 0.3])
    K_a, K_b = np.asarray(RADIAL.calibration_matrix()), np.asarray(PINHOLE.calibration_matrix())
    # Plane z = 10 in A's frame: n = (0, 0, 1), d = 10; H_b_from_a = K_b (R + t n^T / d) K_a^-1.
    H = K_b @ (R_b + np.outer(t_b, [0, 0, 1]) / 10.0) @ np.linalg.inv(K_a)
    in_a = np.asarray(RADIAL.img_from_cam(world))
    in_b = np.asarray(PINHOLE.img_from_cam(world @ R_b.T + t_b))
    inside = np.all((in_a >= 0) & (in_a < [640, 480]) & (in_b >= 0) & (in_b < [640, 480]), axis=1)
    return H / H[2, 2], in_a[inside], in_b[inside]


def test_transfer_through_the_lenses_matches_the_projection():
    H, in_a, in_b = plane_views()
    b_from_a = ImageTransfer(H, Lens(RADIAL), Lens(PINHOLE))
    assert len(in_a) > 1000
    np.testing.assert_allclose(b_from_a.points(in_a), in_b, atol=1e-6)
    np.testing.assert_allclose(b_from_a.inverse().points(in_b), in_a, atol=1e-6)
    # The plain homography on A's own pixels is off by up to tens of pixels near the borders.
    assert np.linalg.norm(transfer(H, in_a) - in_b, axis=1).max() > 10


def test_warp_and_footprint_through_the_lenses():
    H, in_a, in_b = plane_views()
    a_from_b = ImageTransfer(np.linalg.inv(H), Lens(PINHOLE), Lens(RADIAL))
    # A's raster sampled from B: each of B's pixel values arrives where the projection says.
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    coded = np.dstack([u, v, np.zeros_like(u)]).astype(np.float32)
    warped = a_from_b.warp(coded, (640, 480))
    cols, rows = np.floor(in_a).astype(int).T
    sampled = warped[rows, cols, :2] + 0.5  # bilinear sampling of pixel indices: COLMAP coordinates
    expected = a_from_b.source_coords((640, 480))[rows, cols]
    interior = np.all((expected > 1) & (expected < [639, 479]), axis=1)  # not blended with the border
    assert interior.mean() > 0.95
    np.testing.assert_allclose(sampled[interior], expected[interior], atol=1e-3)
    centre = a_from_b.inverse().points(np.column_stack([cols + 0.5, rows + 0.5]))
    # source_coords is exact on a lattice and bilinear between its nodes (LATTICE_PX).
    np.testing.assert_allclose(expected, centre, atol=0.01)
    area = a_from_b.footprint((640, 480), (640, 480))
    assert area[rows, cols].all()
    assert 0.5 < area.mean() < 1.0


@pytest.mark.parametrize("model,params", [("RADIAL", [520.0, 320.0, 240.0, -0.1, 0.02]),
                                          ("OPENCV", [510.0, 530.0, 318.0, 242.0, -0.1, 0.01, 0.001, -0.001])])
def test_other_distortion_models_round_trip(model, params):
    lens = Lens(camera(model, params))
    assert lens.distorted
    np.testing.assert_allclose(lens.to_image(lens.to_pinhole(CORNERS)), CORNERS, atol=1e-6)
