"""Evaluation of change masks and changed 3D points against ground truth.

Masks: ground truth ``DIR/<image name>.png`` (the name's extension replaced), > 127 = change,
as CSNet's evaluation code binarises. Pair masks (``--masks pair``, either side) or master
masks (``--masks master``, map images) are scored over the ``common`` region (a pair's common
area: the other image's footprint under H; for a master mask the union of its pairs' areas,
where the pairs can say anything) or the ``full`` image (every pixel, as CSNet scores). Counts
are pooled into one confusion matrix and also averaged per mask; ``per="image"`` weighs every
image once (an image's pair masks share one unit of weight), so images met by many queries do
not dominate.

Points: ``points3D_state.txt`` lines ``point3D_id state ...`` with state changed / unchanged /
nuisance; nuisance points (on sky, cars, trees, road) are left out. Predicted changed points
are cd_point_changes rows with changed = 1, scored all together and by source.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colmap_cd.colmap.workspace import Workspace, open_workspace
from colmap_cd.errors import InputError
from colmap_cd.formats import validate_image_name
from colmap_cd.kernel.lens import ImageTransfer, lenses_by_image
from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.options import Options, json_option, option
from colmap_cd.stages.aggregate import master_masks
from colmap_cd.stages.detect import pair_masks
from colmap_cd.stages.evidence import point_changes
from colmap_cd.stages.stage import require_stage

POINT_SOURCES = ("direct", "indirect", "pairs", "neighbours")  # cd_point_changes.source

MASK_KINDS = ("pair", "master")
REGIONS = ("common", "full")
PER = ("pair", "image")


@dataclass
class MaskEvaluation:
    side: str
    masks: str
    region: str
    per: str
    num_masks: int
    num_images: int
    pooled: dict
    mean: dict  # over masks

    def as_dict(self) -> dict:
        return {"side": self.side, "masks": self.masks, "region": self.region, "per": self.per,
                "num_masks": self.num_masks, "num_images": self.num_images, "pooled": self.pooled,
                "mean_over_masks": self.mean}


def _ground_truth(gt_dir: Path, name: str, shape) -> np.ndarray:
    path = gt_dir / Path(validate_image_name(name, str(gt_dir))).with_suffix(".png")
    gt = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gt is None:
        raise InputError("missing or unreadable ground-truth mask", path=path)
    if gt.shape != shape:
        raise InputError(f"ground truth is {gt.shape[1]}x{gt.shape[0]}, the mask {shape[1]}x{shape[0]}", path=path)
    return gt


@dataclass
class GroundTruth:
    """Where a --gt argument's masks and point states are (None: not there)."""

    masks: Path | None  # a folder of <image name>.png change masks
    points: Path | None  # a points3D_state.txt file


def ground_truth(path: Path) -> GroundTruth:
    """What ``--gt PATH`` means for every command: synth's gt/ folder (change_masks/ and
    points3D_state.txt), its change_masks/ folder itself, or a points3D_state.txt file."""
    path = Path(path)
    if path.is_file():
        return GroundTruth(None, path)
    if not path.is_dir():
        raise InputError("no such ground-truth file or folder", path=path)
    masks = path / "change_masks" if (path / "change_masks").is_dir() else (
        path if any(path.glob("*.png")) else None)
    points = path / "points3D_state.txt" if (path / "points3D_state.txt").is_file() else None
    if masks is None and points is None:
        raise InputError("neither change masks (change_masks/ or *.png) nor points3D_state.txt", path=path)
    return GroundTruth(masks, points)


@dataclass
class EvaluateMasksOptions(Options):
    gt: Path = option(help="ground truth: synth's gt/ folder, or its change_masks/ folder (<image name>.png)",
                      metavar="DIR")
    side: str = option("map", "which image of each pair is scored", choices=("map", "query"))
    masks: str = option("pair", "which masks", choices=MASK_KINDS)
    region: str = option("common", "pixels scored: the pairs' common area, or every pixel", choices=REGIONS)
    per: str = option("pair", "pool every mask (pair) or weigh every image once (image)", choices=PER)
    json: bool = json_option()


@dataclass
class EvaluatePointsOptions(Options):
    gt: Path = option(help="ground truth: synth's gt/ folder, or a points3D_state.txt file (point3D_id state ...)",
                      metavar="PATH")
    json: bool = json_option()


