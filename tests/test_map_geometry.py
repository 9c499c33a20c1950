"""MapGeometry: the map model's arrays the workers of detect and aggregate memory-map."""

import numpy as np
import pycolmap
import pytest

from colmap_cd.colmap.map_geometry import headers_of, map_geometry, read_headers
from colmap_cd.colmap.workspace import read_model_headers
from colmap_cd.errors import InputError


def expected(model: pycolmap.Reconstruction, image_id: int):
    image = model.images[image_id]
    ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
    xyz = np.full((len(ids), 3), np.nan)
    xyz[ids >= 0] = [model.points3D[int(i)].xyz for i in ids[ids >= 0]]
    return image.cam_from_world().matrix(), np.array([p.xy for p in image.points2D]), ids, xyz


@pytest.mark.parametrize("kind", ["binary", "text"])
def test_arrays_equal_the_pycolmap_model(street, tmp_path, kind):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    folder = tmp_path / "model"
    folder.mkdir()
    (model.write_binary if kind == "binary" else model.write_text)(str(folder))
    geometry = map_geometry(tmp_path / "cache", folder)
    assert list(geometry.image_ids) == sorted(model.reg_image_ids())
    for image_id in model.reg_image_ids():
        for got, want in zip(geometry.image(image_id), expected(model, image_id)):
            np.testing.assert_array_equal(got, want)
    assert model.reg_image_ids()[0] in geometry and 10**6 not in geometry
    with pytest.raises(KeyError):
        geometry.image(10**6)


def test_built_once_and_again_when_the_model_changes(street, tmp_path):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    folder = tmp_path / "model"
    folder.mkdir()
    model.write_binary(str(folder))
    first = map_geometry(tmp_path / "cache", folder).folder
    mtime = (first / "point_xyz.npy").stat().st_mtime_ns
    assert map_geometry(tmp_path / "cache", folder).folder == first
    assert (first / "point_xyz.npy").stat().st_mtime_ns == mtime

    point_id = next(iter(model.points3D))
    model.points3D[point_id].xyz = model.points3D[point_id].xyz + 1.0
    model.write_binary(str(folder))
    second = map_geometry(tmp_path / "cache", folder)
    assert second.folder != first and not first.exists()  # the stale arrays are gone
    row = int(np.searchsorted(second.point_ids, point_id))
    np.testing.assert_array_equal(second.point_xyz[row], model.points3D[point_id].xyz)
    assert [p.name for p in (tmp_path / "cache" / "map_geometry").iterdir()] == [second.folder.name]


def test_headers_read_from_the_binary_files_equal_pycolmap(street, tmp_path):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    want = headers_of(model)
    got = read_headers(street / "map" / "sparse" / "0")
    assert got.camera_models == want.camera_models and got.num_points3D == want.num_points3D
    assert sorted(got.images) == sorted(want.images)
    for image_id, image in want.images.items():
        mine = got.images[image_id]
        assert (mine.name, mine.camera_id, mine.num_points2D) == (image.name, image.camera_id, image.num_points2D)
        np.testing.assert_allclose(mine.cam_from_world, image.cam_from_world, atol=1e-12)
    text = tmp_path / "text"
    text.mkdir()
    model.write_text(str(text))
    assert read_headers(text) is None  # a text model is read whole: read_model_headers
    assert sorted(read_model_headers(text).images) == sorted(want.images)


def test_cut_files_are_one_error_naming_the_model(street, tmp_path):
    model = pycolmap.Reconstruction(street / "map" / "sparse" / "0")
    folder = tmp_path / "model"
    folder.mkdir()
    model.write_binary(str(folder))
    points = (folder / "points3D.bin").read_bytes()
    (folder / "points3D.bin").write_bytes(points[:len(points) // 2])  # the header still says every point
    with pytest.raises(InputError, match=r"model: cannot read the COLMAP model \("):
        map_geometry(tmp_path / "cache", folder)
    assert not any((tmp_path / "cache" / "map_geometry").iterdir())  # nothing half-built
    images = (folder / "images.bin").read_bytes()
    (folder / "images.bin").write_bytes(images[:len(images) // 2])
    with pytest.raises(InputError, match=r"model: cannot read the COLMAP model \(image \d+ has \d+ points2D"):
        read_model_headers(folder)
