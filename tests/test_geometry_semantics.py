"""--semantics geometry: ground and sky from the map's own geometry, against the street's label maps."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from colmap_cd.cli import main
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.kernel.segmentation.ade20k import ADE20K_ID
from colmap_cd.kernel.segmentation.semantic import semantic_backend
from colmap_cd.stages.geometry_semantics import GeometrySemantics
from colmap_cd.tools.evaluate import evaluate_masks


def _image(ws, street: Path, name: str) -> np.ndarray:
    path = ws.images / name
    return cv2.imread(str(path if path.is_file() else street / "queries" / "images" / name))


def test_geometry_labels_find_the_ground_and_spare_the_facades(aligned_street, street):
    backend = semantic_backend("geometry", GeometrySemantics.from_workspace(aligned_street))
    assert np.allclose(backend.up, [0, 0, 1], atol=0.01)  # the street's z is up
    with Store(aligned_street.database, readonly=True) as s:
        query_names = {s.images()[int(i)].name for i in s.query_poses()[0]}
    names = sorted(backend.poses)
    assert query_names <= set(names)  # queries are labelled from their VPS poses
    counts = {"ground": np.zeros(2), "building": np.zeros(2)}
    for name in names[::8]:
        labels = backend.predict(name, _image(aligned_street, street, name))
        truth = cv2.imread(str(street / "gt" / "semantics" / Path(name).with_suffix(".png")), cv2.IMREAD_UNCHANGED)
        assert labels.shape == truth.shape and labels.dtype == np.uint8
        excluded = labels != ADE20K_ID["building"]
        for kind, pixels in (("ground", np.isin(truth, [ADE20K_ID["road"], ADE20K_ID["sidewalk"]])),
                             ("building", truth == ADE20K_ID["building"])):
            counts[kind] += [(excluded & pixels).sum(), pixels.sum()]
    # Measured on seed 0: 97.8 % of the road and pavement labelled road, 5.1 % of the facades.
    assert counts["ground"][0] / counts["ground"][1] > 0.93
    assert counts["building"][0] / counts["building"][1] < 0.10


def test_detect_with_geometry_semantics(aligned_street, street, copy_workspace):
    """Measured on seed 0 (map F1, full image): 0.474 with geometry, 0.314 with none, 0.828 with
    the label maps."""
    ws = copy_workspace(aligned_street)
    assert main(["detect", str(ws.root), "--semantics", "geometry", "--quiet"]) == 0
    f1 = evaluate_masks(ws, street / "gt" / "change_masks", region="full").pooled["F1"]
    assert f1 > 0.43
    with Store(ws.database, readonly=True) as s:
        assert s.last_finished_run_options("detect")["semantics_backend"] == "geometry"


def test_geometry_needs_a_workspace_and_poses(aligned_street, street, tmp_path, capsys):
    with pytest.raises(InputError, match="needs a workspace"):
        semantic_backend("geometry")
    image = str(street / "map" / "images" / "map_0000_L.jpg")
    assert main(["compare", image, image, "--semantics", "geometry", "--align", "identity",
                 "--out", str(tmp_path / "mask.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "geometry" in err[0] and not (tmp_path / "mask.png").exists()
    with pytest.raises(InputError, match="has no pose"):
        backend = semantic_backend("geometry", GeometrySemantics.from_workspace(aligned_street))
        backend.predict("not_an_image.jpg", cv2.imread(image))