def evaluate_masks(ws: Workspace, gt_dir: Path, side: str = EvaluateMasksOptions.side,
                   masks: str = EvaluateMasksOptions.masks, region: str = EvaluateMasksOptions.region,
                   per: str = EvaluateMasksOptions.per) -> MaskEvaluation:
    for value, allowed, flag in ((side, ("map", "query"), "--side"), (masks, MASK_KINDS, "--masks"),
                                 (region, REGIONS, "--region"), (per, PER, "--per")):
        if value not in allowed:
            raise InputError(f"{flag} must be one of {', '.join(allowed)}, got {value!r}")
    if masks == "master" and side != "map":
        raise InputError("master masks are map-side only (--side map)")
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise InputError("no such ground-truth folder", path=gt_dir)
    store, _ = open_workspace(ws, readonly=True, full_model=False)
    try:
        images, cameras = store.images(), store.cameras()
        pair_rows = pair_masks(store, "map" if masks == "master" else side)
        master_rows = master_masks(store) if masks == "master" else None
        if masks == "pair" and not pair_rows:
            require_stage(store, "evaluate masks", "detect")
            raise InputError(f"no {side}-side pair masks (no pair was detected)", path=ws.database)
        if masks == "master" and not master_rows:
            require_stage(store, "evaluate masks --masks master", "aggregate")
            raise InputError("no master masks (no map image had enough detected pairs)", path=ws.database)
    finally:
        store.close()

    lens = lenses_by_image(images, cameras)

    def common_area(this, other, H, shape):
        oc = cameras[images[other].camera_id]
        return ImageTransfer(H, lens[other], lens[this]).footprint((oc.width, oc.height), (shape[1], shape[0]))

    units = []  # (image id, prediction, valid pixels or None)
    if masks == "pair":
        for _, query_id, map_id, H, mask in pair_rows:
            this, other, Hs = (map_id, query_id, H) if side == "map" else (query_id, map_id, np.linalg.inv(H))
            valid = common_area(this, other, Hs, mask.shape) if region == "common" else None
            units.append((this, mask, valid))
    else:
        areas = defaultdict(lambda: None)
        if region == "common":
            for _, query_id, map_id, H, mask in pair_rows:
                area = common_area(map_id, query_id, H, mask.shape)
                areas[map_id] = area if areas[map_id] is None else areas[map_id] | area
        for row in master_rows:
            units.append((row["map_image_id"], row["binary"], areas[row["map_image_id"]]))

    per_unit = [(image_id, confusion(_ground_truth(gt_dir, images[image_id].name, pred.shape), pred, valid))
                for image_id, pred, valid in units]
    if per == "image":
        weight = defaultdict(int)
        for image_id, _ in per_unit:
            weight[image_id] += 1
        total = sum(cm / weight[image_id] for image_id, cm in per_unit)
    else:
        total = sum(cm for _, cm in per_unit)
    each = [scores(cm) for _, cm in per_unit]
    mean = {k: float(np.mean([e[k] for e in each])) for k in each[0]}
    return MaskEvaluation(side, masks, region, per, len(units), len({i for i, _ in per_unit}), scores(total), mean)


# --- changed 3D points --------------------------------------------------------------------------

GT_STATES = ("changed", "unchanged", "nuisance")


def read_point_states(path: Path) -> dict[int, str]:
    """point3D_id -> changed / unchanged / nuisance from a points3D_state.txt file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path=path)
    states = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 2 or not fields[0].isdigit() or fields[1] not in GT_STATES:
            raise InputError(f"expected 'point3D_id state ...' with state one of "
                             f"{', '.join(GT_STATES)}", path=path, line=number)
        states[int(fields[0])] = fields[1]
    if not states:
        raise InputError("no point states in file", path=path)
    return states


def _point_scores(predicted: set[int], truth: set[int]) -> dict:
    tp = len(predicted & truth)
    fp, fn = len(predicted - truth), len(truth - predicted)
    return {"predicted": len(predicted), "true_positives": tp,
            "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0,
            "F1": 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else 1.0}


def evaluate_points(ws: Workspace, gt_file: Path, model=None) -> dict:
    """Precision, recall and F1 of the changed 3D points (cd_point_changes) against the
    ground truth, nuisance points left out: all together and per source (``direct``: a master
    mask marked one of its observations; ``indirect``: propagation did; ``pairs``: only the
    pairs' votes; ``neighbours``: no state of its own, the judged points around it). A source's
    recall is its share of all truly changed points. ``model``: the workspace's pycolmap model
    when the caller holds it already."""
    truth = read_point_states(gt_file)
    store, read = open_workspace(ws, readonly=True, full_model=model is None)
    model = read if model is None else model
    try:
        rows = point_changes(store)
    finally:
        store.close()
    missing = set(model.point3D_ids()) - set(truth)
    if missing:
        raise InputError(f"no state for {len(missing)} 3D points of the model "
                         f"(first: {min(missing)}); is it the ground truth of this map?", path=gt_file)
    scored = {p for p, s in truth.items() if s != "nuisance"}
    changed = {p for p, s in truth.items() if s == "changed"}
    by_source = defaultdict(set)
    for row in rows:
        if row.changed and row.point3D_id in scored:
            by_source[row.source].add(row.point3D_id)
    out = {"points_scored": len(scored), "points_changed_truth": len(changed),
           "nuisance_left_out": len(truth) - len(scored),
           "all": _point_scores(set().union(*by_source.values()), changed)}
    for source in POINT_SOURCES:
        out[source] = _point_scores(by_source[source], changed)
    return out
