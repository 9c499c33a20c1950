"""COLMAP models written by colmap_cd: the map without observations, written whole or not at all;
a model's rows written into a COLMAP database."""

from __future__ import annotations

from pathlib import Path

import pycolmap

from colmap_cd.colmap.outputs import folder_written_atomically


def filter_model(model: pycolmap.Reconstruction, observations) -> dict:
    """Delete ``observations`` ((image_id, point2D_idx) pairs) from the model in place;
    returns counts of observations and 3D points before and after."""
    before = {"observations": model.compute_num_observations(), "points3D": model.num_points3D()}
    removed = 0
    for image_id, point2D_idx in observations:
        image = model.images[image_id]
        if image.points2D[point2D_idx].has_point3D():
            model.delete_observation(image_id, point2D_idx)
            removed += 1
    after = {"observations": model.compute_num_observations(), "points3D": model.num_points3D()}
    return {"observations_before": before["observations"], "observations_after": after["observations"],
            "observations_marked": removed,
            "observations_removed": before["observations"] - after["observations"],
            "points3D_before": before["points3D"], "points3D_after": after["points3D"],
            "points3D_removed": before["points3D"] - after["points3D"]}


def observations_of(model: pycolmap.Reconstruction, point3D_ids) -> list[tuple[int, int]]:
    """(image_id, point2D_idx) of every observation of the model's points among point3D_ids."""
    return [(el.image_id, el.point2D_idx) for p in sorted(point3D_ids) if model.exists_point3D(p)
            for el in model.points3D[p].track.elements]


def write_model_atomically(model: pycolmap.Reconstruction, out: Path, overwrite: bool, text: bool = False) -> None:
    """Write a COLMAP model folder whole or not at all (``outputs.folder_written_atomically``)."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with folder_written_atomically(out, overwrite) as tmp:
        if text:
            model.write_text(tmp)
        else:
            model.write_binary(tmp)


def write_model_rows(db: pycolmap.Database, model: pycolmap.Reconstruction) -> None:
    """The model's cameras, rigs, frames and images into a COLMAP database, with their ids (no
    keypoints: the caller writes what each image's features are)."""
    for camera in model.cameras.values():
        db.write_camera(camera, use_camera_id=True)
    for rig in model.rigs.values():
        db.write_rig(rig, use_rig_id=True)
    for frame in model.frames.values():
        db.write_frame(frame, use_frame_id=True)
    for image in model.images.values():
        db.write_image(image, use_image_id=True)
